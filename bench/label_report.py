"""The labeller's README report, measured on simulated demonstrations (or on a dataset you give), against the
simulator's truth (source `truth`):

  - prompt tokens per episode in each LLM mode (SmolLM2's tokenizer; real APIs differ a bit)
  - rules and change points against the truth
  - each offline model (SmolLM2-135M, Gemma 3 270M) in each mode (indices: the model points at run indices;
    candidates: change points propose, the model chooses): frame accuracy, F1@25, Edit, rule fallbacks and seconds
    per episode, beside the targets: frame accuracy >= 90 % and >= the change points' (on the same actions)

Runs on a private copy of the dataset (the episodes are linked, the catalog and journal copied), so no model's label
ever lands in your catalog.

    .venv/bin/python bench/label_report.py                      # records 20 demonstrations per task in the sim
    .venv/bin/python bench/label_report.py --quick              # 3 per task, SmolLM2 only
    .venv/bin/python bench/label_report.py --save DATA          # keep the recorded demonstrations in DATA
    .venv/bin/python bench/label_report.py --dataset DATA       # your demonstrations (with truth where recorded)
    .venv/bin/python bench/label_report.py --models smollm2 --modes candidates
"""
from __future__ import annotations

import argparse
import json
import shutil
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
from labeler.llm import ExamplePicker, LLMConfig, label_dataset, make_prompt  # noqa: E402
from labeler.prompt import PromptConfig  # noqa: E402
from labeler.store import load_target  # noqa: E402

SMALL_SENSORS = {"sensors": {"rgb_size": (80, 60), "depth_size": (80, 60), "tactile_size": (80, 60),
                             "audio_hz": 8000}}
TARGET_ACCURACY = 0.90
MODELS = {"smollm2": "SmolLM2-135M", "gemma3-270m": "Gemma 3 270M"}


def private_copy(src: Path, dst: Path) -> Dataset:
    """A dataset whose episodes link to the source's and whose catalog and journal are consistent copies of it."""
    Dataset(src).close()   # validates the source
    (dst / "episodes").mkdir(parents=True)
    for f in (src / "episodes").glob("*.mcap"):
        (dst / "episodes" / f.name).symlink_to(f.resolve())
    with sqlite3.connect(src / "catalog.sqlite") as a, sqlite3.connect(dst / "catalog.sqlite") as b:
        a.backup(b)
    if (src / "journal.jsonl").exists():   # the catalog checks itself against its journal
        shutil.copyfile(src / "journal.jsonl", dst / "journal.jsonl")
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


def summary(r: dict) -> dict:
    return {"accuracy": r["accuracy"], "f1_25": r["f1"]["25"], "edit": r["edit"], "fallbacks": r["fallbacks"],
            "episodes": r["episodes"], "worst_boundary_error": r["worst_boundary_error"]}


def measure_llm(ds, by_task, model: str, mode: str, retries: int) -> dict:
    """One model in one mode over every task's episodes: the figures per task and pooled."""
    bcfg = BackendConfig("local", model)
    backend = make_backend(bcfg)
    out = {}
    try:
        cfg = LLMConfig(prompt=PromptConfig(mode=mode), jobs=1, retries=retries, use_cache=False)
        for task, eps in by_task.items():
            t = time.time()
            s = label_dataset(ds, bcfg, cfg, eps, backend=backend)
            r = summary(evaluate(ds, "llm", "truth", eps))
            r["seconds_per_episode"] = round((time.time() - t) / len(eps), 2)
            r["fallback_errors"] = [f["errors"][-1] for f in s["fallback"]]
            r["attempts"] = s["calls"]
            out[task] = r
    finally:
        backend.close()
    every = [e for eps in by_task.values() for e in eps]
    pooled = summary(evaluate(ds, "llm", "truth", every))
    pooled["seconds_per_episode"] = round(float(np.mean([out[t]["seconds_per_episode"] for t in out])), 2)
    out["all"] = pooled
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", help="measure on this dataset (a private copy) instead of recording sim demos")
    ap.add_argument("--save", help="record the sim demonstrations into this new dataset (kept) instead of a temporary one")
    ap.add_argument("--episodes", type=int, default=20, help="sim demonstrations per task (default 20)")
    ap.add_argument("--tasks", default="pouring,peg_insertion")
    ap.add_argument("--models", default=",".join(MODELS), help=f"local models (default {','.join(MODELS)})")
    ap.add_argument("--modes", default="indices,candidates")
    ap.add_argument("--retries", type=int, default=2, help="attempts after the first, indices mode (default 2)")
    ap.add_argument("--quick", action="store_true", help="3 demonstrations per task, SmolLM2 only")
    ap.add_argument("--no-llm", action="store_true", help="skip the model runs")
    ap.add_argument("--json", help="also write the numbers to this JSON file")
    args = ap.parse_args(argv)
    n = 3 if args.quick else args.episodes
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    models = ["smollm2"] if args.quick else [m.strip() for m in args.models.split(",") if m.strip()]
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    work = Path(tempfile.mkdtemp(prefix="label-report-"))
    t0 = time.time()
    if args.dataset:
        ds = private_copy(Path(args.dataset), work / "ds")
    else:
        ds = record(Path(args.save) if args.save else work / "ds", tasks, n)
        if args.save:   # measure on a copy: the saved dataset keeps its rule and truth labels only
            ds.close()
            ds = private_copy(Path(args.save), work / "ds")
    report = {"dataset": args.dataset or f"sim, {n} scripted demonstrations per task", "tasks": {}, "llm": {}}
    by_task: dict[str, list] = {}
    for row in ds.catalog.episodes():
        if row.n_steps > 0 and ds.catalog.newest(row.id, "truth"):
            by_task.setdefault(row.task, []).append(row.id)
    if not by_task:
        print(f"{args.dataset}: no episode has truth labels to measure against", file=sys.stderr)
        return 2

    for task, eps in sorted(by_task.items()):
        spec = load_task(task)
        out = report["tasks"][task] = {"episodes": len(eps), "steps": sum(ds.catalog.episode(e).n_steps for e in eps)}
        for name in spec.rules:
            rules.label_dataset(ds, name, eps)
            out[f"rules ({name})"] = summary(evaluate(ds, "rule", "truth", eps))
        rules.label_dataset(ds, None, eps)   # the default rule set is the newest: the examples' labels
        for label, cfg in (("change points (actions)", changepoint.ChangepointConfig()),
                           ("change points (--moves)", changepoint.ChangepointConfig(moves=True))):
            changepoint.label_dataset(ds, cfg, eps)
            out[label] = summary(evaluate(ds, "changepoint", "truth", eps))
        changepoint.label_dataset(ds, changepoint.ChangepointConfig(), eps)
    every = [e for eps in by_task.values() for e in eps]
    report["change points, all tasks"] = summary(evaluate(ds, "changepoint", "truth", every))

    if not args.no_llm:
        counter = make_backend(BackendConfig("local"))   # SmolLM2's tokenizer counts the prompts
        try:
            for task, eps in sorted(by_task.items()):
                picker = ExamplePicker(ds)
                for mode in modes:
                    tokens = []
                    for e in eps:
                        target = load_target(ds, ds.catalog.episode(e))
                        tokens.append(counter.count_tokens(make_prompt(target, picker(target),
                                                                       PromptConfig(mode=mode)).messages))
                    report["tasks"][task][f"prompt tokens ({mode})"] = {"mean": float(np.mean(tokens)),
                                                                        "max": int(max(tokens))}
        finally:
            counter.close()
        for model in models:
            for mode in modes:
                print(f"labelling with {model}, {mode} mode ...", flush=True)
                report["llm"][f"{model} {mode}"] = measure_llm(ds, dict(sorted(by_task.items())), model, mode,
                                                               args.retries)

    report["seconds"] = round(time.time() - t0, 1)
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    ds.close()
    return 0


def _met(ok: bool) -> str:
    return "met" if ok else "**NOT met**"


def print_report(report):
    print(f"\nLabel report ({report['dataset']}; {report['seconds']} s; against the simulator's truth)\n")
    print("| task | labels | frame accuracy | F1@25 | Edit | worst boundary | fallbacks | s / episode | target |")
    print("|---|---|---|---|---|---|---|---|---|")
    for task, out in report["tasks"].items():
        print(f"| {task} | {out['episodes']} episodes, {out['steps']} steps | | | | | | | |")
        for key, v in out.items():
            if key.startswith("prompt tokens"):
                print(f"| {task} | {key} | mean {v['mean']:.0f}, max {v['max']} | | | | | | |")
            elif isinstance(v, dict) and "accuracy" in v:
                print(f"| {task} | {key} | {pct(v['accuracy'])} | {v['f1_25']:.1f} | {v['edit']:.1f} | "
                      f"{v['worst_boundary_error']} | | | |")
    cp = {t: out["change points (actions)"]["accuracy"] for t, out in report["tasks"].items()}
    cp["all"] = report["change points, all tasks"]["accuracy"]
    for name, per in report["llm"].items():
        for task, v in per.items():
            ref = cp.get(task)
            target = (f"≥ 90 %: {_met(v['accuracy'] >= TARGET_ACCURACY)}"
                      + (f"; ≥ change points {pct(ref)}: {_met(v['accuracy'] >= ref)}" if ref is not None else ""))
            print(f"| {task} | {name} | {pct(v['accuracy'])} | {v['f1_25']:.1f} | {v['edit']:.1f} | "
                  f"{v['worst_boundary_error']} | {v['fallbacks']} / {v['episodes']} | {v['seconds_per_episode']} | "
                  f"{target} |")


if __name__ == "__main__":
    sys.exit(main())
