"""The paper's Table 1 on the simulator: collect, label, build, train the four methods on both tasks, evaluate.

    python bench/paper_table.py [--out DIR] [--quick] [--plan]

Phases, each skipped when its output exists (run the same command again to continue an interrupted run):
  collect   scripted demonstrations, 30 per setting (pouring: initial 90/120 g x target 40/60 g; peg: one setting),
            sensors rendered at 160x120, 10 Hz (the training set keeps 140x105 frames, one per 0.2 s step)
  label     the spec's rule labels (labeler.rules.label_dataset)
  build     one training set per task, split 20 train / 10 validation per setting
  train     msbot, concat, du, mulsa with the small configuration, a fixed number of batches per epoch
  eval      closed loop in the simulator on the test distribution (pouring target 0-6 cm off, demos 0-3 cm)
Output: DIR/table.md, DIR/results.json, DIR/phases.json (wall time per phase) beside data/, trainsets/, runs/.
The small configuration must finish on this 2-core CPU within 90 minutes; the plan below is sized for that and
printed, with a per-phase time estimate, before anything runs.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, UserError, load_task  # noqa: E402
from collector.format.atomic import write_text  # noqa: E402
from collector.progress import progress  # noqa: E402

TASKS = ("pouring", "peg_insertion")
METHODS = ("concat", "du", "mulsa", "msbot")          # the paper's row order
LABELS = {"concat": "Concat", "du": "Du et al.", "mulsa": "MULSA", "msbot": "MS-Bot"}
# Table 1 of the paper (real robot): pouring error in grams, mean ± std, by initial mass and by target mass;
# insertion successes out of 10.
PAPER = {"concat": ((4.80, 1.14), (8.72, 2.39), (8.40, 2.21), (6.54, 2.14), 5),
         "du": ((4.32, 1.22), (7.79, 2.11), (8.54, 2.04), (6.26, 2.01), 5),
         "mulsa": ((3.05, 1.01), (6.42, 1.98), (7.12, 1.66), (4.19, 1.24), 6),
         "msbot": ((1.60, 1.10), (5.58, 1.79), (6.48, 1.55), (1.80, 0.95), 8)}
COLUMNS = (("initial_mass_g", 90), ("initial_mass_g", 120), ("target_mass_g", 40), ("target_mass_g", 60))
SENSORS = {"rgb_size": [160, 120], "depth_size": [160, 120], "tactile_size": [160, 120],
           "rgb_hz": 10, "depth_hz": 10, "tactile_hz": 10}

# Costs measured on this 2-core machine while shared with other jobs (seconds); they size the plan.
COST = {"record": {"pouring": 3.0, "peg_insertion": 1.3},     # per scripted episode
        "steps": {"pouring": 145, "peg_insertion": 150},       # control steps per demonstration
        "build": 0.008,                                        # per sample (decode, resize, log-mel)
        "batch": {"msbot": 1.2, "concat": 0.8, "du": 0.8, "mulsa": 0.8},   # per training batch of 32
        "val": 0.008,                                          # per validation sample (forward only)
        "eval_step": {"pouring": 0.04, "peg_insertion": 0.012}}   # per closed-loop step (sim, policy, recording)


@dataclass
class Plan:
    demos: int = 30                       # per setting
    split: tuple = (20, 10)
    epochs: int = 3                       # warm-up epoch (stage tokens set after it) + 2
    batches: int = 100                    # per epoch, batch 32: a fresh random subset of the training set each epoch
    eval_episodes: dict = field(default_factory=lambda: {"pouring": 5, "peg_insertion": 10})   # per setting
    eval_max_seconds: float | None = None  # None: 1.5 x the longest demonstration
    config: str = "small"
    seed: int = 0

    @classmethod
    def quick(cls) -> "Plan":
        return cls(demos=3, split=(2, 1), epochs=1, batches=3, eval_episodes={"pouring": 1, "peg_insertion": 1},
                   eval_max_seconds=10.0)


def settings(spec) -> list[dict]:
    from trainer.evaluate import parameter_settings
    return parameter_settings(spec, {})


def estimate(plan: Plan) -> dict:
    """Seconds per phase, from COST."""
    est = {"collect": 0.0, "label": 0.0, "build": 0.0, "train": 0.0, "eval": 0.0}
    for task in TASKS:
        n_set = len(settings(load_task(task)))
        demos = n_set * plan.demos
        steps = COST["steps"][task]
        est["collect"] += demos * COST["record"][task]
        est["label"] += demos * 0.05
        est["build"] += demos * steps * COST["build"]
        val = demos * plan.split[1] / sum(plan.split) * steps
        for m in METHODS:
            est["train"] += plan.epochs * (plan.batches * COST["batch"][m] + val * COST["val"])
        est["train"] += (demos * steps - val) * COST["val"]   # MS-Bot's stage tokens: one pass over the train set
        # a policy that never finishes runs to the time limit, 1.5 x the longest demonstration
        eval_steps = steps * 1.5 if plan.eval_max_seconds is None else plan.eval_max_seconds * 5
        est["eval"] += len(METHODS) * n_set * plan.eval_episodes[task] * eval_steps * COST["eval_step"][task]
    return est


def fmt_s(s: float) -> str:
    return f"{s / 60:5.1f} min" if s >= 60 else f"{s:5.0f} s  "


# ---------------------------------------------------------------- phases

def collect(out: Path, plan: Plan):
    from collector.record.scripted import record_scripted
    for task in TASKS:
        spec = load_task(task)
        with Dataset(out / "data" / task, create=True) as ds:
            rows = ds.catalog.episodes(task=task)
            for r in rows:   # a take cut short by an earlier interruption: kept, but not trained on
                if r.recording_status != "complete" and r.status != "rejected":
                    ds.catalog.review(r.id, "rejected", "paper_table", "recording interrupted; re-recorded")
            todo = []
            for s_idx, params in enumerate(settings(spec)):
                have = sum(1 for r in rows if r.parameters == params and r.recording_status == "complete")
                todo += [(params, 1000 * s_idx + k) for k in range(have, plan.demos)]
            if not todo:
                continue
            with progress() as bar:
                t = bar.add_task(f"demonstrations {task}", total=len(todo), status="")
                for params, seed in todo:
                    row = record_scripted(ds, spec, params, seed, sim_params={"sensors": SENSORS})
                    bar.update(t, advance=1, status=f"{row.id} {row.n_steps} steps")


def label(out: Path, plan: Plan):
    from labeler.rules import label_dataset
    for task in TASKS:
        with Dataset(out / "data" / task) as ds:
            s = label_dataset(ds)
            print(f"  {task}: rule labels for {s['episodes']} episodes ({s['stored']} new)")


def build(out: Path, plan: Plan):
    from trainer.trainset import BuildOptions, build as build_trainset
    for task in TASKS:
        ts = out / "trainsets" / task
        if not (ts / "manifest.json").exists():
            m = build_trainset(out / "data" / task, ts, BuildOptions(split=tuple(plan.split), seed=plan.seed))
            print(f"  {task}: {m['samples']} samples (train {m['counts']['train']}, val {m['counts']['val']})")


def run_dir(out: Path, task: str, method: str) -> Path:
    return out / "runs" / f"{task}-{method}"


def trained(run: Path, plan: Plan) -> bool:
    m = run / "metrics.jsonl"
    return m.exists() and any(json.loads(x)["epoch"] >= plan.epochs for x in m.read_text().splitlines() if x.strip())


def train(out: Path, plan: Plan):
    from trainer.train import make_config, train as train_run
    for task in TASKS:
        for method in METHODS:
            run = run_dir(out, task, method)
            if trained(run, plan):
                continue
            print(f"  training {task} {method}")
            cfg = make_config(method, None, plan.config, train__epochs=plan.epochs, train__max_batches=plan.batches,
                              train__seed=plan.seed)
            m = train_run(out / "trainsets" / task, run, cfg, resume=(run / "checkpoint.pt").exists())
            print(f"    epoch {m['epoch']}: train acc {m['train_acc']:.2f}"
                  + (f", val acc {m['val_acc']:.2f}" if "val_acc" in m else ""))


def evaluate(out: Path, plan: Plan):
    from trainer.evaluate import EvalConfig, evaluate as eval_run
    for task in TASKS:
        for method in METHODS:
            run = run_dir(out, task, method)
            if (run / "eval" / "table" / "results.json").exists():
                continue
            print(f"  evaluating {task} {method}")
            r = eval_run(run, EvalConfig(episodes=plan.eval_episodes[task], test_range=True, name="table",
                                         max_seconds=plan.eval_max_seconds))
            o = r["overall"]
            print("    " + ", ".join(f"{k} {v['mean']:.2f} ± {v['std']:.2f}" for k, v in o["scores"].items()))


PHASES = (("collect", collect), ("label", label), ("build", build), ("train", train), ("eval", evaluate))


# ---------------------------------------------------------------- the table

def table(out: Path, plan: Plan, phases: dict) -> tuple[str, dict]:
    import numpy as np
    rows, doc = [], {"plan": asdict(plan), "phases": phases, "methods": {}}
    for method in METHODS:
        pour = json.loads((run_dir(out, "pouring", method) / "eval" / "table" / "results.json").read_text())
        peg = json.loads((run_dir(out, "peg_insertion", method) / "eval" / "table" / "results.json").read_text())
        cols = []
        for key, value in COLUMNS:   # the paper's columns: episodes of every setting with this mass
            err = np.array([e["scores"]["error_g"] for e in pour["episodes"] if e["setting"][key] == value])
            cols.append((float(err.mean()), float(err.std()), len(err)) if len(err) else (math.nan, math.nan, 0))
        o = peg["overall"]
        doc["methods"][method] = {"pouring": [dict(zip(("mean", "std", "n"), c)) for c in cols],
                                  "pouring_settings": pour["settings"],
                                  "insertion": {"successes": o["successes"], "episodes": o["episodes"]}}
        p = PAPER[method]
        cells = [f"{m:.2f} ± {s:.2f} ({pm:.2f} ± {ps:.2f})" for (m, s, _), (pm, ps) in zip(cols, p[:4])]
        rows.append(f"| {LABELS[method]} | " + " | ".join(cells)
                    + f" | {o['successes']}/{o['episodes']} ({p[4]}/10) |")
    rows.append(expert_row(out))
    n_pour = plan.eval_episodes["pouring"] * 2
    md = ["# MS-Bot Table 1 on the simulator (paper's real-robot values in parentheses)", "",
          f"Pouring error in grams, mean ± std over {n_pour} episodes per column (each column pools the two "
          f"settings with that mass); insertion successes. Test distribution: pouring target 0-6 cm off "
          f"(demonstrations 0-3 cm). Small configuration, {plan.epochs} epochs x {plan.batches} batches of 32, "
          f"{plan.demos} demonstrations per setting ({plan.split[0]}/{plan.split[1]} split).", "",
          "| Method | Pouring initial 90 g | initial 120 g | target 40 g | target 60 g | Insertion |",
          "|---|---|---|---|---|---|", *rows, "",
          "| phase | wall time |", "|---|---|",
          *[f"| {k} | {fmt_s(v['wall_s']).strip()}{' (over several runs)' if v.get('resumed') else ''} |"
            for k, v in phases.items()],
          f"| total | {fmt_s(sum(v['wall_s'] for v in phases.values())).strip()} |", ""]
    return "\n".join(md), doc


def expert_row(out: Path) -> str:
    """The scripted expert on its own demonstrations (target 0-3 cm off): what the policies imitate."""
    import numpy as np
    scores = {}
    for task in TASKS:
        with Dataset(out / "data" / task) as ds:
            rows = [r for r in ds.catalog.episodes(task=task) if r.status != "rejected"]
            scores[task] = []
            for r in rows:
                with ds.open(r.id) as ep:
                    scores[task].append((r.parameters, ep.recording.get("result", {})))
    cells = []
    for key, value in COLUMNS:
        err = np.array([res["error_g"] for p, res in scores["pouring"] if p[key] == value and "error_g" in res])
        cells.append(f"{err.mean():.2f} ± {err.std():.2f}" if len(err) else "-")
    peg = [bool(res.get("success")) for _, res in scores["peg_insertion"]]
    return "| scripted expert (its demos) | " + " | ".join(cells) + f" | {sum(peg)}/{len(peg)} |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/paper_table", help="output directory (default runs/paper_table)")
    ap.add_argument("--quick", action="store_true", help="a tiny end-to-end check: 3 demos per setting, 1 epoch "
                                                        "of 3 batches, 1 evaluation episode per setting")
    ap.add_argument("--plan", action="store_true", help="print the plan and the time estimate, run nothing")
    a = ap.parse_args(argv)
    plan = Plan.quick() if a.quick else Plan()
    out = Path(a.out)
    saved = out / "plan.json"
    if saved.exists() and json.loads(saved.read_text()) != json.loads(json.dumps(asdict(plan))):
        print(f"paper_table: error: {out} holds a run with another plan ({saved}); choose another --out",
              file=sys.stderr)
        return 2
    est = estimate(plan)
    print(f"plan: {json.dumps(asdict(plan))}")
    print("estimated wall time per phase (this 2-core CPU, shared):")
    for k, v in est.items():
        print(f"  {k:8s} {fmt_s(v)}")
    print(f"  {'total':8s} {fmt_s(sum(est.values()))}")
    if a.plan:
        return 0
    out.mkdir(parents=True, exist_ok=True)
    write_text(saved, json.dumps(asdict(plan), indent=1))
    phases_path = out / "phases.json"
    phases = json.loads(phases_path.read_text()) if phases_path.exists() else {}
    try:
        for name, fn in PHASES:   # every phase skips the parts whose outputs exist
            before = phases.get(name, {})
            print(f"[{name}] estimated {fmt_s(est[name]).strip()}"
                  + (f", {fmt_s(before['wall_s']).strip()} spent in earlier runs" if before else ""), flush=True)
            t0, done = time.perf_counter(), False
            try:
                fn(out, plan)
                done = True
            finally:   # an interrupted phase keeps the time it has spent; the next run adds to it
                spent = time.perf_counter() - t0
                wall = spent + before.get("wall_s", 0.0)
                # "resumed": the phase's work was split over several runs (a finished phase only checked again is not)
                resumed = before.get("resumed", False) or (bool(before) and not before.get("done") and spent > 1.0)
                phases[name] = {"wall_s": wall, "estimate_s": est[name], "done": done, "resumed": resumed}
                write_text(phases_path, json.dumps(phases, indent=1))
            print(f"[{name}] {fmt_s(wall).strip()}", flush=True)
    except UserError as e:
        print(f"paper_table: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"paper_table: interrupted; run the same command again to continue from {out}", file=sys.stderr)
        return 130
    md, doc = table(out, plan, phases)
    write_text(out / "table.md", md)
    write_text(out / "results.json", json.dumps(doc, indent=1))
    print()
    print(md)
    print(f"written: {out / 'table.md'}, {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
