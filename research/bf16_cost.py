"""What bf16 autocast costs on this CPU against fp32: one thread, forward and backward of a convolutional encoder like
the small configuration's (a batch of 64 frames at 64x48) and of an LSTM over a 60-step action history like MS-Bot's
state tokenizer (batch 32), the median of 5 after a warm-up. Where the CPU has no native bf16 (AVX512-BF16/AMX),
oneDNN emulates it and the LSTM runs ATen's (trainer/model.py run_lstm): the ratio says what a bf16 run costs there.

    .venv/bin/python research/bf16_cost.py
"""
from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from torch import nn  # noqa: E402

from trainer.model import cpu_bf16_native, cpu_name, run_lstm  # noqa: E402


def median_ms(step, repeats: int = 5) -> float:
    step()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def main() -> int:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    conv = nn.Sequential(nn.Conv2d(3, 32, 3, 2, 1), nn.BatchNorm2d(32), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1),
                         nn.ReLU(), nn.Conv2d(64, 128, 3, 2, 1), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten())
    frames = torch.randn(64, 3, 48, 64)
    lstm, history = nn.LSTM(9, 128, batch_first=True), torch.randn(32, 60, 9)
    print(f"{cpu_name()}: native bf16 {'yes' if cpu_bf16_native() else 'no'}, one thread")
    cost = {}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        def encoder():
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                y = conv(frames)
            y.float().sum().backward()

        def tokenizer():
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                y = run_lstm(lstm, history)
            y.float().sum().backward()
        cost[name] = (median_ms(encoder), median_ms(tokenizer))
        print(f"  {name}: encoder {cost[name][0]:.1f} ms, LSTM {cost[name][1]:.1f} ms (forward + backward)")
    print(f"  bf16 / fp32: encoder {cost['bf16'][0] / cost['fp32'][0]:.1f}x, "
          f"LSTM {cost['bf16'][1] / cost['fp32'][1]:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
