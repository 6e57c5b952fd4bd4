"""MS-Bot pouring in the paper's configuration on a GPU, end to end, sized for a lent
device machine's few minutes.

    python3 bench/gpu_check.py --out DIR [--demos 10] [--workers N] [--train-minutes 5] [--episodes 3]
    python3 bench/gpu_check.py --out DIR --smoke     # the same steps on this CPU, tiny: the script's own check

On a lent machine run it through bench/gpu_check.sh, which first installs the packages that machine lacks from
carried wheels. Phases, each timed:

  collect   scripted pouring demonstrations, --demos per setting, recorded by --workers processes into one dataset
  label     the paper's rule labels
  build     the training set (per setting 70 % train, 30 % validation)
  train     MS-Bot with ResNet-18 encoders at full resolution (`--config paper`), the plan's pouring options (the
            paper table's: history dropout, the residual, the progress head, the weight average, the onset weight,
            balanced sampling), on --device: the warm-up epoch, then as many epochs of the paper's 75 as the time
            left in --train-minutes allows at the warm-up's pace
  eval      closed loop on --device, --episodes per setting, in distribution, with the plan's decoding for MS-Bot

Everything is written under DIR; DIR/gpu_check.json holds the phases' seconds, the epochs reached, the validation
figures and the closed-loop scores.

Target: the paper table's pouring target, MS-Bot's mean error <= 5 g, with the paper's configuration, and the epochs
reached of the paper's 75.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import paper_table as pt  # noqa: E402


def record_one(data: str, params: dict, seed: int) -> str:
    """One demonstration, in a worker process (recorders share a dataset safely: names are reserved on disk)."""
    from collector import Dataset, load_task
    from collector.record.scripted import record_scripted
    with Dataset(data) as ds:
        return record_scripted(ds, load_task("pouring"), params, seed, sim_params={"sensors": pt.SENSORS}).id


def collect(data: Path, demos: int, workers: int):
    import multiprocessing

    from collector import Dataset, load_task
    Dataset(data, create=True).close()
    todo = [(p, 1000 * i + k) for i, p in enumerate(pt.settings(load_task("pouring"))) for k in range(demos)]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for _ in pool.map(record_one, [str(data)] * len(todo), *zip(*todo)):
            pass
    return len(todo)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--demos", type=int, default=10, help="demonstrations per setting (default 10)")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    ap.add_argument("--train-minutes", type=float, default=5.0, help="training's time budget (default 5)")
    ap.add_argument("--episodes", type=int, default=3, help="closed-loop episodes per setting (default 3)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--smoke", action="store_true", help="tiny, on the CPU: 2 demos, 2 batches an epoch, 1 episode")
    args = ap.parse_args(argv)
    if args.smoke:
        args.demos, args.device, args.episodes, args.train_minutes = 2, "cpu", 1, 0.5
    import torch

    from collector import Dataset, UserError
    from labeler.rules import label_dataset
    from trainer.config import check_device, make_config
    from trainer.evaluate import EvalConfig, evaluate
    from trainer.train import train
    from trainer.trainset import BuildOptions, build
    out, report, t = args.out, {"device": args.device}, time.perf_counter()

    def phase(name):
        nonlocal t
        now = time.perf_counter()
        report.setdefault("seconds", {})[name] = round(now - t, 1)
        print(f"{name}: {now - t:.1f} s", flush=True)
        t = now
    try:
        check_device(args.device)
        if args.device.startswith("cuda"):
            report["gpu"] = torch.cuda.get_device_name(0)
        report["demos"] = collect(out / "data", args.demos, args.workers)
        phase("collect")
        with Dataset(out / "data") as ds:
            label_dataset(ds)
        phase("label")
        n_val = max(1, round(0.3 * args.demos))
        m = build(out / "data", out / "trainset", BuildOptions(split=(args.demos - n_val, n_val), seed=0))
        report["samples"] = m["counts"]
        phase("build")

        plan, run = pt.Plan(), out / "run"
        table = pt.run_config(plan, pt.Job("pouring", "msbot", None, 0), 1)   # the table's weighting and options
        overrides = dict(train__device=args.device, train__seed=0, train__select="onset",
                         train__max_batches=2 if args.smoke else None, train__balance=table.train.balance,
                         loss__onset_weight=table.loss.onset_weight, train__ema=table.train.ema,
                         **{f"model__{k}": getattr(table.model, k) for k in ("history_dropout", "residual", "progress")})
        started = time.perf_counter()
        train(out / "trainset", run, make_config("msbot", None, "paper", train__epochs=1, **overrides), quiet=True)
        per_epoch = time.perf_counter() - started
        left = args.train_minutes * 60 - per_epoch
        epochs = 1 + max(0, min(74, int(left // per_epoch)))
        if epochs > 1:
            train(out / "trainset", run, make_config("msbot", None, "paper", train__epochs=epochs, **overrides),
                  resume=True, quiet=True)
        metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
        report.update(epochs=epochs, epoch_s=round(per_epoch, 1), last_epoch=metrics[-1])
        phase("train")

        r = evaluate(run, EvalConfig(episodes=args.episodes, device=args.device, name="in",
                                     max_seconds=10.0 if args.smoke else None, seed=pt.eval_seed(0),
                                     **plan.decoding_of("pouring", "msbot")), quiet=True)
        report["closed_loop"] = {"overall": r["overall"], "settings": r.get("settings")}
        phase("eval")
    except UserError as e:
        print(f"gpu_check: error: {e}", file=sys.stderr)
        return 2
    finally:
        out.mkdir(parents=True, exist_ok=True)
        (out / "gpu_check.json").write_text(json.dumps(report, indent=1, default=str))
    print(json.dumps({k: report[k] for k in ("device", "seconds", "epochs", "epoch_s") if k in report}))
    print("closed loop:", json.dumps(report["closed_loop"]["overall"]))
    error = report["closed_loop"]["overall"].get("scores", {}).get("error_g", {}).get("mean")
    if error is not None:
        print(f"MS-Bot, paper configuration, {report['epochs']} of the paper's 75 epochs: pouring error {error:.2f} g "
              f"[target <= 5]: {'met' if error <= 5 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
