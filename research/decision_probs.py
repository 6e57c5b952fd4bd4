"""Teacher-forced: how likely a trained run finds a rare action within one stage, and the stop before it is due.

    .venv/bin/python research/decision_probs.py RUN [RUN ...] [--stage holding_still] [--action phi-] [--stop phi+]

On the validation samples of RUN's training set whose label is STAGE (pouring: holding_still), with the
demonstrator's own history: the mean probability of ACTION (pouring's nudge, one more tilt when the stream dries) at
the steps where the demonstrator took it and at the holds, the ranking between them (AUC: the share of (nudge, hold)
pairs the model orders right; 0.5 is chance), the same against only the holds that came 4+ steps after the last
ACTION (where a nudge could have come), and the share above 0.5 (what argmax takes). Then the probability of STOP
(pouring's tilt back) at the holds by how many steps before the stage ends they are. A model can rank the nudge well
and still never take it: argmax needs it above every other action at one step.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

BINS = ((0, 3), (3, 6), (6, 10), (10, 15), (15, 25), (25, 40), (40, 10**6))


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """Mann-Whitney: the share of (pos, neg) pairs with pos scored higher (ties broken by order)."""
    if not len(pos) or not len(neg):
        return float("nan")
    rank = np.concatenate([pos, neg]).argsort().argsort() + 1
    return float((rank[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def probabilities(run: Path, stage: str):
    """(probabilities [n, A], actions [n], histories [n, H], steps until the stage ends [n], action names) on the
    validation samples labelled `stage`."""
    import torch

    from collector import UserError
    from trainer.config import load_run
    from trainer.model import prepare
    from trainer.trainset import TrainSet
    model, cfg, d, info, pre = load_run(run)
    ts = TrainSet(d["trainset"])
    ts.pre = replace(ts.pre, downsample=cfg.model.downsample)
    stages = list(ts.spec.stages)
    if stage not in stages:
        raise UserError(f"--stage {stage!r}: not a stage of {ts.spec.name} ({', '.join(stages)})")
    idx = ts.indices("val")
    idx = idx[np.asarray(ts.a["stage"][idx]) == stages.index(stage)]
    if not len(idx):
        raise UserError(f"{run}: no validation samples in stage {stage}")
    out = []
    with torch.no_grad():
        for i in range(0, len(idx), 64):
            batch = prepare(ts.batch(idx[i:i + 64]), ts.info, ts.pre, False)
            out.append(torch.softmax(model(batch)["logits"].float(), 1).numpy())
    a = ts.a
    return (np.concatenate(out), np.asarray(a["action"][idx]), np.asarray(a["history"][idx]).astype(int),
            np.asarray(a["until_next"][idx]), [x.name for x in ts.spec.actions])


def report(run: Path, stage: str, action: str, stop: str):
    from collector import UserError
    P, act, hist, until, names = probabilities(run, stage)
    for name in (action, stop):
        if name not in names:
            raise UserError(f"{name!r}: not an action of this task ({', '.join(names)})")
    a, s = names.index(action), names.index(stop)
    rare = act == a
    holds = act == names.index("hold") if "hold" in names else ~rare
    since = np.array([next((k for k, x in enumerate(row[::-1]) if x == a), 10**6) for row in hist])
    late = holds & (since >= 4)
    print(f"{run}: {len(act)} samples in {stage}, {rare.sum()} of them {action}")
    print(f"  p({action}) at its steps {P[rare, a].mean():.3f}, at the holds {P[holds, a].mean():.3f}: "
          f"AUC {auc(P[rare, a], P[holds, a]):.3f}; against the holds 4+ steps after the last {action} "
          f"(n={late.sum()}, p {P[late, a].mean():.3f}): AUC {auc(P[rare, a], P[late, a]):.3f}")
    print(f"  argmax takes {action} at {np.mean(P[rare].argmax(1) == a):.0%} of its steps; "
          f"p({action}) > 0.5 at {np.mean(P[rare, a] > 0.5):.0%}")
    for lo, hi in BINS:
        m = holds & (until >= lo) & (until < hi)
        if m.any():
            print(f"  holds {lo:>2}-{hi if hi < 10**6 else '':<3} steps before the stage ends (n={m.sum():4d}): "
                  f"p({stop}) {P[m, s].mean():.3f}, argmax {stop} {np.mean(P[m].argmax(1) == s):.0%}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--stage", default="holding_still")
    ap.add_argument("--action", default="phi-", help="the rare action within the stage (default phi-: the nudge)")
    ap.add_argument("--stop", default="phi+", help="the action that ends the stage (default phi+)")
    args = ap.parse_args()
    import torch

    from collector import UserError
    torch.set_num_threads(1)
    try:
        for run in args.runs:
            report(run, args.stage, args.action, args.stop)
    except UserError as e:
        print(f"decision_probs: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
