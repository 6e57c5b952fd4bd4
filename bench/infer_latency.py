"""Per-step latency of streaming inference (cached per-frame features) against re-encoding every frame each step.

    .venv/bin/python bench/infer_latency.py            # both tasks, ResNet-18, 60 steps each
    .venv/bin/python bench/infer_latency.py --quick    # 20 steps, pouring only

Pouring runs twice: with the paper's audio pieces (six pieces of the last 3 s, re-encoded every step) and with
anchored pieces (one new 0.5 s piece per step, cached like frames; `msbot trainset build --audio anchored`).

Target on the 2-core CPU: <= 35 ms per step with ResNet-18 (a full re-encode of 18 frames costs about 165 ms).
The episode is synthetic (collector.synthetic) at the cameras' 640x480, so resizing is part of the measured step;
the weights are random (latency does not depend on them). Both paths must choose the same actions.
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
from collector.synthetic import make_episode  # noqa: E402
from trainer.infer import Policy, replay  # noqa: E402
from trainer.model import ModelConfig, build_model  # noqa: E402
from trainer.trainset import Preprocess, TaskInfo  # noqa: E402


def measure(task: str, steps: int, encoder: str, root: Path, audio_mode: str = "window") -> dict:
    spec = load_task(task)
    rng = np.random.default_rng(0)
    with Dataset(root / f"{task}-{audio_mode}", create=True) as ds:
        row = make_episode(ds, spec, rng.integers(0, spec.num_actions, steps), size=(640, 480))
        with ds.open(row.id) as ep:
            pre = Preprocess(audio_mode=audio_mode)
            info = TaskInfo.from_spec(spec, {m: ep.kind(m) for m in spec.modalities}, pre)
            torch.manual_seed(0)
            model = build_model(info, ModelConfig(encoder=encoder), pre.frames).eval()
            out = {}
            for cache in (True, False):
                policy = Policy(model, info, pre, spec, cache=cache)
                replay(policy, ep)   # warm-up pass: allocator and oneDNN kernels
                actions = replay(policy, ep)
                lat = np.array([s.latency_ms for s in policy.analysis[pre.frames * 3:]])   # steady state
                out["streaming" if cache else "full"] = {"median_ms": float(np.median(lat)),
                                                         "p90_ms": float(np.percentile(lat, 90)),
                                                         "encoded": int(policy.analysis[-1].encoded),
                                                         "actions": actions}
    same = out["streaming"].pop("actions") == out["full"].pop("actions")
    return {"task": task, "same_actions": same, **out}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 steps, pouring only")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--encoder", default="resnet18", choices=["resnet18", "small"])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    steps = 20 if args.quick else args.steps
    runs = [("pouring", "window")] if args.quick else \
        [("pouring", "window"), ("pouring", "anchored"), ("peg_insertion", "window")]
    with tempfile.TemporaryDirectory() as tmp:
        for task, audio in runs:
            t0 = time.perf_counter()
            r = measure(task, steps, args.encoder, Path(tmp), audio)
            s, f = r["streaming"], r["full"]
            label = f"{task} ({audio} audio)" if task == "pouring" else task
            print(f"{label:26s} {args.encoder}: streaming median {s['median_ms']:6.1f} ms (p90 {s['p90_ms']:6.1f}, "
                  f"{s['encoded']} inputs encoded/step) | full re-encode median {f['median_ms']:6.1f} ms "
                  f"(p90 {f['p90_ms']:6.1f}, {f['encoded']}/step) | speed-up {f['median_ms'] / s['median_ms']:.1f}x"
                  f" | same actions: {r['same_actions']} | {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
