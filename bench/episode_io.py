"""Episode I/O benchmark: write a synthetic episode with the paper's sensor set as fast as one core allows, then time
opening it and reading a 1 s window of every stream.

    python bench/episode_io.py [--seconds 60] [--repeats 3]

Targets (issue 2): real-time factor >= 5; open + 1 s window <= 20 ms.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from collector.format.episode import Episode, EpisodeWriter
from collector.record.synthetic import SyntheticSource, write_synthetic


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    src = SyntheticSource()
    with tempfile.TemporaryDirectory() as tmp:
        rtf, bps = [], []
        for r in range(args.repeats):
            path = Path(tmp) / f"ep{r}.mcap"
            t0 = time.perf_counter()
            w = EpisodeWriter(path, {"episode_id": f"bench-{r}", "task": "synthetic"})
            write_synthetic(w, args.seconds, source=src)
            w.close()
            wall = time.perf_counter() - t0
            rtf.append(args.seconds / wall)
            bps.append(path.stat().st_size / args.seconds)
        print(f"write: real-time factor {statistics.median(rtf):.2f} (median of {args.repeats}; "
              f"runs {', '.join(f'{x:.2f}' for x in rtf)}), {statistics.median(bps) / 1e6:.2f} MB per stream second")

        from collector.format import episode
        # Chunk checks, alternating on the same content so load hits every variant alike:
        #   new files: zstd's content checksum (checked by zstd as it decompresses), the default;
        #   old files (no zstd checksum), CRC-32 checked: how this version reads what older versions wrote;
        #   old files, no check: how older versions read (the baseline).
        episode.ZSTD_CHECKSUM = False
        old = Path(tmp) / "old-format.mcap"
        w = EpisodeWriter(old, {"episode_id": "bench-old", "task": "synthetic"})
        write_synthetic(w, args.seconds, source=src)
        w.close()
        episode.ZSTD_CHECKSUM = True
        variants = {"new file, zstd checksum": (path, True), "old file, CRC-32 checked": (old, True),
                    "old file, unchecked (baseline)": (old, False)}
        runs = {k: ([], [], []) for k in variants}
        for i in range(20):
            for name, (file, check) in variants.items():
                episode.CHECK_CRC = check
                opens, windows, decodes = runs[name]
                t0 = time.perf_counter()
                ep = Episode(file)
                streams = list(ep.streams)
                t1 = time.perf_counter()
                mid = ep.start_ns + int((ep.duration_s * (0.2 + 0.03 * i)) * 1e9)
                win = ep.read_many(streams, mid, mid + 1_000_000_000)
                t2 = time.perf_counter()
                for s in win["rgb"] + win["tactile"] + win["depth"]:
                    s.value
                t3 = time.perf_counter()
                ep.close()
                opens.append(t1 - t0)
                windows.append(t2 - t1)
                decodes.append(t3 - t2)
        episode.CHECK_CRC = True
        n = sum(len(v) for v in win.values())
        base = statistics.median(runs["old file, unchecked (baseline)"][1])
        for name, (opens, windows, decodes) in runs.items():
            print(f"{name}: open {statistics.median(opens) * 1e3:.1f} ms median; 1 s window of all streams "
                  f"({n} messages): {statistics.median(windows) * 1e3:.1f} ms median "
                  f"({statistics.median(windows) / base:.2f}x baseline); open + window "
                  f"{statistics.median(o + w for o, w in zip(opens, windows)) * 1e3:.1f} ms; decoding its images to "
                  f"arrays {statistics.median(decodes) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
