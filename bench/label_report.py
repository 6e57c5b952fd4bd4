"""The labeler's README report, measured on simulated demonstrations (or on a dataset you give):

  - prompt tokens per episode, with and without run-length compression (SmolLM2's tokenizer; real APIs differ a bit)
  - rule accuracy against the physics truth (each rule set of the spec)
  - SmolLM2-135M's accuracy against the rule labels, with and without compression (a tiny model that checks the
    path end to end; it says nothing about what a capable model reaches: the paper reports 99.65% compressed)
  - change-point accuracy against truth, for tasks without rules

Runs on a private copy of the dataset (the episodes are linked, the catalog copied), so no SmolLM2 label ever lands
in your catalog.

    .venv/bin/python bench/label_report.py                     # records 6 demonstrations per task in the sim
    .venv/bin/python bench/label_report.py --quick             # 2 per task
    .venv/bin/python bench/label_report.py --dataset DATA      # your demonstrations (with truth where recorded)
"""
from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, load_task  # noqa: E402
from labeler import changepoint, rules  # noqa: E402
from labeler.backends import BackendConfig, make_backend  # noqa: E402
from labeler.evaluate import evaluate  # noqa: E402
from labeler.llm import ExamplePicker, LLMConfig, label_dataset  # noqa: E402
from labeler.prompt import PromptConfig, build_prompt  # noqa: E402
from labeler.store import load_target  # noqa: E402

SMALL_SENSORS = {"sensors": {"rgb_size": (80, 60), "depth_size": (80, 60), "tactile_size": (80, 60),
                             "audio_hz": 8000}}


def private_copy(src: Path, dst: Path) -> Dataset:
    """A dataset whose episodes link to the source's and whose catalog is a consistent copy of it."""
    Dataset(src).close()   # validates the source
    (dst / "episodes").mkdir(parents=True)
    for f in (src / "episodes").glob("*.mcap"):
        (dst / "episodes" / f.name).symlink_to(f.resolve())
    with sqlite3.connect(src / "catalog.sqlite") as a, sqlite3.connect(dst / "catalog.sqlite") as b:
        a.backup(b)
    return Dataset(dst)


def record(dst: Path, tasks, n: int) -> Dataset:
    from collector.record.scripted import record_scripted
    from collector.progress import progress
    ds = Dataset(dst, create=True)
    with progress() as p:
        bar = p.add_task("recording sim demonstrations", total=n * len(tasks), status="")
        for task in tasks:
            spec = load_task(task)
            settings = [dict(zip(spec.parameters, vals)) for vals in _product([p.values for p in spec.parameters.values()])]
            for k in range(n):
                params = spec.resolve_params({key: str(v) for key, v in settings[k % len(settings)].items()})
                row = record_scripted(ds, spec, params, seed=k, sim_params=SMALL_SENSORS)
                p.update(bar, advance=1, status=f"{row.id} {row.n_steps} steps")
    return ds


def _product(lists):
    out = [[]]
    for values in lists:
        out = [o + [v] for o in out for v in values]
    return out


def pct(x):
    return "n/a" if x is None else f"{100 * x:.2f}%"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", help="measure on this dataset (a private copy) instead of recording sim demos")
    ap.add_argument("--episodes", type=int, default=6, help="sim demonstrations per task (default 6)")
    ap.add_argument("--tasks", default="pouring,peg_insertion")
    ap.add_argument("--quick", action="store_true", help="2 demonstrations per task, no retries")
    ap.add_argument("--no-llm", action="store_true", help="skip the SmolLM2 runs")
    ap.add_argument("--json", help="also write the numbers to this JSON file")
    args = ap.parse_args(argv)
    n = 2 if args.quick else args.episodes
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    work = Path(tempfile.mkdtemp(prefix="label-report-"))
    t0 = time.time()
    ds = private_copy(Path(args.dataset), work / "ds") if args.dataset else record(work / "ds", tasks, n)
    report = {"dataset": args.dataset or f"sim, {n} scripted demonstrations per task", "tasks": {}}
    by_task: dict[str, list] = {}
    for row in ds.catalog.episodes():
        by_task.setdefault(row.task, []).append(row.id)

    for task, eps in sorted(by_task.items()):
        spec = load_task(task)
        out = report["tasks"][task] = {"episodes": len(eps),
                                       "steps": sum(ds.catalog.episode(e).n_steps for e in eps)}
        has_truth = all(ds.catalog.newest(e, "truth") for e in eps)
        for name in spec.rules:
            rules.label_dataset(ds, name, eps)
            if has_truth:
                out[f"rules_{name}_vs_truth"] = evaluate(ds, "rule", "truth", eps)
        rules.label_dataset(ds, None, eps)          # the default rule set is the newest: the LLM's reference
        for sensors in (False, True):
            changepoint.label_dataset(ds, changepoint.ChangepointConfig(sensors=sensors), eps)
            if has_truth:
                out[f"changepoint_{'sensors' if sensors else 'actions'}_vs_truth"] = \
                    evaluate(ds, "changepoint", "truth", eps)

        if args.no_llm:
            continue
        backend = make_backend(BackendConfig("local"))
        picker = ExamplePicker(ds)
        for compress in (True, False):
            key = "compressed" if compress else "uncompressed"
            tokens = []
            for e in eps:
                target = load_target(ds, ds.catalog.episode(e))
                prompt = build_prompt(target.spec, target.actions, picker(target), PromptConfig(compress=compress))
                tokens.append(backend.count_tokens(prompt.messages))
            out[f"prompt_tokens_{key}"] = {"mean": float(np.mean(tokens)), "max": int(max(tokens)),
                                           "fits_4096": int(sum(t < 4096 - 300 for t in tokens))}
            cfg = LLMConfig(prompt=PromptConfig(compress=compress), jobs=1, retries=0 if args.quick else 1,
                            use_cache=False)
            t = time.time()
            s = label_dataset(ds, BackendConfig("local"), cfg, eps, backend=backend)
            r = evaluate(ds, "llm", "rule", eps)
            r["seconds"] = round(time.time() - t, 1)
            r["fallback_errors"] = [f["errors"][-1] for f in s["fallback"]]
            valid = [row for row in r["rows"] if not row["fallback"]]
            r["accuracy_answered"] = (sum(x["matching"] for x in valid) / sum(x["n_steps"] for x in valid)
                                      if valid else None)
            out[f"smollm2_{key}_vs_rules"] = r

    report["seconds"] = round(time.time() - t0, 1)
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    ds.close()
    return 0


def print_report(report):
    print(f"\nLabel report ({report['dataset']}; {report['seconds']} s)\n")
    print("| task | measure | value |")
    print("|---|---|---|")
    for task, out in report["tasks"].items():
        print(f"| {task} | episodes / steps | {out['episodes']} / {out['steps']} |")
        for key, v in out.items():
            if key.startswith("prompt_tokens"):
                print(f"| {task} | {key.replace('_', ' ')} per episode | mean {v['mean']:.0f}, max {v['max']} "
                      f"({v['fits_4096']}/{out['episodes']} fit SmolLM2's 4096 context) |")
            elif isinstance(v, dict) and "accuracy" in v:
                extra = ""
                if "fallbacks" in v and key.startswith("smollm2"):
                    extra = (f"; {v['fallbacks']} fallbacks to rules, accuracy of answered "
                             f"{pct(v['accuracy_answered'])}, {v['seconds']} s")
                print(f"| {task} | {key.replace('_', ' ')} | frame accuracy {pct(v['accuracy'])}, boundary error "
                      f"mean {v['mean_boundary_error']} / worst {v['worst_boundary_error']} steps{extra} |")


if __name__ == "__main__":
    sys.exit(main())
