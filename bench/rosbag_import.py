"""How fast `msbot import rosbag` runs: messages per second and the real-time factor (seconds of recording imported
per second of wall time), with the starting map, on

  - a synthetic take the size of a real one, written with rosbags' writers as ROS 1 and as ROS 2 MCAP: colour
    640x480 rgb8 and depth 640x480 16UC1 at 30 Hz, 7 joints at 100 Hz, joint commands at 10 Hz, a wrench at 100 Hz,
    16 kHz audio in 0.1 s chunks (`--seconds`, default 20);
  - every public bag in tests/data that imports with the starting map (they are small: the figures there are
    mostly the fixed cost of opening a bag and a dataset).

    .venv/bin/python bench/rosbag_import.py [--seconds 20]

Target: the synthetic take imports faster than it was recorded (>= 1x real time), so a day's bags import within
the day.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "importers"))

from bag_testkit import JOINT_NAMES, Msgs, T0, write_bag  # noqa: E402

from collector.errors import UserError  # noqa: E402
from collector.interchange.rosbag_import import import_rosbag  # noqa: E402
from collector.record.synthetic import SyntheticSource  # noqa: E402

REAL = ["rosbag1-deepen-grade-synthetic/sample_ros1.bag", "rosbag2-deepen-grade-synthetic-db3",
        "mcap-ros2-deepen-grade-synthetic/sample.mcap", "mcap-ros2-kalanos-tiny-synthetic/mcap_tiny.mcap",
        "rosbag1-fetch-calibration-jointstate/calibration_poses.bag"]


def take(storage: str, seconds: float) -> dict:
    m, src = Msgs(storage), SyntheticSource()
    topics: dict = {}

    def add(topic, msgtype, t, msg):
        topics.setdefault(topic, (msgtype, []))[1].append((t, msg))
    names = [f"joint_{k}" for k in range(6)] + [JOINT_NAMES[-1]]
    for i in range(int(seconds * 30)):
        t = T0 + int(i * 1e9 / 30)
        add("/camera/color/image_raw", "sensor_msgs/msg/Image", t, m.image(t - 2_000_000, "rgb8", src.rgb[i % 8]))
        add("/camera/depth/image_raw", "sensor_msgs/msg/Image", t, m.image(t - 2_000_000, "16UC1", src.depth[i % 8]))
    for i in range(int(seconds * 100)):
        t = T0 + i * 10_000_000
        pos = [math.sin(i / 100 + k) for k in range(7)]
        add("/joint_states", "sensor_msgs/msg/JointState", t, m.joints(t, names, pos, [0.0] * 7, [0.0] * 7))
        add("/ft_sensor", "geometry_msgs/msg/WrenchStamped", t, m.wrench(t, (0, 0, i % 7), (0, 0, 0)))
        if i % 10 == 0:
            add("/arm/joint_command", "sensor_msgs/msg/JointState", t, m.joints(t, names, pos))
    for i in range(int(seconds * 10)):
        t = T0 + (i + 1) * 100_000_000
        add("/audio/audio", "audio_common_msgs/msg/AudioData", t, m.audio(src.audio[:1600]))
    add("/audio/audio_info", "audio_common_msgs/msg/AudioInfo", T0, m.audio_info(16000))
    return topics


def measure(label: str, bag: Path, tmp: Path, target: float | None = None):
    t = time.perf_counter()
    try:
        r = import_rosbag([bag], tmp / f"ds-{label}")
    except UserError as e:
        print(f"{label:42s} not imported: {e}")
        return
    wall = time.perf_counter() - t
    size = sum(p.stat().st_size for p in bag.rglob("*")) if bag.is_dir() else bag.stat().st_size
    print(f"{label:42s} {size / 1e6:8.2f} MB {r.frames:7d} msgs {r.seconds:8.1f} s  {wall:6.2f} s wall  "
          f"{r.frames / wall:8.0f} msgs/s  {r.seconds / wall:7.1f}x real time"
          + (f" [target >= {target:g}x]" if target else ""))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for storage in ("ros1", "mcap"):
            t = time.perf_counter()
            bag = write_bag(tmp / f"take-{storage}", storage, take(storage, args.seconds))
            print(f"(wrote the {storage} take in {time.perf_counter() - t:.1f} s)")
            measure(f"synthetic {args.seconds:g} s take ({storage})", bag, tmp, target=1.0)
        for name in REAL:
            measure(name, ROOT / "tests" / "data" / name, tmp)
    print(f"numpy {np.__version__}; one process, the machine's cores as available")


if __name__ == "__main__":
    main()
