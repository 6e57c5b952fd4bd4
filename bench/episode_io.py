"""Episode I/O benchmark: the encodings before 0.2 (JPEG q90, raw depth) and the new ones side by side in the same
run, on the synthetic source (the paper's sensor set) and on a simulated episode (scripted peg insertion: rgb, depth,
tactile at the simulator's full sizes).

    .venv/bin/python bench/episode_io.py [--seconds 30] [--repeats 3]     # --quick: 6 s, 1 repeat

Per variant and source: bytes per stream second (all streams, and per image/depth stream), the ratio to "before",
colour PSNR against the raw frames (min and mean over rgb and tactile), the largest depth error in mm; on the
synthetic source also the write speed (one thread, as fast as it goes: real-time factor) and, over 20 windows at
different places, opening the file + reading a 1 s window of every stream (median) and decoding that window's
images. Targets: total >= 4x smaller, colour >= 40 dB, depth within its bound (the default's: 2 mm),
open + 1 s window <= 20 ms. The synthetic frames' per-pixel colour noise caps any 4:2:0 codec near 32 dB
(bench/encoding_study.py), JPEG included, so the 40 dB figure is read on the simulator's frames.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, Episode, load_task  # noqa: E402
from collector.format.codecs import DEFAULTS  # noqa: E402
from collector.format.episode import EpisodeWriter  # noqa: E402
from collector.progress import progress  # noqa: E402
from collector.record.devices import sim as simdev  # noqa: E402
from collector.record.scripted import record_scripted  # noqa: E402
from collector.record.synthetic import SyntheticSource, write_synthetic  # noqa: E402

VARIANTS = {
    "before (jpeg q90, raw depth)": {"rgb": "jpeg", "tactile": "jpeg", "depth": "raw"},
    "default (h264, depth <= 2 mm)": dict(DEFAULTS),
    "h264, depth <= 1 mm": {**DEFAULTS, "depth": "delta:step_mm=3"},
    "h264, lossless depth": {**DEFAULTS, "depth": "delta"},
}
IMAGES = ("rgb", "tactile")
FIDELITY_FRAMES = 150   # per stream: the first 5 s at 30 Hz


def psnr(a, b) -> float:
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return float(10 * np.log10(255 ** 2 / max(mse, 1e-9)))


def fidelity(path: Path, raw: dict) -> dict:
    """PSNR of the colour streams and the depth error, frame by frame against the raw frames written."""
    out = {}
    with Episode(path) as ep:
        for name, frames in raw.items():
            got = ep.read(name)[:len(frames)]
            if name in IMAGES:
                out[name] = [psnr(s.decode(), r) for s, r in zip(got, frames)]
            else:
                out[name] = max(int(np.abs(s.decode().astype(np.int64) - r).max()) for s, r in zip(got, frames))
    return out


def stream_bytes(path: Path) -> dict:
    with Episode(path) as ep:
        return {n: sum(len(s.data) for s in ep.read(n)) / ep.duration_s for n in ep.streams if n in (*IMAGES, "depth")}


def windows(path: Path, n: int = 20):
    opens, decodes = [], []
    for i in range(n):
        t0 = time.perf_counter()
        with Episode(path) as ep:
            mid = ep.start_ns + int(ep.duration_s * (0.1 + 0.04 * i) * 1e9)
            win = ep.read_many(list(ep.streams), mid, mid + 1_000_000_000)
            t1 = time.perf_counter()
            for name in (*IMAGES, "depth"):
                for s in win.get(name, []):
                    s.value
            t2 = time.perf_counter()
        opens.append(t1 - t0)
        decodes.append(t2 - t1)
    return statistics.median(opens) * 1e3, statistics.median(decodes) * 1e3


def synthetic(tmp: Path, seconds: float, repeats: int, bar, task) -> dict:
    src = SyntheticSource()
    out = {}
    for name, enc in VARIANTS.items():
        rtf = []
        for r in range(repeats):
            path = tmp / f"syn-{len(out)}-{r}.mcap"
            t0 = time.perf_counter()
            w = EpisodeWriter(path, {"episode_id": f"bench-{r}", "task": "synthetic"})
            write_synthetic(w, seconds, source=src, encodings=enc)
            w.close()
            rtf.append(seconds / (time.perf_counter() - t0))
            bar.update(task, advance=1)
        raw = {k: [getattr(src, k)[i % src.pool] for i in range(min(FIDELITY_FRAMES, int(seconds * hz)))]
               for k, hz in (("rgb", 30), ("tactile", 15), ("depth", 30))}
        out[name] = {"path": path, "mb_s": path.stat().st_size / seconds / 1e6, "rtf": statistics.median(rtf),
                     "streams": stream_bytes(path), "fidelity": fidelity(path, raw), "windows": windows(path)}
    return out


def simulated(tmp: Path, seconds: float, bar, task) -> dict:
    spec = load_task("peg_insertion")
    out = {}
    push = simdev.SimSensor.push
    for name, enc in VARIANTS.items():
        raw = defaultdict(list)

        def keep(self, frame, raw=raw):   # the frames exactly as the simulator handed them to the recorder
            if self.name in (*IMAGES, "depth") and len(raw[self.name]) < FIDELITY_FRAMES:
                raw[self.name].append(np.array(frame.value))
            return push(self, frame)

        simdev.SimSensor.push = keep
        try:
            with Dataset(tmp / f"sim-{len(out)}", create=True) as ds:
                row = record_scripted(ds, spec, spec.resolve_params({}), seed=0, max_seconds=seconds, encodings=enc)
                path = ds.path_of(row)
        finally:
            simdev.SimSensor.push = push
        with Episode(path) as ep:
            dur = ep.duration_s
        out[name] = {"path": path, "mb_s": path.stat().st_size / dur / 1e6, "streams": stream_bytes(path),
                     "fidelity": fidelity(path, dict(raw))}
        bar.update(task, advance=1)
    return out


def report(title: str, res: dict):
    base = next(iter(res.values()))["mb_s"]
    print(f"\n{title}")
    for name, r in res.items():
        fid = r["fidelity"]
        colour = [v for k in IMAGES if k in fid for v in fid[k]]
        per = ", ".join(f"{k} {v / 1e3:.0f} kB/s" for k, v in r["streams"].items())
        line = (f"  {name}: {r['mb_s']:.2f} MB per stream second ({base / r['mb_s']:.2f}x smaller than before; {per}); "
                f"colour PSNR min {min(colour):.1f} / mean {statistics.mean(colour):.1f} dB"
                + (f" (rgb min {min(fid['rgb']):.1f}, tactile min {min(fid['tactile']):.1f})"
                   if "tactile" in fid else "")
                + (f"; depth max error {fid['depth']} mm" if "depth" in fid else ""))
        if "rtf" in r:
            line += (f"; write real-time factor {r['rtf']:.2f}; open + 1 s window {r['windows'][0]:.1f} ms median, "
                     f"decoding its images {r['windows'][1]:.0f} ms")
        print(line)
    # the targets, read on the default encodings
    r = res["default (h264, depth <= 2 mm)"]
    fid = r["fidelity"]
    colour = min(v for k in IMAGES if k in fid for v in fid[k])
    verdict = [f"{base / r['mb_s']:.2f}x smaller [target >= 4x]",
               f"colour PSNR min {colour:.1f} dB [target >= 40; judged on the simulated episode]"]
    if "depth" in fid:
        verdict.append(f"depth max error {fid['depth']} mm [target <= 2]")
    if "windows" in r:
        verdict.append(f"open + 1 s window {r['windows'][0]:.1f} ms [target <= 20]")
    print("  default against the targets: " + "; ".join(verdict))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    if a.quick:
        a.seconds, a.repeats = 6.0, 1
    with tempfile.TemporaryDirectory() as tmp, progress() as bar:
        task = bar.add_task("episode I/O", total=len(VARIANTS) * (a.repeats + 1), status="")
        syn = synthetic(Path(tmp), a.seconds, a.repeats, bar, task)
        sim_res = simulated(Path(tmp), a.seconds, bar, task)
    report(f"synthetic source, paper's sensor set ({a.seconds:g} s, write medians of {a.repeats})", syn)
    report(f"simulated peg insertion, scripted, seed 0 (up to {a.seconds:g} s)", sim_res)


if __name__ == "__main__":
    main()
