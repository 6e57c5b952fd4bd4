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

`--imported` runs the chain on an imported dataset too: each robot's demonstrations exported with `msbot export
lerobot --labels truth` and imported back with `msbot import lerobot` and no spec (the truth comes back as the
dataset's stage annotation, a human revision), labelled with the printed starting spec plus what a user adds to it
(the rules table; for two arms also both grippers and the arms' groups, as the printed spec knows one of each),
scored against the carried stages.

    .venv/bin/python bench/label_arm.py [--episodes 20] [--robot 5x1 --robot 7x1 --robot 6x2] [--imported] [--out DIR]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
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


def run(*argv) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert msbot([str(a) for a in argv]) == 0, argv
    return out.getvalue()


def score(root: Path, source: str, against: str = "truth") -> dict:
    return json.loads(run("label", "eval", root, "--source", source, "--against", against, "--json"))


def label(root: Path, spec: Path | None = None):
    task = ["--task", spec] if spec else []
    run("label", "changepoint", root, *task)
    run("label", "rules", root, *task)


def edited(printed: str, robot: str) -> str:
    """The printed starting spec with what a user adds: the robot spec's rules table and, where it has two arms, its
    grippers and groups (the printed spec names the first gripper and one arm)."""
    grippers = re.search(r"^gripper = .*$", robot, re.M).group(0)
    if grippers.startswith("gripper = ["):
        printed = re.sub(r"^gripper = .*$", grippers, printed, flags=re.M)
        groups = re.search(r"^groups = .*$", robot, re.M).group(0)
        printed = printed.replace('mode = "position"\n', f'mode = "position"\n{groups}\n', 1)   # in [action]
    return printed + "\n" + robot[robot.index("[rules.pick]"):]


def imported(root: Path) -> Path:
    """root through LeRobot and back: exported with its truth, imported with no spec, labelled with the printed
    starting spec as a user edits it; returns the imported dataset."""
    lerobot, back, spec = (root.with_name(f"{root.name}-{x}") for x in ("lerobot", "imported", "spec.toml"))
    run("export", "lerobot", root, lerobot, "--labels", "truth")
    run("import", "lerobot", lerobot, back)
    shape = root.name.removeprefix("arm-")
    robot = SPEC.read_text() if shape == "5x1" else pick_and_place_spec(*(int(x) for x in shape.split("x")))
    spec.write_text(edited(run("import", "lerobot", lerobot, "--print-spec"), robot))
    with Dataset(root) as a, Dataset(back) as b:   # the stages came back as they went out
        truth = sorted(a.catalog.newest(e.id, "truth").labels for e in a.catalog.episodes())
        assert truth == sorted(b.catalog.newest(e.id, "human").labels for e in b.catalog.episodes())
    label(back, spec)
    return back


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="the first demonstration's seed")
    ap.add_argument("--robot", action="append", metavar="JOINTSxARMS",
                    help="robot shape: joints per arm x arms (default: 5x1, 7x1 and 6x2)")
    ap.add_argument("--imported", action="store_true",
                    help="also through LeRobot and back: exported, imported with no spec, labelled, scored")
    ap.add_argument("--out", type=Path, help="write the datasets here and keep them (default: a temporary directory)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for shape in args.robot or ["5x1", "7x1", "6x2"]:
            root = (args.out or Path(tmp)) / f"arm-{shape}"
            write(root, args.episodes, args.seed, shape)
            label(root)
            size = robot_spec(shape)[0].action_vector.size
            rows.append((shape, size, "recorded", score(root, "changepoint"), score(root, "rule")))
            if args.imported:
                back = imported(root)
                rows.append((shape, size, "imported", score(back, "changepoint", "human"),
                             score(back, "rule", "human")))
    print(f"{'robot':>6} {'elements':>8} {'dataset':>8}  {'changepoint acc %':>17} {'F1@25':>6} {'bnd err':>7}  "
          f"{'rules acc %':>11} {'F1@25':>6} {'bnd err':>7}  rules target")
    ok = True
    for shape, size, kind, cp, rules in rows:
        hit = rules["accuracy"] >= RULES_TARGET
        ok &= hit
        print(f"{shape:>6} {size:>8} {kind:>8}  {100 * cp['accuracy']:>17.2f} {cp['f1']['25']:>6.1f} "
              f"{cp['mean_boundary_error']:>7.2f}  {100 * rules['accuracy']:>11.2f} {rules['f1']['25']:>6.1f} "
              f"{rules['mean_boundary_error']:>7.2f}  >= {100 * RULES_TARGET:.0f} % {'met' if hit else 'MISSED'}")
    print(f"{args.episodes} episodes per robot from seed {args.seed}; frame accuracy against the truth"
          + ("; imported: against the stages the import carried (the truth exported)" if args.imported else ""))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
