"""Training options side by side on pouring, in closed loop: what each one makes MS-Bot do, not only how far off it is.

    python bench/pour_variants.py [--out DIR] [--quick] [VARIANT ...]

Uses bench/paper_table.py's pouring data (collect, label, build into DIR, skipped where they exist), trains MS-Bot
small once per variant with one torch thread, two variants side by side, and evaluates each in distribution. Prints
per variant the mean pouring error, each episode's error and its action sequence run-length compressed
("x-x15 phi-x82 holdx20 phi+x5"), which shows whether a policy tilts too little, tilts back too early, or never.
A variant is NAME:key=value,...; keys: epochs, batches, balance, onset, seed, fixed (a modality trained without crop
or jitter). Default variants: the paper table's setting, with --fixed-view tactile, and plain weighting for 10 epochs.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import paper_table as pt  # noqa: E402

DEFAULT = ["table:epochs=5,balance=0.5,onset=10", "table-fixed:epochs=5,balance=0.5,onset=10,fixed=tactile",
           "plain10:epochs=10,balance=0,onset=3", "plain10-fixed:epochs=10,balance=0,onset=3,fixed=tactile"]


def parse(variant: str) -> tuple[str, dict]:
    name, _, rest = variant.partition(":")
    return name, dict(kv.split("=", 1) for kv in rest.split(",") if kv)


def run(out: str, variant: str, quick: bool) -> dict:
    import torch
    torch.set_num_threads(1)
    from collector.format.episode import Episode
    from trainer.evaluate import EvalConfig, evaluate
    from trainer.train import make_config, train
    name, o = parse(variant)
    plan = pt.Plan.quick() if quick else pt.Plan()
    run_dir = Path(out) / "variants" / name
    epochs = int(o.get("epochs", plan.epochs["pouring"]))
    cfg = make_config("msbot", None, "small", train__epochs=min(epochs, 2) if quick else epochs,
                      train__max_batches=int(o.get("batches", plan.batches)), train__seed=int(o.get("seed", 0)),
                      train__lr=plan.lr, train__balance=float(o.get("balance", plan.balance)), train__threads=1,
                      train__val_episodes=plan.val_episodes,
                      loss__onset_weight=float(o.get("onset", plan.onset_weight)))
    if o.get("fixed"):
        cfg.augment.fixed = tuple(o["fixed"].split("+"))
        for m in cfg.augment.fixed:
            cfg.augment.jitter[m] = (0.0, 0.0, 0.0)
    train(Path(out) / "trainsets" / "pouring", run_dir, cfg, resume=(run_dir / "checkpoint.pt").exists(), quiet=True)
    r = evaluate(run_dir, EvalConfig(episodes=plan.eval_episodes if quick else 3, name="in", seed=10_000,
                                     max_seconds=plan.eval_max_seconds), quiet=True)
    names = [a.name for a in pt.load_task("pouring").actions]
    episodes = []
    for e in r["episodes"]:
        with Episode(run_dir / "eval" / "in" / "dataset" / "episodes" / f"{e['episode_id']}.mcap") as ep:
            acts = ep.actions()
        runs = " ".join(f"{names[k]}x{len(list(g))}" for k, g in itertools.groupby(acts))
        episodes.append({"setting": e["setting"], "error_g": e["scores"]["error_g"], "actions": runs})
    return {"variant": variant, "error_g": r["overall"]["scores"]["error_g"]["mean"], "episodes": episodes}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="*", default=DEFAULT)
    ap.add_argument("--out", default="runs/pour_variants")
    ap.add_argument("--quick", action="store_true",
                    help="a smoke test: 3 demonstrations per setting, at most 2 epochs of 3 batches, 1 short episode")
    args = ap.parse_args()
    out = Path(args.out)
    plan = pt.Plan.quick() if args.quick else pt.Plan()
    pt.TASKS = ("pouring",)
    for _, phase in pt.PHASES[:3]:   # collect, label, build
        phase(out, plan)
    import multiprocessing
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(run, [str(out)] * len(args.variants), args.variants,
                                [args.quick] * len(args.variants)))
    for r in results:
        print(f"\n{r['variant']}: mean error {r['error_g']:.1f} g")
        for e in r["episodes"]:
            s = e["setting"]
            print(f"  {s['initial_mass_g']}->{s['target_mass_g']} g  {e['error_g']:5.1f} g  {e['actions']}")
    (out / "variants.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
