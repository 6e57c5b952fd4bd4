"""Labels on real recordings, scored against the references they carry.

Every sample under tests/data that imports without a hand-written spec or map comes in as the tests bring it in
(`msbot import lerobot`, `msbot import rosbag`, `msbot import msbot-code`), each into a dataset of its own; it is
labelled by change points (`msbot label changepoint`; with named actions also `--moves`, the measured moves), with
`--llm` also by SmolLM2 (`msbot label llm --backend local`) where the spec has named actions, and scored with
`msbot label eval` (frame accuracy, F1@{10,25,50}, Edit) against the reference the sample has:

  human  stage labels carried on import (a LeRobot dataset's `subtask_index`, or `language_persistent` rows of style
         "subtask"); none of the public samples here has any (no small public LeRobot dataset with subtask
         annotations was found on GitHub; Hugging Face's hub, where such datasets live, is out of reach here)
  rule   the spec's rule set: the MS-Bot code's own takes (real teleoperation of an xArm) are scored against the
         code's rule stages (`--rules code`), as the code labels them

A sample with neither is labelled and listed without a score. Target: every sample comes in and is labelled with
nothing written by hand, and change points score at least 90 % frame accuracy on every sample with a reference. An episode the LLM could not label gets the rule
labels, flagged (its row counts the fallbacks): against the rules it scores what they do. Left out:
rosbag1-ubiquity-fiducials-images (one camera frame, no topic to take steps from: it needs a map).

    .venv/bin/python bench/label_real.py [--llm] [--only NAME ...] [--out DIR] [--json FILE]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from collector import Dataset  # noqa: E402
from collector.cli import main as msbot_main  # noqa: E402

DATA = ROOT / "tests" / "data"


@dataclass(frozen=True)
class Sample:
    name: str
    command: str            # msbot import COMMAND
    path: Path
    origin: str
    rules: str | None = None   # the rule set whose stages are this sample's reference (named actions only)
    options: tuple = ()


SAMPLES = [
    Sample("msbot-code pour", "msbot-code", DATA / "msbot-code/data/pour", "real: xArm teleoperation, MS-Bot code",
           rules="code"),
    Sample("msbot-code peg", "msbot-code", DATA / "msbot-code/data/peg", "real: xArm teleoperation, MS-Bot code",
           rules="code"),
    Sample("lerobot techin517", "lerobot", DATA / "lerobot-v30-so101-techin517-novideo",
           "real: SO-101, lerobot-record"),
    Sample("lerobot nimicurtis", "lerobot", DATA / "lerobot-v30-so101-nimicurtis-ros2conv",
           "real: SO-101 (state constant)"),
    Sample("rosbag1 fetch", "rosbag", DATA / "rosbag1-fetch-calibration-jointstate/calibration_poses.bag",
           "real: Fetch calibration poses"),
    Sample("lerobot 0.3.3 v2.1", "lerobot", DATA / "lerobot-v21-lerobot-0.3.3-so101", "synthetic: lerobot's writer"),
    Sample("lerobot 0.7.1 v3.0", "lerobot", DATA / "lerobot-v30-lerobot-0.7.1-so101", "synthetic: lerobot's writer"),
    Sample("lerobot kalanos v2.0", "lerobot", DATA / "lerobot-v20-kalanos-tiny-synthetic", "synthetic fixture"),
    Sample("lerobot kalanos v2.1", "lerobot", DATA / "lerobot-v21-kalanos-tiny-synthetic", "synthetic fixture"),
    Sample("mcap kalanos", "rosbag", DATA / "mcap-ros2-kalanos-tiny-synthetic/mcap_tiny.mcap", "synthetic fixture"),
    Sample("rosbag1 deepen", "rosbag", DATA / "rosbag1-deepen-grade-synthetic/sample_ros1.bag", "synthetic fixture"),
    Sample("rosbag2 deepen db3", "rosbag", DATA / "rosbag2-deepen-grade-synthetic-db3", "synthetic fixture"),
    Sample("mcap deepen", "rosbag", DATA / "mcap-ros2-deepen-grade-synthetic/sample.mcap", "synthetic fixture"),
]


def msbot(*args, capture: bool = False):
    """Run one msbot command in this process (its progress bars show as they do for a user); with capture, return
    what it printed on stdout."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out) if capture else contextlib.nullcontext():
        rc = msbot_main([str(a) for a in args])
    if rc != 0:
        raise SystemExit(f"msbot {' '.join(map(str, args))}: exit code {rc}")
    return out.getvalue()


def sim_example(task: str, work: Path) -> Path:
    """One scripted simulator demonstration of the task: the LLM's in-context example (each real sample holds one
    take of its task, and the example cannot be the episode labelled)."""
    root = work / "examples"
    with Dataset(root, create=True) as ds:
        for row in ds.catalog.episodes(task=task):
            return ds.path_of(row)
    msbot("collect", root, "--task", task, "--teleop", "scripted", "--episodes", "1", "--seed", "0")
    with Dataset(root) as ds:
        return ds.path_of(ds.catalog.episodes(task=task)[0])


def score(root: Path, source: str, against: str) -> dict:
    r = json.loads(msbot("label", "eval", root, "--source", source, "--against", against, "--json", capture=True))
    return {"accuracy": 100 * r["accuracy"], "f1": r["f1"], "edit": r["edit"], "fallbacks": r["fallbacks"]}


def label_sample(sample: Sample, root: Path, work: Path, llm: bool = False) -> dict:
    """Import the sample into root, label it every way its spec allows and score each against its reference."""
    msbot("import", sample.command, sample.path, root, *sample.options)
    with Dataset(root) as ds:
        rows = ds.catalog.episodes()
        with ds.open(rows[0].id) as ep:
            spec = ep.spec
        imported = any(ds.catalog.newest(r.id, "human") for r in rows)
    out = {"sample": sample.name, "origin": sample.origin, "task": spec.name, "episodes": len(rows),
           "steps": sum(r.n_steps for r in rows), "reference": None, "scores": {}}
    if imported:
        out["reference"] = "human (imported)"
        reference = "human"
    elif sample.rules and spec.discrete:
        msbot("label", "rules", root, "--rules", sample.rules)
        out["reference"] = f"rule ({sample.rules})"
        reference = "rule"
    else:
        reference = None

    methods = [("changepoint", ("label", "changepoint", root))]
    if spec.discrete:
        methods.append(("changepoint --moves", ("label", "changepoint", root, "--moves")))
    for name, argv in methods:
        msbot(*argv)
        if reference:
            out["scores"][name] = score(root, "changepoint", reference)
    if llm and spec.discrete:
        example = sim_example(spec.name, work)
        msbot("label", "llm", root, "--backend", "local", "--jobs", "1", "--example", example,
              *(("--rules", sample.rules) if sample.rules else ()))
        if reference:
            out["scores"]["llm"] = score(root, "llm", reference)
    return out


def print_tables(results: list[dict]):
    """A table per sample: a row per labelling, scored against the sample's reference."""
    from rich import box
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table
    console = Console()
    for r in results:
        t = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, collapse_padding=True, title_justify="left",
                  title=f"[bold]{escape(r['sample'])}[/]: {escape(r['origin'])}, {r['episodes']} episodes")
        for col in ("labels", "steps", "reference"):
            t.add_column(col, no_wrap=True)
        for col in ("acc %", "F1@10", "F1@25", "F1@50", "edit"):
            t.add_column(col, justify="right")
        if not r["scores"]:
            t.add_row("changepoint", str(r["steps"]), "none", *["-"] * 5)
        for name, s in r["scores"].items():
            fallbacks = f" ({s['fallbacks']} fallback{'s' * (s['fallbacks'] != 1)})" if s["fallbacks"] else ""
            t.add_row(name + fallbacks, str(r["steps"]),
                      r["reference"], f"{s['accuracy']:.2f}", *(f"{s['f1'][k]:.1f}" for k in ("10", "25", "50")),
                      f"{s['edit']:.1f}")
        console.print(t)
        console.print()


TARGET_ACCURACY = 90.0   # % of frames, the bar every labeller is held to on the simulator


def target_line(results: list[dict], chosen: int) -> str:
    """The target beside the figure: every sample imported and labelled with nothing written by hand, and change
    points at least TARGET_ACCURACY % right on every sample that carries a reference."""
    scored = [r["scores"]["changepoint"]["accuracy"] for r in results if "changepoint" in r["scores"]]
    low = min(scored, default=float("nan"))
    met = len(results) == chosen and scored and low >= TARGET_ACCURACY
    return (f"target: every sample imported and labelled, change points >= {TARGET_ACCURACY:g} % frame accuracy "
            f"where a reference exists: {'met' if met else 'NOT met'} ({len(results)} of {chosen} labelled; "
            f"{len(scored)} with a reference, lowest {low:.2f} %)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--llm", action="store_true", help="also label with SmolLM2 where the spec has named actions")
    ap.add_argument("--only", action="append", metavar="NAME", help="only this sample (repeatable): "
                    + ", ".join(s.name for s in SAMPLES))
    ap.add_argument("--out", type=Path, help="keep the datasets here (default: a temporary directory)")
    ap.add_argument("--json", type=Path, help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    chosen = [s for s in SAMPLES if not args.only or s.name in args.only]
    unknown = set(args.only or ()) - {s.name for s in SAMPLES}
    if unknown:
        ap.error(f"--only {sorted(unknown)[0]!r}: no such sample")
    with tempfile.TemporaryDirectory(prefix="label-real-") as tmp:
        work = args.out or Path(tmp)
        results = []
        for k, sample in enumerate(chosen, 1):
            print(f"[{k}/{len(chosen)}] {sample.name}: {sample.path.relative_to(ROOT)}", file=sys.stderr, flush=True)
            results.append(label_sample(sample, work / sample.name.replace(" ", "-"), work, args.llm))
    print_tables(results)
    print(target_line(results, len(chosen)))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
