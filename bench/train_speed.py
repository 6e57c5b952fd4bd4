"""Training throughput: samples per second of each method's training step (batch from the memory-mapped training
set, augmentation, forward, loss, backward, Adam step) on this machine, small configuration.

    .venv/bin/python bench/train_speed.py [--batches 20] [--repeats 3] [--methods msbot,concat,du,mulsa]
    .venv/bin/python bench/train_speed.py --baseline-src DIR    # the same measurement of an older checkout, same run
    .venv/bin/python bench/train_speed.py --side-by-side        # one run on every core against one per core at once

The training set is built once from simulated demonstrations (2 per task) at the default preprocessing (images
140x105, six 64x48 log-mel pieces). Target: >= 4x the baseline for MS-Bot small. Figures are medians of
--repeats timed runs of --batches batches of 32, after two warm-up batches, each run in its own process;
with --baseline-src the runs alternate with the baseline's and the ratio is the median of the paired ratios.
--side-by-side times what bench/paper_table.py chooses between: one process on --threads threads, against --threads
one-thread processes started together (their samples per second summed), alternating; the ratio is the median of
the pairs' ratios.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# Runs in a fresh process for each method (and for the baseline checkout, with its code on sys.path); prints one
# JSON line of samples per second.
TIMER = r'''
import json, sys, time
import numpy as np, torch
sys.path.insert(0, sys.argv[1])
from trainer.config import make_config
from trainer.train import run_batch, batches, epoch_generator
from trainer.trainset import TrainSet
from trainer.model import build_model
ts_path, method, n_batches, repeats, threads = sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
torch.set_num_threads(threads)
ts = TrainSet(ts_path)
cfg = make_config(method, None, "small")
if hasattr(ts.pre, "downsample"):   # the run's input size (older checkouts have none)
    import dataclasses
    ts.pre = dataclasses.replace(ts.pre, downsample=cfg.model.downsample)
torch.manual_seed(0)
model = build_model(ts.info, cfg.model, ts.pre.frames)
optim = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
idx = ts.indices("train")
gen = epoch_generator(0, 0)
plan = batches(np.resize(idx, 32 * (n_batches + 2)), 32)
model.train()
def step(b):
    loss, _ = run_batch(model, ts, b, cfg, "cpu", True, gen)
    optim.zero_grad(set_to_none=True); loss.backward(); optim.step()
rates = []
for r in range(repeats):
    step(plan[0]); step(plan[1])
    t = time.perf_counter()
    for b in plan[2:]:
        step(b)
    rates.append(32 * n_batches / (time.perf_counter() - t))
print(json.dumps({"rates": rates}))
'''


def build_trainset(tmp: Path) -> dict[str, Path]:
    from collector import Dataset, load_task
    from collector.record.scripted import record_scripted
    from trainer.trainset import BuildOptions, build
    out = {}
    for task in ("pouring", "peg_insertion"):
        spec = load_task(task)
        with Dataset(tmp / task, create=True) as ds:
            for k in range(2):
                record_scripted(ds, spec, spec.resolve_params({}), seed=k)
        build(tmp / task, tmp / f"{task}.ts", BuildOptions(split=(1, 0), labels=("truth",)))   # physics stages
        out[task] = tmp / f"{task}.ts"
    return out


def for_older_checkout(ts: Path) -> Path:
    """The same training set for an older checkout: the arrays linked, the manifest without the preprocessing
    fields older code does not know (it would refuse them)."""
    import json
    old = ts.with_name(ts.name + ".old")
    if not old.exists():
        old.mkdir()
        for f in ts.glob("*.npy"):
            (old / f.name).symlink_to(f)
        m = json.loads((ts / "manifest.json").read_text())
        m["preprocess"].pop("downsample", None)
        (old / "manifest.json").write_text(json.dumps(m))
    return old


def measure(src: Path, ts: Path, method: str, args, threads: int | None = None, copies: int = 1) -> list[float]:
    """Samples per second of `copies` processes started together (one value each)."""
    procs = [subprocess.Popen([sys.executable, "-c", TIMER, str(src), str(ts), method, str(args.batches), "1",
                               str(threads or args.threads)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": str(src)}) for _ in range(copies)]
    rates = []
    for p in procs:
        out, err = p.communicate()
        if p.returncode != 0:
            raise SystemExit(f"{method} at {src}: {err.strip().splitlines()[-1]}")
        rates += json.loads(out.strip().splitlines()[-1])["rates"]
    return rates


def side_by_side(sets: dict, args):
    n = args.threads
    print(f"{args.batches} batches of 32, {args.repeats} pairs per method: one process on {n} threads against {n} "
          "one-thread processes at once (summed)")
    for task, ts in sets.items():
        for method in args.methods.split(","):
            one, many, ratios = [], [], []
            for _ in range(args.repeats):
                one += measure(ROOT, ts, method, args)
                many.append(sum(measure(ROOT, ts, method, args, threads=1, copies=n)))
                ratios.append(many[-1] / one[-1])
            print(f"{task:14s} {method:7s} {n} threads {statistics.median(one):7.1f} samples/s, {n} x 1 thread "
                  f"{statistics.median(many):7.1f}: {statistics.median(ratios):.2f}x "
                  f"(pairs {', '.join(f'{x:.2f}' for x in ratios)})", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--methods", default="msbot,concat,du,mulsa")
    ap.add_argument("--baseline-src", type=Path, help="an older checkout to time the same way, in the same run")
    ap.add_argument("--side-by-side", action="store_true",
                    help="one process on --threads threads against --threads one-thread processes at once")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sets = build_trainset(Path(tmp))
        if args.side_by_side:
            return side_by_side(sets, args)
        print(f"{args.batches} batches of 32 x {args.repeats} runs per method, {args.threads} threads, small config"
              + ("" if args.baseline_src else " (the target, MS-Bot small >= 4x a baseline, takes --baseline-src)"))
        for task, ts in sets.items():
            for method in args.methods.split(","):
                # One timed run per process, ours and the baseline's alternating, so that a spell of load on this
                # shared machine falls on both sides of a pair; the ratio is the median of the pairs' ratios.
                rates, base, ratios = [], [], []
                for _ in range(args.repeats):
                    rates += measure(ROOT, ts, method, args)
                    if args.baseline_src:
                        base += measure(args.baseline_src.resolve(), for_older_checkout(ts), method, args)
                        ratios.append(rates[-1] / base[-1])
                line = f"{task:14s} {method:7s} {statistics.median(rates):7.1f} samples/s " \
                       f"(runs {', '.join(f'{x:.1f}' for x in rates)})"
                if args.baseline_src:
                    line += f"; baseline {statistics.median(base):.1f} samples/s, {statistics.median(ratios):.2f}x " \
                            f"(paired runs {', '.join(f'{x:.2f}' for x in ratios)})"
                    if method == "msbot":
                        line += " [target >= 4x]"
                print(line, flush=True)

if __name__ == "__main__":
    main()
