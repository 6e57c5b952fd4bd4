"""Is the peg's lateral offset observable? A probe (trainer/probe.py: small CNN + linear readout) regresses the
lateral position y from the newest depth frame, prepared as the policy's input, under the depth window the
training set chose (the moving foreground's range) and under the whole-frame window the trainer used before
(0 mm to the frames' 99th percentile, the far background). The hole admits the peg within 0.3 cm of its axis and
one y step is 0.375 cm, so a policy needs the offset to better than half a step (0.19 cm). The same question for x,
which only the colour camera shows (56 cm across its 140 px, against the depth camera's 28 cm for y): the gripper's
x from the newest colour frame, at the policy's input resolution (64x48, the crop pooled by 2) and at the crop's
full 128x96. (x is the arm's absolute position; the base's place along x, a second read from the same image, adds to
what a policy must get right.)

    .venv/bin/python research/peg_probe.py [--episodes 12] [--steps 400] [--seeds 3] [--trainset DIR]

Prints the probes' validation RMSE (median over seeds) beside the spread of the axis itself.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def record(tmp: Path, n: int) -> Path:
    from collector import Dataset, load_task
    from collector.record.scripted import record_scripted
    from trainer.trainset import BuildOptions, build
    spec = load_task("peg_insertion")
    with Dataset(tmp / "peg", create=True) as ds:
        for k in range(n):
            record_scripted(ds, spec, spec.resolve_params({}), seed=k)
    build(tmp / "peg", tmp / "peg.ts", BuildOptions(split=(n - n // 4, n // 4), labels=("truth",)))
    return tmp / "peg.ts"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--trainset", type=Path, help="a peg training set with a validation split (else recorded)")
    args = ap.parse_args()
    import numpy as np
    import torch

    from trainer.probe import probe_pose
    from trainer.trainset import TrainSet
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        ts = TrainSet(args.trainset or record(Path(tmp), args.episodes))
        whole = [0.0, float(np.percentile(np.asarray(ts.a["frames_depth"]), 99))]
        print(f"{ts.manifest['counts']} samples; y spread (std) in the validation split, cm:")
        for name, window, kp in (("foreground, keypoints", ts.info.depth_range_mm, True),
                                 ("foreground, avg pool", ts.info.depth_range_mm, False),
                                 ("whole frame, avg pool", whole, False)):
            runs = [probe_pose(ts, "depth", 1, steps=args.steps, window=window, seed=s, keypoints=kp)
                    for s in range(args.seeds)]
            rmse = [100 * r["rmse"] for r in runs]
            each = ", ".join(f"{x:.3f}" for x in rmse)
            print(f"  {name:22s} [{window[0]:6.0f}, {window[1]:6.0f}] mm: y RMSE {statistics.median(rmse):.3f} cm "
                  f"(runs {each}; y std {100 * runs[0]['std']:.2f} cm)", flush=True)
        print("x from the colour view (keypoints):")
        for name, downsample in (("64x48 (the policy's)", 2), ("128x96", 1)):
            runs = [probe_pose(ts, "rgb", 0, steps=args.steps, downsample=downsample, seed=s) for s in range(args.seeds)]
            rmse = [100 * r["rmse"] for r in runs]
            each = ", ".join(f"{x:.3f}" for x in rmse)
            print(f"  {name:22s} x RMSE {statistics.median(rmse):.3f} cm (runs {each}; x std "
                  f"{100 * runs[0]['std']:.2f} cm)", flush=True)


if __name__ == "__main__":
    main()
