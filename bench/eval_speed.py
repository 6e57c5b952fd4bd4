"""Closed-loop step time (simulator, policy, recording), with numpy's BLAS on one thread against its default.

    .venv/bin/python bench/eval_speed.py [--repeats 3] [--steps 100] [--out DIR]

Records two scripted pouring demonstrations at the paper table's sensor settings, builds them into a training set
and trains MS-Bot small for two batches (the step time does not depend on the weights), then runs one closed-loop
pouring episode per process, each in a fresh process with one torch thread: alone, and two side by side as
bench/paper_table.py evaluates. The baseline is the same code with trainer.trainset.one_blas_thread replaced by a
no-op (OpenBLAS's default: every core). Variants alternate, so machine load hits them alike. Prints the median
ms per step and the ratio to the baseline measured in the same run.

Target: one BLAS thread (trainer.trainset.one_blas_thread, which evaluation and training use) at least as fast as the
default, alone and side by side (ratio >= 1x): the choice it backs.
"""
import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

ONE = r"""
import contextlib, json, sys, time, torch
torch.set_num_threads(1)
sys.path.insert(0, {root!r})
import trainer.trainset as t
if {baseline}:
    t.one_blas_thread = contextlib.nullcontext
from trainer.evaluate import EvalConfig, evaluate
r = evaluate({run!r}, EvalConfig(episodes=1, params={{"initial_mass_g": "90", "target_mass_g": "40"}},
                                 max_seconds={seconds}, name={name!r}), quiet=True)
print(json.dumps({{"ms": 1e3 * r["wall_s"] / r["episodes"][0]["steps"]}}))
"""


def prepare(root: Path) -> Path:
    import torch
    torch.set_num_threads(1)
    from collector import Dataset, load_task
    from collector.record.scripted import record_scripted
    from paper_table import SENSORS
    from trainer.config import make_config
    from trainer.train import train
    from trainer.trainset import BuildOptions, build
    spec = load_task("pouring")
    with Dataset(root / "demos", create=True) as ds:
        for seed in (0, 1):
            record_scripted(ds, spec, spec.resolve_params({}), seed, sim_params={"sensors": SENSORS})
    build(root / "demos", root / "ts", BuildOptions(split=None))
    run = root / "run"
    train(root / "ts", run, make_config("msbot", None, "small", train__epochs=1, train__max_batches=2,
                                        train__threads=1), quiet=True)
    return run


def once(run: Path, baseline: bool, name: str, seconds: float, parallel: int) -> list[float]:
    codes = [ONE.format(root=str(ROOT), baseline=baseline, run=str(run), seconds=seconds, name=f"{name}-{k}")
             for k in range(parallel)]   # each process its own evaluation folder
    procs = [subprocess.Popen([sys.executable, "-c", c], stdout=subprocess.PIPE, text=True) for c in codes]
    return [json.loads(p.communicate()[0].strip().splitlines()[-1])["ms"] for p in procs]


def main() -> int:
    from collector.progress import progress
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=100, help="closed-loop steps per episode (at 5 Hz)")
    ap.add_argument("--out", help="keep the data and run here (default: a temporary folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        run = root / "run" if (root / "run" / "best.pt").exists() else prepare(root)
        times, stamp = {}, time.strftime("%Y%m%d-%H%M%S")
        cases = [(b, n) for n in (1, 2) for b in (True, False)]
        with progress() as bar:
            t = bar.add_task("closed-loop episodes", total=args.repeats * len(cases), status="")
            for i in range(args.repeats):
                for baseline, parallel in cases:
                    key = ("BLAS default (baseline)" if baseline else "BLAS one thread", parallel)
                    name = f"speed-{stamp}-{'base' if baseline else 'one'}-{parallel}-{i}"   # new per run
                    times.setdefault(key, []).extend(once(run, baseline, name, args.steps / 5, parallel))
                    bar.update(t, advance=1, status=f"{key[0]}, {parallel} at once")
    print("closed-loop pouring step, MS-Bot small, one torch thread each: median ms per step (ratio to baseline)")
    for parallel in (1, 2):
        base = statistics.median(times[("BLAS default (baseline)", parallel)])
        for label in ("BLAS default (baseline)", "BLAS one thread"):
            m = statistics.median(times[(label, parallel)])
            print(f"  {parallel} at once  {label:24s} {m:6.1f} ms  ({base / m:.2f}x)"
                  + ("" if label.startswith("BLAS default") else "  [target >= 1x]"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
