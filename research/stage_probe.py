"""Does MS-Bot's state token already know the stage? A linear probe on it, beside the gate's own reading.

    .venv/bin/python research/stage_probe.py RUN [RUN ...] [--hidden]

For each run (MS-Bot or an ablation that keeps the state tokenizer), its model (best checkpoint) computes the state
token z on its training set's samples, prepared as at inference. A multinomial logistic regression fitted on the
training split then reads the stage label from z; the figure is its validation accuracy, and where the run has a gate
(the full model) the gate's own argmax accuracy beside it. With --hidden the action history is hidden from the model
(all padding, as its history dropout trains half its samples): what the observations alone tell of the stage.

The question it answers: the stage comprehension (gate, stage tokens) reads z only (detached), so it can add to the
query only what a linear function of z already holds. When a probe on the ablation's z (trained without any stage
supervision) reads the stage as well as the full model's gate, the stage path brings the policy no information
(docs/policy-log.md, "Stage comprehension adds no information here").
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def tokens(run: Path, hidden: bool, per_split: int):
    """{split: (z [n, D], gate argmax [n] or None, stage [n])} over at most `per_split` samples, evenly spread."""
    import torch

    from collector import UserError
    from trainer.config import load_run
    from trainer.model import prepare
    from trainer.trainset import TrainSet
    model, cfg, d, info, pre = load_run(run)
    if cfg.model.method != "msbot" or not cfg.model.state:
        raise UserError(f"{run}: not an MS-Bot run with a state tokenizer ({cfg.model.method}, "
                        f"ablate {cfg.model.ablate})")
    ts = TrainSet(d["trainset"])
    ts.pre = replace(ts.pre, downsample=cfg.model.downsample)
    out = {}
    for split in ("train", "val"):
        idx = ts.indices(split)
        idx = idx[np.linspace(0, len(idx) - 1, min(per_split, len(idx))).astype(int)]
        zs, gates = [], []
        with torch.no_grad():
            for i in range(0, len(idx), 64):
                batch = prepare(ts.batch(idx[i:i + 64]), ts.info, ts.pre, False)
                if hidden:
                    batch["history"] = torch.full_like(batch["history"], -1)
                o = model(batch)
                zs.append(o["state"].float().numpy())
                if o["gate"] is not None:
                    gates.append(o["gate"].float().argmax(1).numpy())
        out[split] = (np.concatenate(zs), np.concatenate(gates) if gates else None,
                      np.asarray(ts.a["stage"][idx]).astype(int))
    return out, list(ts.spec.stages)


def fit_probe(z: np.ndarray, y: np.ndarray, classes: int, steps: int = 300):
    """Multinomial logistic regression (L-BFGS, a little weight decay) on standardised z: (predict function)."""
    import torch
    mu, sd = z.mean(0), z.std(0) + 1e-6
    x = torch.from_numpy((z - mu) / sd).float()
    t = torch.from_numpy(y).long()
    lin = torch.nn.Linear(x.shape[1], classes)
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(lin(x), t) + 1e-4 * lin.weight.square().sum()
        loss.backward()
        return loss
    opt.step(closure)
    return lambda zz: lin(torch.from_numpy((zz - mu) / sd).float()).argmax(1).detach().numpy()


def report(run: Path, hidden: bool, per_split: int):
    data, stages = tokens(run, hidden, per_split)
    (zt, _, yt), (zv, gv, yv) = data["train"], data["val"]
    pred = fit_probe(zt, yt, len(stages))(zv)
    per = "  ".join(f"{s} {np.mean(pred[yv == k] == k):.3f}" for k, s in enumerate(stages) if (yv == k).any())
    gate = f", gate {np.mean(gv == yv):.3f}" if gv is not None else ""
    majority = np.bincount(yv, minlength=len(stages)).max() / len(yv)   # what guessing the commonest stage scores
    print(f"{run}{' (history hidden)' if hidden else ''}: {len(yv)} validation samples; stage from z: probe "
          f"{np.mean(pred == yv):.3f}{gate} (the commonest stage alone: {majority:.3f})  [{per}]")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--hidden", action="store_true", help="hide the action history (all padding) from the model")
    ap.add_argument("--samples", type=int, default=3000, help="at most this many samples per split (default 3000)")
    args = ap.parse_args()
    import torch

    from collector import UserError
    torch.set_num_threads(2)
    try:
        for run in args.runs:
            report(run, args.hidden, args.samples)
    except UserError as e:
        print(f"stage_probe: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
