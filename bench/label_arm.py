"""Change points and rules over motion primitives on robots of other shapes: synthetic joint-space pick-and-place
demonstrations whose stages are known, labelled by `msbot label changepoint` (the default for a spec whose actions
are continuous vectors) and by `msbot label rules` (the spec's rules over the primitives `msbot label primitives`
prints), each scored against the truth with `msbot label eval`.

The demonstrations (collector.record.synthetic.pick_and_place) are an arm in joint space as LeRobot records an
SO-101 (tests/data/specs/so101_pick.toml, the default robot: five joints and a gripper): reach, grasp, transport and
release with minimum-jerk moves of random durations and targets, an operator's tremor, sensor noise and the state two
steps behind the commands, 30 Hz; the truth goes to /truth. `--robot 7x1` is an arm of 7 joints and a gripper,
`6x2` two such arms of 6 joints (14 elements, two grippers, an ALOHA's shape), each with the spec
pick_and_place_spec writes. Cameras are written small and slow (they carry no signal here).

    .venv/bin/python bench/label_arm.py [--episodes 20] [--robot 5x1 --robot 7x1 --robot 6x2] [--out DIR]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from collector import Dataset, load_task, parse_task  # noqa: E402
from collector.cli import main as msbot  # noqa: E402
from collector.progress import track  # noqa: E402
from collector.record.synthetic import make_episode, pick_and_place, pick_and_place_spec  # noqa: E402

SPEC = ROOT / "tests" / "data" / "specs" / "so101_pick.toml"
RULES_TARGET = 0.90    # rules over primitives on the synthetic truth: frame accuracy at least this


def robot_spec(shape: str):
    joints, arms = (int(x) for x in shape.split("x"))
    if (joints, arms) == (5, 1):
        return load_task(SPEC), joints, arms
    return parse_task(pick_and_place_spec(joints, arms), f"<pick_and_place_spec({joints}, {arms})>"), joints, arms


def write(root: Path, n: int, seed0: int = 0, shape: str = "5x1") -> Path:
    spec, joints, arms = robot_spec(shape)
    with Dataset(root, create=True) as ds:
        for k in track(range(n), f"writing demonstrations ({shape})"):
            actions, states, truth = pick_and_place(seed0 + k, spec.control_hz, joints, arms)
            make_episode(ds, spec, actions, truth=truth, states=states, episode_id=f"pick-{seed0 + k:03d}",
                         seed=k, size=(32, 24), rates={"front": 2.0, "wrist": 2.0})
    return root


def score(root: Path, source: str) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert msbot(["label", "eval", str(root), "--source", source, "--against", "truth", "--json"]) == 0
    return json.loads(out.getvalue())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="the first demonstration's seed")
    ap.add_argument("--robot", action="append", metavar="JOINTSxARMS",
                    help="robot shape: joints per arm x arms (default: 5x1, 7x1 and 6x2)")
    ap.add_argument("--out", type=Path, help="write the datasets here and keep them (default: a temporary directory)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for shape in args.robot or ["5x1", "7x1", "6x2"]:
            root = (args.out or Path(tmp)) / f"arm-{shape}"
            write(root, args.episodes, args.seed, shape)
            with contextlib.redirect_stdout(io.StringIO()):
                assert msbot(["label", "changepoint", str(root)]) == 0
                assert msbot(["label", "rules", str(root)]) == 0
            cp, rules = score(root, "changepoint"), score(root, "rule")
            rows.append((shape, robot_spec(shape)[0].action_vector.size, cp, rules))
    print(f"{'robot':>6} {'elements':>8}  {'changepoint acc %':>17} {'F1@25':>6} {'bnd err':>7}  "
          f"{'rules acc %':>11} {'F1@25':>6} {'bnd err':>7}  rules target")
    ok = True
    for shape, size, cp, rules in rows:
        hit = rules["accuracy"] >= RULES_TARGET
        ok &= hit
        print(f"{shape:>6} {size:>8}  {100 * cp['accuracy']:>17.2f} {cp['f1']['25']:>6.1f} "
              f"{cp['mean_boundary_error']:>7.2f}  {100 * rules['accuracy']:>11.2f} {rules['f1']['25']:>6.1f} "
              f"{rules['mean_boundary_error']:>7.2f}  >= {100 * RULES_TARGET:.0f} % {'met' if hit else 'MISSED'}")
    print(f"{args.episodes} episodes per robot from seed {args.seed}; frame accuracy against the truth")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
