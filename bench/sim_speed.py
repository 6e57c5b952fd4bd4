"""Real-time factor of the simulator (sim seconds per wall second), all default sensors, one process.

    python bench/sim_speed.py [--quick]

Target: >= 1x real time with every default sensor rendered, so keyboard teleoperation (which runs the simulator at
wall-clock pace) never waits for it.
"""
import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sim  # noqa: E402


def rtf(task, seed, seconds):
    env = sim.make(task)
    obs, info = env.reset(seed), None
    expert = env.expert(seed)
    t0 = time.perf_counter()
    while obs["t"] < seconds and (signs := expert.act(obs, info)) is not None:
        obs, _, term, trunc, info = env.step(env.move_for(signs))
        if term or trunc:
            break
    return obs["t"] / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="one short run per task")
    a = ap.parse_args()
    runs, seconds = (1, 8.0) if a.quick else (3, 40.0)
    for task in sim.TASKS:
        r = [rtf(task, s, seconds) for s in range(runs)]
        print(f"{task:14s} real-time factor {statistics.median(r):5.2f}  (median of {runs}: "
              + ", ".join(f"{x:.2f}" for x in r) + ")  [target >= 1]")


if __name__ == "__main__":
    main()
