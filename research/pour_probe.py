"""Is the held mass observable? Pouring's stop depends on the poured mass, which no camera sees (the target cup is
opaque): with the initial mass given, poured = initial - held, and the held load is what the gel feels. A probe
(trainer/probe.py: small CNN + linear readout) regresses the simulator's held mass (truth `source_mass_g`) from the
newest tactile frame, prepared as the policy's input, on the samples from the flow's start on (the label's
`holding_still` and `end_pouring` stages, where the held mass changes and the stop is decided), at the policy's
resolution (the crop pooled by 2), trained there on randomly cropped and colour-jittered frames as the policy is by
default, and at the crop's full size; the colour view, which cannot see inside the cups,
as a control. The demonstrator stops within ~2 g and the target is 5 g, so a policy needs the held mass to ~2 g.

    .venv/bin/python research/pour_probe.py [--trainset runs/variants-pouring/trainsets/pouring] [--steps 600]
        [--seeds 3]

Prints the probes' validation RMSE (median over seeds) beside the spread of the held mass itself.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def held_mass(ts) -> np.ndarray:
    """Each sample's held mass from its episode's simulator truth at the sample's step."""
    from collector.format.episode import Episode
    episode, step = np.asarray(ts.a["episode"]), np.asarray(ts.a["step"])
    out = np.full(len(step), np.nan, np.float32)
    for k, e in enumerate(ts.manifest["episodes"]):
        with Episode(Path(ts.manifest["dataset"]) / e["path"]) as ep:
            truth = {t.value["step"]: t.value["state"]["source_mass_g"] for t in ep.read("truth")}
        rows = np.flatnonzero(episode == k)
        known = np.array(sorted(truth))
        newest = np.maximum(np.searchsorted(known, step[rows], side="right") - 1, 0)   # at or before the step
        out[rows] = np.array([truth[t] for t in known])[newest]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trainset", type=Path, default=ROOT / "runs/variants-pouring/trainsets/pouring")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    import torch

    from collector import load_task
    from trainer.probe import probe
    from trainer.trainset import TrainSet
    torch.set_num_threads(1)
    if not (args.trainset / "manifest.json").exists():
        sys.exit(f"pour_probe: {args.trainset}: not a training set (no manifest.json); run bench/variants.py first")
    ts = TrainSet(args.trainset)
    held = held_mass(ts)
    stages = list(load_task(ts.manifest["task"]).stages)
    rows = np.flatnonzero(np.asarray(ts.a["stage"]) >= stages.index("holding_still"))
    split = np.asarray(ts.a["split"])[rows]
    print(f"{len(rows)} samples from the flow's start on ({int((split == 0).sum())} train, {int((split == 1).sum())} "
          f"validation); held mass spread (std) {held[rows][split == 1].std():.2f} g")
    for name, modality, downsample, augmented in (("tactile, 64x48 (the policy's)", "tactile", 2, False),
                                                  ("tactile, 64x48, cropped+jittered", "tactile", 2, True),
                                                  ("tactile, 128x96", "tactile", 1, False),
                                                  ("colour, 64x48 (control)", "rgb", 2, False)):
        runs = [probe(ts, modality, held, steps=args.steps, downsample=downsample, seed=s, rows=rows,
                      augmented=augmented)
                for s in range(args.seeds)]
        rmse = [r["rmse"] for r in runs]
        each = ", ".join(f"{x:.2f}" for x in rmse)
        print(f"  {name:34s} held mass RMSE {statistics.median(rmse):.2f} g (runs {each}; train "
              f"{statistics.median(r['train_rmse'] for r in runs):.2f} g)", flush=True)


if __name__ == "__main__":
    main()
