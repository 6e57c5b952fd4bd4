"""Per-step latency of streaming inference (cached per-frame features) against re-encoding every frame each step.

    .venv/bin/python bench/infer_latency.py            # both tasks, ResNet-18, 60 steps each
    .venv/bin/python bench/infer_latency.py --quick    # 20 steps, pouring only
    .venv/bin/python bench/infer_latency.py --agreement runs/paper_table/runs/*   # trained runs: bf16 vs fp32

Each task runs three policies over the same episode, alternating so that machine load hits them alike:
streaming in bf16 (the default where the CPU has native bf16), streaming in fp32, and the fp32 full re-encode of all
T frames of every modality each step (the baseline). Pouring runs twice: with the
paper's audio pieces (six pieces of the last 3 s, re-encoded every step) and with anchored pieces (one new piece per
step, cached like frames; `msbot trainset build --audio anchored`).

Target on the 2-core CPU: <= 35 ms per step with ResNet-18. The episode is synthetic (collector.record.synthetic) at the
cameras' 640x480, so resizing is part of the measured step; the weights are random (latency does not depend on them).
Streaming must choose the same actions as the full re-encode at the same precision; bf16's agreement with fp32 is
printed too. With --agreement, each trained run's policy replays its validation episodes in bf16 and in fp32, and
the share of steps on which they choose the same action is printed (trained weights, real demonstrations).
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, load_task  # noqa: E402
from collector.record.synthetic import make_episode  # noqa: E402
from trainer.infer import Policy, replay  # noqa: E402
from trainer.model import ModelConfig, build_model  # noqa: E402
from trainer.trainset import Preprocess, TaskInfo  # noqa: E402

VARIANTS = {"streaming bf16": (True, "bf16"), "streaming fp32": (True, "fp32"),
            "full bf16": (False, "bf16"), "full fp32": (False, "fp32")}


def measure(task: str, steps: int, encoder: str, root: Path, audio_mode: str, repeats: int) -> dict:
    spec = load_task(task)
    rng = np.random.default_rng(0)
    with Dataset(root / f"{task}-{audio_mode}", create=True) as ds:
        row = make_episode(ds, spec, rng.integers(0, spec.num_actions, steps), size=(640, 480))
        with ds.open(row.id) as ep:
            pre = Preprocess(audio_mode=audio_mode)
            info = TaskInfo.from_spec(spec, {m: ep.kind(m) for m in spec.modalities}, pre)
            torch.manual_seed(0)
            model = build_model(info, ModelConfig(encoder=encoder), pre.frames).eval()
            policies = {k: Policy(model, info, pre, spec, cache=c, precision=p) for k, (c, p) in VARIANTS.items()}
            lat = {k: [] for k in VARIANTS}
            actions = {}
            for k, policy in policies.items():
                replay(policy, ep)   # warm-up pass: allocator and oneDNN kernels
            for _ in range(repeats):
                for k, policy in policies.items():
                    actions[k] = replay(policy, ep)
                    lat[k] += [s.latency_ms for s in policy.analysis[pre.frames * 3:]]   # steady state
            out = {k: {"median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)),
                       "encoded": int(policies[k].analysis[-1].encoded)} for k, v in lat.items()}
    agree = lambda a, b: float(np.mean(np.array(actions[a]) == np.array(actions[b])))  # noqa: E731
    return {"task": task, "latency": out,
            "same_actions_fp32": actions["streaming fp32"] == actions["full fp32"],
            "same_actions_bf16": actions["streaming bf16"] == actions["full bf16"],
            "bf16_vs_fp32_agreement": agree("streaming bf16", "full fp32")}


def agreement(run: Path, episodes: int) -> tuple[int, int]:
    """(steps where bf16 and fp32 choose the same action, steps) over the run's first validation episodes."""
    import json
    cfg = json.loads((run / "config.json").read_text())
    manifest = json.loads((Path(cfg["trainset"]) / "manifest.json").read_text())
    chosen = [e for e in manifest["episodes"] if e["split"] == "val"][:episodes]
    policies = {p: Policy.load(run, precision=p) for p in ("bf16", "fp32")}
    same = total = 0
    with Dataset(manifest["dataset"]) as ds:
        for e in chosen:
            with ds.open(e["id"]) as ep:
                a, b = (np.array(replay(policies[p], ep)) for p in ("bf16", "fp32"))
            same, total = same + int((a == b).sum()), total + len(a)
    return same, total


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 steps, pouring only")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3, help="passes over the episode per policy (default 3)")
    ap.add_argument("--encoder", default="resnet18", choices=["resnet18", "small"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--agreement", nargs="+", type=Path, metavar="RUN",
                    help="instead: bf16 vs fp32 action agreement of trained runs on their validation episodes")
    ap.add_argument("--episodes", type=int, default=5, help="validation episodes per run for --agreement")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.agreement:
        overall = [0, 0]
        for run in args.agreement:
            same, total = agreement(run, args.episodes)
            overall = [overall[0] + same, overall[1] + total]
            print(f"{run.name:28s} bf16 = fp32 on {same}/{total} steps ({100 * same / max(1, total):.1f}%)")
        same, total = overall
        print(f"{'all':28s} bf16 = fp32 on {same}/{total} steps ({100 * same / max(1, total):.1f}%)")
        return
    steps = 20 if args.quick else args.steps
    runs = [("pouring", "window")] if args.quick else \
        [("pouring", "window"), ("pouring", "anchored"), ("peg_insertion", "window")]
    with tempfile.TemporaryDirectory() as tmp:
        for task, audio in runs:
            t0 = time.perf_counter()
            r = measure(task, steps, args.encoder, Path(tmp), audio, 1 if args.quick else args.repeats)
            label = f"{task} ({audio} audio)" if task == "pouring" else task
            base = r["latency"]["full fp32"]["median_ms"]
            print(f"{label} - {args.encoder}, median (p90) ms per step, inputs encoded per step, ratio to the "
                  f"fp32 full re-encode:")
            for k, v in r["latency"].items():
                print(f"  {k:15s} {v['median_ms']:6.1f} ({v['p90_ms']:6.1f})  {v['encoded']:2d}/step  "
                      f"{base / v['median_ms']:4.1f}x")
            ours = r["latency"]["streaming bf16"]["median_ms"]
            print(f"  streaming bf16 (the default where the CPU has native bf16) {ours:.1f} ms per step "
                  f"[target <= 35]: {'met' if ours <= 35 else 'NOT met'}")
            print(f"  same actions streaming vs full: fp32 {r['same_actions_fp32']}, bf16 {r['same_actions_bf16']}"
                  f" | bf16 agrees with fp32 on {100 * r['bf16_vs_fp32_agreement']:.0f}% of steps"
                  f" | {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
