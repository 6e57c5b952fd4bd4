"""Recorder benchmark: the paper's sensor set (RGB 640x480@30, depth 640x480@30, tactile 400x300@15, audio 44.1 kHz,
pose and actions at 5 Hz) from the synthetic source, through the threaded recorder into a real episode file.

    .venv/bin/python bench/record.py            # 20 s episodes, 3 repeats each, medians
    .venv/bin/python bench/record.py --quick    # 4 s, 1 repeat (checks that it works)

Variants, alternating in the same run: "before" (JPEG q90, raw depth: the encodings before 0.2), "default" (h264,
depth in 5 mm steps; collector.format.codecs.DEFAULTS), and "default + live view" (the Foxglove live view on, with a
client in another process subscribed to every stream: `python -m collector.record.display URL`, which measures each
message's delay from capture to arrival). Real-time pace: dropped frames (target 0), the recorder's CPU share of one
core (its process: the live view's thread and server included, the client not), bytes per second; with the live view
the delay p95 per stream (target <= 200 ms) and the extra CPU over "default" (target <= 10 % of a core). Full speed:
real-time factor (recorded seconds per wall second).
"""
import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, Episode, load_task  # noqa: E402
from collector.record.devices.synthetic import SyntheticRobot  # noqa: E402
from collector.record.display import FoxgloveDisplay  # noqa: E402
from collector.record.recorder import RecorderConfig, Session  # noqa: E402

PAPER = ("rgb", "depth", "tactile", "audio")
VARIANTS = {"before": ({"rgb": "jpeg", "tactile": "jpeg", "depth": "raw"}, False), "default": ({}, False),
            "default + live view": ({}, True)}


def run(seconds: float, realtime: bool, encodings: dict, live_view: bool = False) -> dict:
    spec = load_task("pouring")
    display = client = None
    if live_view:
        display = FoxgloveDisplay(spec, port=0)
        client = subprocess.Popen([sys.executable, "-m", "collector.record.display", display.url, str(seconds + 2)],
                                  stdout=subprocess.PIPE, text=True)
        time.sleep(1.0)   # connected and subscribed before the take starts
    with tempfile.TemporaryDirectory() as tmp, Dataset(Path(tmp) / "ds", create=True) as ds:
        robot = SyntheticRobot(spec, realtime=realtime, modalities=PAPER)
        with Session(ds, spec, spec.resolve_params({}), robot, "bench", "bench", check_space=False,
                     config=RecorderConfig(encodings=encodings), display=display) as session:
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
    view = {}
    if display is not None:
        view = json.loads(client.communicate(timeout=seconds + 30)[0])
        display.close()
    return {"wall_s": wall, "cpu_share": cpu / wall, "rtf": seconds / wall,
            "dropped": sum(rec["dropped"].values()), "status": rec["status"], "mb_per_s": size / 1e6 / seconds,
            "counts": counts, "view": view, "view_dropped": display.dropped if display else 0}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    if a.quick:
        a.seconds, a.repeats = 4.0, 1
    live = {k: [] for k in VARIANTS}
    fast = {k: [] for k in VARIANTS if not VARIANTS[k][1]}
    for _ in range(a.repeats):            # alternating, so that the machine's load falls on all alike
        for name, (enc, view) in VARIANTS.items():
            live[name].append(run(a.seconds, True, enc, view))
    for _ in range(a.repeats):
        for name in fast:
            fast[name].append(run(a.seconds, False, VARIANTS[name][0]))
    med = lambda rs, k: statistics.median(r[k] for r in rs)   # noqa: E731
    print(f"paper sensor set, {a.seconds:g} s episodes, {a.repeats} repeat(s), medians")
    extra = [v["cpu_share"] - d["cpu_share"] for v, d in zip(live["default + live view"], live["default"])]
    for name in VARIANTS:
        lv = live[name]
        if VARIANTS[name][1]:
            topics = sorted(lv[0]["view"])
            delays = ", ".join(f"{t} {statistics.median(r['view'][t]['delay_p95_ms'] for r in lv):.0f} ms "
                               f"({statistics.median(r['view'][t]['rate_hz'] for r in lv):.0f} Hz)" for t in topics)
            print(f"{name}: dropped in the file {med(lv, 'dropped'):.0f} (target 0), "
                  f"recorder CPU {100 * med(lv, 'cpu_share'):.1f}%"
                  f" of one core, extra over default {100 * statistics.median(extra):.1f}% [target <= 10] (pairs "
                  f"{', '.join(f'{100 * x:.1f}' for x in extra)}); dropped for the view {med(lv, 'view_dropped'):.0f};"
                  f" delay p95 per stream [target <= 200 ms]: {delays}")
            continue
        fs = fast[name]
        print(f"{name:8s} real-time pace: dropped frames {med(lv, 'dropped'):.0f} (target 0), recorder CPU "
              f"{100 * med(lv, 'cpu_share'):.1f}% of one core, {med(lv, 'mb_per_s'):.2f} MB/s, "
              f"frames {lv[0]['counts']}, status {lv[0]['status']}")
        print(f"{name:8s} full speed:     real-time factor {med(fs, 'rtf'):.1f}x, "
              f"CPU {100 * med(fs, 'cpu_share'):.0f}% of one core, dropped {med(fs, 'dropped'):.0f}")


if __name__ == "__main__":
    main()
