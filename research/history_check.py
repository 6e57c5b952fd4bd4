"""Does a trained MS-Bot act by repeating its own moves? Its closed-loop score with and without its action history.

    python research/history_check.py RUN [RUN ...] [--keep K] [--episodes N]

Each run is evaluated in distribution on the episodes bench/paper_table.py and bench/variants.py give its training
seed (seed 10000 + 100 x seed), once with the policy reading only its last K actions (default 0: none, the padding
of an episode's start; `msbot eval --history-keep K`), one torch thread per run and two runs side by side. The score
with the whole history is read from the run's own evaluation (RUN/eval/in, as variants.py and paper_table.py write
it); a run without one is evaluated that way too. A policy that scores better without its history than with it
leans on the copycat shortcut in closed loop: its last moves predict its next in the demonstrations, and in its own
episodes they keep it going.
"""
from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))   # paper_table.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from paper_table import eval_seed  # noqa: E402


def score(run: str, keep: int | None, episodes: int) -> dict:
    import torch
    torch.set_num_threads(1)
    from trainer.evaluate import EvalConfig, evaluate
    seed = json.loads((Path(run) / "config.json").read_text())["train"]["seed"]
    name = "in" if keep is None else f"in-history{keep}"
    done = Path(run) / "eval" / name / "results.json"
    r = (json.loads(done.read_text()) if done.exists() else
         evaluate(run, EvalConfig(episodes=episodes, name=name, seed=eval_seed(seed), history_keep=keep),
                  quiet=True))
    return {k: v["mean"] for k, v in r["overall"]["scores"].items()} | {"episodes": len(r["episodes"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--keep", type=int, default=0, help="actions of history the policy reads (default 0: none)")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per setting where a run has no evaluation")
    args = ap.parse_args()
    if args.keep < 0:
        print(f"history_check: error: --keep {args.keep}: must not be negative", file=sys.stderr)
        return 2
    for run in args.runs:
        if not (Path(run) / "config.json").exists():
            print(f"history_check: error: {run}: not a run directory (no config.json)", file=sys.stderr)
            return 2
        cfg = json.loads((Path(run) / "config.json").read_text())["model"]
        if cfg["method"] != "msbot" or cfg.get("ablate") == "no_state":
            print(f"history_check: error: {run}: its model reads no action history", file=sys.stderr)
            return 2
    import multiprocessing
    jobs = [(run, keep) for run in args.runs for keep in (None, args.keep)]
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        done = list(pool.map(score, *zip(*jobs), [args.episodes] * len(jobs)))
    scores = dict(zip(jobs, done))
    print(f"| run | episodes | with its history | last {args.keep} actions only |\n|---|---|---|---|")
    for run in args.runs:
        a, b = scores[(run, None)], scores[(run, args.keep)]
        main_score = next(iter(k for k in a if k != "episodes"))
        print(f"| {run} | {a['episodes']} | {main_score} {a[main_score]:.2f} | {b[main_score]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
