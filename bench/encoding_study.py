"""Per-stream encodings for smaller episode files: today's JPEG and raw depth vs x264 and predicted depth.
One thread, medians of 3 repeats, on the synthetic source and on raw simulator frames (middle of a scripted episode).

    python bench/encoding_study.py [--frames 60] [--quick] [--task peg_insertion]     # --quick: 20 frames, 1 repeat

Colour (rgb 640x480 @30 Hz, tactile 400x300 @15 Hz): JPEG at IMAGE_QUALITY (today) vs libx264 ultrafast zerolatency
crf 23/18 (yuv420p, closed 1 s GOPs, no B-frames): bytes per stream second, encode/decode ms per frame (RGB<->YUV
included), PSNR mean/min vs raw, worst seek (fresh decoder, keyframe to the GOP's last frame), and a bare 4:2:0 round
trip: the PSNR ceiling of any 4:2:0 codec. Depth (uint16 mm @30 Hz): zstd-1 raw (today), left residual + byte planes
+ zstd-1 (lossless), the same on 3 mm steps (<= 1 mm), 16-bit PNG, round trips checked. The summary totals the
paper's sensor set (+ 44.1 kHz int16 mono audio, as today) today vs recommended, and the encode CPU that implies.
Targets: >= 4x fewer bytes per stream second; colour PSNR >= 40 dB vs raw; depth within its bound (1 mm).
"""
import os

os.environ["OMP_NUM_THREADS"] = "1"   # before numpy and cv2 start their thread pools

import argparse
import statistics
import sys
import time
from fractions import Fraction

import av
import cv2
import numpy as np
import zstandard
from rich.console import Console
from rich.table import Table

import sim
from collector.format.depth_codec import max_error_mm, pack, unpack
from collector.format.codecs import jpeg_bytes
from collector.format.episode import IMAGE_QUALITY
from collector.progress import progress
from collector.record.synthetic import AUDIO_RATE, SyntheticSource

cv2.setNumThreads(1)
av.logging.set_level(av.logging.ERROR)
Z1, ZD = zstandard.ZstdCompressor(level=1), zstandard.ZstdDecompressor()   # zstd-1: today's MCAP chunk level
RATE = {"rgb": 30, "tactile": 15, "depth": 30}
JPEG = f"JPEG q{IMAGE_QUALITY} (today)"


def sources(n, task):
    """Per source: n frames of rgb and depth, n/2 of tactile (the same n/30 s), and audio."""
    syn = SyntheticSource()
    out = {"syn": {k: (getattr(syn, k) * n)[:m] for k, m in (("rgb", n), ("depth", n), ("tactile", max(n // 2, 1)))}}
    out["syn"]["audio"] = [syn.audio]

    def run(keep=None, lo=0.0, **kw):   # the scripted expert, seed 0; keeps the samples of [lo, lo + n/30)
        env = sim.make(task, **kw)
        obs, info, expert, done = env.reset(0), env.info(), env.expert(0), False
        while not done:
            for k, v in obs["samples"].items():
                if keep is not None and k in keep:
                    keep[k] += [np.ascontiguousarray(x) for t, x in v if lo <= t < lo + n / 30]
            if (signs := expert.act(obs, info)) is None:
                break
            obs, _, term, trunc, info = env.step(env.move_for(signs))
            done = term or trunc
        return obs["t"]

    # A physics-only pass (fast) finds the episode's length; the rendered pass keeps only a window from its middle.
    out["sim"] = {k: [] for k in ("rgb", "depth", "tactile", "audio")}
    run(out["sim"], run(sensors={"enabled": ()}) / 2 - n / 60)
    out["sim"]["audio"] = out["sim"]["audio"] or out["syn"]["audio"]   # peg_insertion has no microphone
    return out


def timed(fn, reps):   # fn()'s result and its median wall time in ms
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        res = fn()
        ts.append(time.perf_counter() - t)
    return res, statistics.median(ts) * 1e3


def psnr(a, b):
    mse = np.mean((a.astype(np.float32) - b.astype(np.float32)) ** 2)
    return 99.0 if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def x264_enc(frames, hz, crf):
    c = av.CodecContext.create("libx264", "w")
    c.height, c.width = frames[0].shape[:2]
    c.pix_fmt, c.time_base, c.framerate = "yuv420p", Fraction(1, hz), Fraction(hz, 1)
    c.gop_size, c.max_b_frames, c.thread_count = hz, 0, 1
    c.options = {"preset": "ultrafast", "tune": "zerolatency", "crf": str(crf),
                 "x264-params": f"keyint={hz}:min-keyint={hz}:scenecut=0:bframes=0:open-gop=0:threads=1"}
    out = []
    for i, f in enumerate(frames):
        vf = av.VideoFrame.from_ndarray(f, format="rgb24").reformat(format="yuv420p")
        vf.pts = i
        pk = c.encode(vf)
        # one access unit out per frame in (one message each); a keyframe exactly once a second (closed GOPs)
        assert len(pk) == 1 and pk[0].is_keyframe == (i % hz == 0), (i, len(pk))
        out.append(bytes(pk[0]))
    return out


def h264_dec(bufs, last=False):
    d = av.CodecContext.create("h264", "r")
    d.thread_count = 1
    frs = [fr for b in bufs for fr in d.decode(av.Packet(b))] + list(d.decode(None))
    return [fr.to_ndarray(format="rgb24") for fr in (frs[-1:] if last else frs)]


COLOUR = {   # name: (encode(frames, hz) -> buffers, decode(buffers) -> frames)
    JPEG: (lambda fs, hz: [jpeg_bytes(f, IMAGE_QUALITY).tobytes() for f in fs],   # the recorder's own JPEG path
           lambda bs: [cv2.cvtColor(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                       for b in bs]),
    "x264 crf23": (lambda fs, hz: x264_enc(fs, hz, 23), h264_dec),
    "x264 crf18": (lambda fs, hz: x264_enc(fs, hz, 18), h264_dec),
    # no codec at all: what chroma subsampling alone loses, the ceiling of every yuv420p codec
    "4:2:0, no codec": (lambda fs, hz: [av.VideoFrame.from_ndarray(f, format="rgb24").reformat(
        format="yuv420p").to_ndarray(format="rgb24") for f in fs], None)}


def colour(frames, hz, name, reps):
    enc, dec = COLOUR[name]
    bufs, enc_ms = timed(lambda: enc(frames, hz), reps)
    r, back = {}, bufs
    if dec is not None:
        back, dec_ms = timed(lambda: dec(bufs), reps)
        r = {"Bps": sum(map(len, bufs)) / len(bufs) * hz, "enc": enc_ms / len(frames), "dec": dec_ms / len(frames)}
    if dec is h264_dec:   # worst case: each full GOP's last frame from its keyframe (all frames if fewer than a GOP)
        gops = [bufs[k:k + hz] for k in range(0, max(len(bufs) - hz, 0) + 1, hz)]
        r["seek"] = statistics.median(timed(lambda: h264_dec(g, last=True), reps)[1] for g in gops)
    assert len(back) == len(frames)
    ps = [psnr(a, b) for a, b in zip(frames, back)]
    return {**r, "psnr": float(np.mean(ps)), "psnr_min": min(ps)}


DEPTH = {   # name: (encode(frame) -> bytes, decode(bytes, shape) -> frame, max error allowed in mm)
    "zstd-1 raw (today)": (lambda d: Z1.compress(d.tobytes()),
                           lambda b, s: np.frombuffer(ZD.decompress(b), "<u2").reshape(s), 0),
    "resid zstd-1 (lossless)": (pack, unpack, 0),                  # collector/format/depth_codec.py
    "q3 resid zstd-1": (lambda d: pack(d, 3), lambda b, s: unpack(b, s, 3), max_error_mm(3)),
    "PNG 16-bit (cv2 level 1)": (lambda d: cv2.imencode(".png", d, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes(),
                                 lambda b, s: cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED), 0)}


def depth(frames, name, reps):
    enc, dec, bound = DEPTH[name]
    bufs, enc_ms = timed(lambda: [enc(d) for d in frames], reps)
    back, dec_ms = timed(lambda: [dec(b, d.shape) for b, d in zip(bufs, frames)], reps)
    err = max(int(np.abs(a.astype(np.int32) - b.astype(np.int32)).max()) for a, b in zip(frames, back))
    assert err <= bound, f"{name}: max error {err} mm > {bound} mm"
    size = sum(map(len, bufs)) / len(bufs)
    return {"ratio": frames[0].nbytes / size, "Bps": size * RATE["depth"], "enc": enc_ms / len(frames),
            "dec": dec_ms / len(frames), "err": f"{err} (<= {bound})"}


def table(title, cols, rows):
    t = Table(title=title, title_justify="left")
    for i, c in enumerate(cols):
        t.add_column(c, justify="left" if i < 2 else "right")
    for r in rows:
        t.add_row(*r)
    return t


def cell(r, key, spec, scale=1.0):   # "–" where a row has no such figure (the 4:2:0 rows have no size or timing)
    return format(r[key] / scale, spec) if key in r else "–"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="frames at 30 Hz per source (tactile: half as many)")
    ap.add_argument("--quick", action="store_true", help="20 frames, 1 repeat")
    ap.add_argument("--task", default="peg_insertion", choices=sim.TASKS, help="the simulator's task")
    a = ap.parse_args()
    n, reps = (min(a.frames, 20), 1) if a.quick else (a.frames, 3)
    col, dep, audio = {}, {}, {}
    con = Console(width=None if sys.stdout.isatty() else 120)   # piped output: wide enough for the tables
    with progress() as bar:
        job = bar.add_task(f"rendering {a.task}", total=1 + 2 * (2 * len(COLOUR) + len(DEPTH)), status="")
        src = sources(n, a.task)
        bar.advance(job)
        for s, fr in src.items():
            pcm = np.concatenate(fr["audio"]).astype("<i2").tobytes()   # stored raw today, zstd-1 at chunk level
            size, ms = timed(lambda: len(Z1.compress(pcm)), reps)
            audio[s] = (size * AUDIO_RATE * 2 / len(pcm), ms * AUDIO_RATE * 2 / len(pcm))   # per stream second
            for stream, m in [(k, m) for k in ("rgb", "tactile") for m in COLOUR] + [("depth", m) for m in DEPTH]:
                bar.update(job, description=f"{s} {stream}: {m}")
                if stream == "depth":
                    dep[s, m] = depth(fr["depth"], m, reps)
                else:
                    col[s, stream, m] = colour(fr[stream], RATE[stream], m, reps)
                bar.advance(job)

    head = f"{n} frames at 30 Hz, {reps} repeat(s), one thread; sim = {a.task}"
    for stream in ("rgb", "tactile"):
        h, w = src["syn"][stream][0].shape[:2]
        con.print(table(f"{stream} {w}x{h} @{RATE[stream]} Hz: {head}",
                        ("source", "method", "kB/s", "enc ms", "dec ms", "PSNR mean", "PSNR min", "seek ms"),
                        [(s, m, cell(r, "Bps", ".0f", 1e3), cell(r, "enc", ".2f"), cell(r, "dec", ".2f"),
                          f"{r['psnr']:.2f}", f"{r['psnr_min']:.2f}", cell(r, "seek", ".1f"))
                         for s in src for m in COLOUR for r in [col[s, stream, m]]]))
    con.print(table(f"depth 640x480 uint16 mm @30 Hz: {head}",
                    ("source", "method", "ratio", "MB/s", "enc ms", "dec ms", "max err mm"),
                    [(s, m, f"{r['ratio']:.2f}", f"{r['Bps'] / 1e6:.2f}", f"{r['enc']:.2f}", f"{r['dec']:.2f}",
                      r["err"]) for (s, m), r in dep.items()]))

    # The paper's sensor set per stream second: bytes, and encode CPU (encode ms per second of data / 10 = % of a core)
    rows = []
    for s in src:
        tot = []
        for rgb, tac, dm in ((JPEG, JPEG, "zstd-1 raw (today)"), ("x264 crf23", "x264 crf18", "q3 resid zstd-1")):
            parts = {"rgb": col[s, "rgb", rgb], "tactile": col[s, "tactile", tac], "depth": dep[s, dm]}
            tot += [sum(p["Bps"] for p in parts.values()) + audio[s][0],
                    (sum(p["enc"] * RATE[k] for k, p in parts.items()) + audio[s][1]) / 10]
        b0, c0, b1, c1 = tot
        rows.append((s, f"{b0 / 1e6:.2f} → {b1 / 1e6:.2f}", f"{b0 / b1:.1f}x", f"{c0:.0f} % → {c1:.0f} %",
                     f"{col[s, 'rgb', 'x264 crf23']['psnr_min']:.2f} / "
                     f"{col[s, 'tactile', 'x264 crf18']['psnr_min']:.2f}"))
    con.print(table("Summary, rgb + tactile + depth + audio: today vs recommended (x264 crf23 rgb, crf18 tactile, "
                    "depth q3 resid zstd-1)", ("source", "MB per stream second", "ratio (>= 4x)",
                                               "encode CPU (1 core)", "new PSNR min rgb / tactile (>= 40)"), rows))
    con.print("Syn colour cannot reach 40 dB: its per-channel noise caps even 4:2:0 with no codec. Judge PSNR on sim.")


if __name__ == "__main__":
    main()
