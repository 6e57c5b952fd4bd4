"""The change-point labeller on a robot of another shape: synthetic joint-space pick-and-place demonstrations whose
stages are known, labelled by `msbot label changepoint` (the default for a spec whose actions are continuous
vectors) and scored against the truth with `msbot label eval`.

The demonstrations (collector.record.synthetic.pick_and_place) are a 6-joint arm in joint space as LeRobot records
an SO-101 (tests/data/specs/so101_pick.toml): reach, grasp, transport and release with minimum-jerk moves of random
durations and targets, an operator's tremor, sensor noise and the state two steps behind the commands, 30 Hz; the
truth goes to /truth. Cameras are written small and slow (they carry no signal here).

    .venv/bin/python bench/label_arm.py [--episodes 20] [--out DIR]     # DIR kept for msbot info / view / eval
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from collector import Dataset, load_task  # noqa: E402
from collector.cli import main as msbot  # noqa: E402
from collector.progress import track  # noqa: E402
from collector.record.synthetic import make_episode, pick_and_place  # noqa: E402

SPEC = ROOT / "tests" / "data" / "specs" / "so101_pick.toml"


def write(root: Path, n: int, seed0: int = 0) -> Path:
    spec = load_task(SPEC)
    with Dataset(root, create=True) as ds:
        for k in track(range(n), "writing demonstrations"):
            actions, states, truth = pick_and_place(seed0 + k, spec.control_hz)
            make_episode(ds, spec, actions, truth=truth, states=states, episode_id=f"pick-{seed0 + k:03d}",
                         seed=k, size=(32, 24), rates={"front": 2.0, "wrist": 2.0})
    return root


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="the first demonstration's seed")
    ap.add_argument("--out", type=Path, help="write the dataset here and keep it (default: a temporary directory)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp) / "arm"
        write(root, args.episodes, args.seed)
        assert msbot(["label", "changepoint", str(root)]) == 0
        sys.exit(msbot(["label", "eval", str(root), "--source", "changepoint", "--against", "truth"]))


if __name__ == "__main__":
    main()
