"""Recorder benchmark: the paper's sensor set (RGB 640x480@30, depth 640x480@30, tactile 400x300@15, audio 44.1 kHz,
pose and actions at 5 Hz) from the synthetic source, through the threaded recorder into a real episode file.

    .venv/bin/python bench/record.py            # 20 s episodes, 3 repeats each, medians
    .venv/bin/python bench/record.py --quick    # 4 s, 1 repeat (checks that it works)

Each encoding set is run side by side, alternating, in the same run: "before" (JPEG q90, raw depth: the encodings
before 0.2) and "default" (h264, depth in 5 mm steps; collector.format.codecs.DEFAULTS). Real-time pace: dropped
frames (target 0), the recorder's CPU share of one core, and bytes per second. Full speed: real-time factor
(recorded seconds per wall second).
"""
import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, Episode, load_task  # noqa: E402
from collector.record.devices.synthetic import SyntheticRobot  # noqa: E402
from collector.record.recorder import RecorderConfig, Session  # noqa: E402

PAPER = ("rgb", "depth", "tactile", "audio")
ENCODINGS = {"before": {"rgb": "jpeg", "tactile": "jpeg", "depth": "raw"}, "default": {}}


def run(seconds: float, realtime: bool, encodings: dict) -> dict:
    spec = load_task("pouring")
    with tempfile.TemporaryDirectory() as tmp, Dataset(Path(tmp) / "ds", create=True) as ds:
        robot = SyntheticRobot(spec, realtime=realtime, modalities=PAPER)
        with Session(ds, spec, spec.resolve_params({}), robot, "bench", "bench", check_space=False,
                     config=RecorderConfig(encodings=encodings)) as session:
            take = session.begin()
            wall0, cpu0 = time.perf_counter(), time.process_time()
            n = int(seconds * spec.control_hz)
            for k in range(n):
                if realtime:
                    due = take.start_ns + int(k * 1e9 / spec.control_hz)
                    time.sleep(max(0.0, (due - session.clock.now_ns()) / 1e9))
                take.step(spec.action(k % spec.num_actions))
            row = take.save()
            wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        with Episode(ds.path_of(row)) as ep:
            rec = ep.recording
            size = ep.path.stat().st_size
            counts = {s: ep.streams[s].count for s in PAPER}
        return {"wall_s": wall, "cpu_share": cpu / wall, "rtf": seconds / wall,
                "dropped": sum(rec["dropped"].values()), "status": rec["status"], "mb_per_s": size / 1e6 / seconds,
                "counts": counts}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    if a.quick:
        a.seconds, a.repeats = 4.0, 1
    live = {k: [] for k in ENCODINGS}
    fast = {k: [] for k in ENCODINGS}
    for _ in range(a.repeats):            # alternating, so that the machine's load falls on both alike
        for name, enc in ENCODINGS.items():
            live[name].append(run(a.seconds, True, enc))
    for _ in range(a.repeats):
        for name, enc in ENCODINGS.items():
            fast[name].append(run(a.seconds, False, enc))
    med = lambda rs, k: statistics.median(r[k] for r in rs)   # noqa: E731
    print(f"paper sensor set, {a.seconds:g} s episodes, {a.repeats} repeat(s), medians")
    for name in ENCODINGS:
        lv, fs = live[name], fast[name]
        print(f"{name:8s} real-time pace: dropped frames {med(lv, 'dropped'):.0f} (target 0), recorder CPU "
              f"{100 * med(lv, 'cpu_share'):.1f}% of one core, {med(lv, 'mb_per_s'):.2f} MB/s, "
              f"frames {lv[0]['counts']}, status {lv[0]['status']}")
        print(f"{name:8s} full speed:     real-time factor {med(fs, 'rtf'):.1f}x, "
              f"CPU {100 * med(fs, 'cpu_share'):.0f}% of one core, dropped {med(fs, 'dropped'):.0f}")


if __name__ == "__main__":
    main()
