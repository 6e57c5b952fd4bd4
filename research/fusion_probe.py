"""Where a trained policy loses the peg's position: linear probes on what each part of its model holds.

    python research/fusion_probe.py RUN [RUN ...] [--samples N]

For each run, its model (best checkpoint) encodes samples of its training set's training and validation splits,
prepared as at inference (centre crop, no jitter). A ridge regression then reads the peg tip's offset from the hole
(dx, dy in cm, from the episodes' simulator truth) from each modality's token, from all tokens side by side, and from
the input of the action head (MS-Bot: the attention-weighted fused token; Concat and MULSA: every token; Du et al.:
the LSTM's state). The regularisation is chosen on the training split (5-fold); the figure is the validation RMSE.
A representation that reads dx or dy much worse than the tokens it is made from is where the model loses it: one x
or y step is 0.375 cm and the hole admits the peg within 0.3 cm.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LAMBDAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)


def offsets(ts, rows) -> np.ndarray:
    """[N, 2] tip-minus-base (dx, dy) in cm at each sample's step, from its episode's truth stream."""
    from collector.format.episode import Episode
    episodes, steps = np.asarray(ts.a["episode"])[rows], np.asarray(ts.a["step"])[rows]
    out = np.zeros((len(rows), 2))
    for e in np.unique(episodes):
        with Episode(Path(ts.manifest["dataset"]) / ts.manifest["episodes"][e]["path"]) as ep:
            truth = ep.read("truth")
        tip = np.array([t.value["state"]["peg_tip_m"][:2] for t in truth])
        base = np.array([t.value["state"]["base_m"][:2] for t in truth])
        at = np.flatnonzero(episodes == e)
        k = np.clip(steps[at], 0, len(truth) - 1)
        out[at] = 100 * (tip[k] - base[k])
    return out


def features(model, ts, rows, info, pre) -> dict[str, np.ndarray]:
    import torch

    from trainer.model import prepare
    from trainer.train import to_device
    seen = {}
    hook = model.head.register_forward_hook(lambda mod, inp, out: seen.__setitem__("head", inp[0]))
    names = [m for m, _, _ in info.modalities]
    feats = {n: [] for n in [*names, "all tokens", "head input"]}
    with torch.no_grad():
        for i in range(0, len(rows), 128):
            batch = prepare(to_device(ts.batch(rows[i:i + 128]), "cpu"), info, pre, False)
            tok = model.tokens(batch)                      # [B, M, T, D]
            model.fuse(tok, batch)
            last = tok[:, :, -1]
            for j, n in enumerate(names):
                feats[n].append(last[:, j].numpy())
            feats["all tokens"].append(last.flatten(1).numpy())
            feats["head input"].append(seen["head"].flatten(1).numpy())
    hook.remove()
    return {k: np.concatenate(v) for k, v in feats.items()}


def ridge_rmse(xtr, ytr, xva, yva) -> np.ndarray:
    """Per target column, the validation RMSE of a ridge fit whose lambda 5-fold cross-validation on train chose."""
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    xtr, xva = (xtr - mu) / sd, (xva - mu) / sd
    ym = ytr.mean(0)

    def fit(x, y, lam):
        return np.linalg.solve(x.T @ x + lam * len(x) * np.eye(x.shape[1]), x.T @ (y - ym))
    folds = np.arange(len(xtr)) % 5
    best = []
    for c in range(ytr.shape[1]):
        cv = [np.mean([np.mean((xtr[folds == f] @ fit(xtr[folds != f], ytr[folds != f, c:c + 1], lam)
                                + ym[c] - ytr[folds == f, c:c + 1]) ** 2) for f in range(5)]) for lam in LAMBDAS]
        best.append(LAMBDAS[int(np.argmin(cv))])
    return np.array([np.sqrt(np.mean((xva @ fit(xtr, ytr[:, c:c + 1], lam) + ym[c] - yva[:, c:c + 1]) ** 2))
                     for c, lam in enumerate(best)])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--samples", type=int, default=3000, help="training samples to fit on (all validation ones)")
    args = ap.parse_args()
    import torch

    from collector.errors import UserError
    from trainer.config import load_run
    from trainer.trainset import TrainSet
    torch.set_num_threads(2)
    for run in args.runs:
        try:
            model, cfg, d, info, pre = load_run(run)
            ts = TrainSet(d["trainset"])
        except UserError as e:
            print(f"fusion_probe: error: {e}", file=sys.stderr)
            return 2
        if info.name != "peg_insertion":
            print(f"fusion_probe: error: {run}: a {info.name} run; the probe reads the peg's offset", file=sys.stderr)
            return 2
        ts.pre = pre
        rng = np.random.default_rng(0)
        tr = ts.indices("train")
        tr = np.sort(rng.choice(tr, min(args.samples, len(tr)), replace=False))
        va = ts.indices("val")
        ytr, yva = offsets(ts, tr), offsets(ts, va)
        ftr, fva = features(model, ts, tr, info, pre), features(model, ts, va, info, pre)
        print(f"{run} ({cfg.model.method}{'/' + cfg.model.ablate if cfg.model.ablate else ''}): "
              f"{len(tr)} train / {len(va)} val samples; spread dx {yva[:, 0].std():.2f}, dy {yva[:, 1].std():.2f} cm")
        for name in ftr:
            r = ridge_rmse(ftr[name], ytr, fva[name], yva)
            print(f"  {name:12s} ({ftr[name].shape[1]:4d} dims): dx RMSE {r[0]:.3f} cm, dy RMSE {r[1]:.3f} cm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
