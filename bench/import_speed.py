"""Import speed: a 20-episode LeRobot v3.0 dataset with video, remuxed against decoded and encoded again.

    .venv/bin/python bench/import_speed.py [--episodes 20] [--seconds 15] [--repeats 3] [--vcodec libsvtav1]

The dataset is written once by lerobot itself (bench/lerobot_write.py in the lerobot venv that
bench/lerobot_check.py makes; cached under ~/.cache/msbot/bench/): an SO-101-like arm, six joints, two 640x480
cameras at 30 fps in lerobot's default encoding (SVT-AV1, GOP 2, crf 30). Each repeat runs `msbot import lerobot`
as a whole process into a fresh dataset, once with `--video remux` (the default: every packet kept as it was
encoded) and once with `--video transcode` (every frame decoded and encoded as h264), alternating so that the
machine's noise falls on both. Reported: medians of the wall time, episodes per minute, the real-time factor
(seconds recorded / seconds importing) and the ratio of the two.

Target: remuxed import at >= 50x real time on this machine (2 cores).
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from lerobot_check import lerobot_venv  # noqa: E402

TARGET = 50.0


def source(args) -> Path:
    cache = Path(args.cache).expanduser() / f"lerobot-so101-{args.episodes}x{args.seconds:g}s-{args.vcodec}"
    if (cache / "meta" / "info.json").exists():
        return cache
    py = lerobot_venv(Path(args.venv).expanduser())
    tmp = cache.with_name(cache.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"writing the source dataset with lerobot ({args.episodes} episodes of {args.seconds:g} s) ...", flush=True)
    subprocess.run([str(py), str(ROOT / "bench" / "lerobot_write.py"), str(tmp), "--episodes", str(args.episodes),
                    "--seconds", str(args.seconds), "--vcodec", args.vcodec], check=True,
                   stdout=subprocess.DEVNULL)
    tmp.rename(cache)
    return cache


def run_import(src: Path, mode: str) -> tuple[float, str]:
    out = Path(tempfile.mkdtemp(prefix=f"msbot-import-{mode}-")) / "ds"
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "collector.cli", "import", "lerobot", str(src), str(out), "--video",
                        mode], capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"import ({mode}) failed: {r.stderr.strip()}")
    shutil.rmtree(out.parent, ignore_errors=True)
    return wall, r.stdout.strip().splitlines()[-1]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--vcodec", default="libsvtav1")
    p.add_argument("--cache", default="~/.cache/msbot/bench")
    p.add_argument("--venv", default="~/.cache/msbot/lerobot-venv")
    args = p.parse_args()
    src = source(args)
    info = json.loads((src / "meta" / "info.json").read_text())
    recorded = info["total_frames"] / info["fps"]
    size = sum(f.stat().st_size for f in src.rglob("*") if f.is_file()) / 1e6
    print(f"source: {src} ({info['total_episodes']} episodes, {recorded:.0f} s, {size:.0f} MB)")
    times = {"remux": [], "transcode": []}
    for k in range(args.repeats):
        for mode in times:
            wall, line = run_import(src, mode)
            times[mode].append(wall)
            print(f"  repeat {k + 1} {mode:9s} {wall:6.1f} s   ({line[:110]})", flush=True)
    print()
    print(f"{'mode':10s} {'median s':>9s} {'episodes/min':>13s} {'x real time':>12s}")
    for mode, ts in times.items():
        m = statistics.median(ts)
        print(f"{mode:10s} {m:9.2f} {info['total_episodes'] / m * 60:13.1f} {recorded / m:12.1f}")
    remux, trans = statistics.median(times["remux"]), statistics.median(times["transcode"])
    factor = recorded / remux
    print(f"\nremux is {trans / remux:.1f}x faster than decode-and-encode; remuxed import at {factor:.0f}x real time "
          f"(target >= {TARGET:.0f}x): {'met' if factor >= TARGET else 'NOT met'}")


if __name__ == "__main__":
    main()
