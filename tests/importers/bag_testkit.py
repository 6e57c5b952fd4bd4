"""Small real ROS bags for the importer tests (and bench/rosbag_import.py), written with rosbags' own writers (ROS 1,
ROS 2 sqlite3 and MCAP).

`write_bag(path, storage, topics)` writes {topic: (msgtype, [(receive_ns, message), ...])}; `scene(...)` builds the
messages of a short take with every type the importer converts (tiny 32x24 frames), with `Truth` recording what
went in so that tests compare what comes out against it.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

T0 = 1_700_000_000 * 10**9
HEADER_LAG_NS = 3_000_000        # header stamps are this much before the receive time
W, H = 32, 24
AUDIO_RATE, AUDIO_CHUNK = 16000, 1600

# audio_common_msgs is in no built-in type store: its definitions, as the package ships them
AUDIO_MSGS = {
    "audio_common_msgs/msg/AudioData": "uint8[] data\n",
    "audio_common_msgs/msg/AudioInfo": "uint8 channels\nuint32 sample_rate\nstring sample_format\nuint32 bitrate\n"
                                       "string coding_format\n",
    "audio_common_msgs/msg/AudioDataStamped": "std_msgs/Header header\naudio_common_msgs/AudioData audio\n",
}
STORAGES = ("ros1", "sqlite3", "mcap")


def typestore(storage: str):
    ts = get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE)
    extra = dict(AUDIO_MSGS)
    if storage == "ros1":   # Noetic's store has no tf2_msgs
        extra["tf2_msgs/msg/TFMessage"] = "geometry_msgs/TransformStamped[] transforms\n"
    for name, text in extra.items():
        ts.register(get_types_from_msg(text, name))
    return ts


def write_bag(path: Path, storage: str, topics: dict) -> Path:
    """Write the messages of each topic into a new bag; returns what to open (the .bag file or the bag folder)."""
    ts = typestore(storage)
    if storage == "ros1":
        path = path.with_suffix(".bag")
        writer = Writer1(path)
        serialize = ts.serialize_ros1
    else:
        writer = Writer2(path, version=9, storage_plugin=StoragePlugin.SQLITE3 if storage == "sqlite3"
                         else StoragePlugin.MCAP)
        serialize = ts.serialize_cdr
    with writer:
        events = []
        for topic, (msgtype, msgs) in topics.items():
            conn = writer.add_connection(topic, msgtype, typestore=ts)
            events += [(t, i, conn, msgtype, m) for i, (t, m) in enumerate(msgs)]
        for t, _, conn, msgtype, m in sorted(events, key=lambda e: (e[0], e[2].id, e[1])):
            writer.write(conn, t, serialize(m, msgtype))
    return path


class Msgs:
    """Message constructors of one storage's type store."""

    def __init__(self, storage: str):
        self.ts = typestore(storage)
        self.ros1 = storage == "ros1"

    def __getattr__(self, name):   # Msgs.Image -> sensor_msgs/msg/Image's class, found by its short name
        for full, cls in self.ts.types.items():
            if full.split("/")[-1] == name and full.split("/")[0] in (
                    "sensor_msgs", "geometry_msgs", "std_msgs", "tf2_msgs", "audio_common_msgs", "builtin_interfaces"):
                return cls
        raise AttributeError(name)

    def header(self, ns: int | None, frame: str = "frame"):
        ns = ns or 0
        t = self.Time(sec=ns // 10**9, nanosec=ns % 10**9)
        return self.Header(seq=0, stamp=t, frame_id=frame) if self.ros1 else self.Header(stamp=t, frame_id=frame)

    def image(self, ns, encoding: str, pixels: np.ndarray, pad: int = 0):
        h, w = pixels.shape[:2]
        row = pixels.reshape(h, -1).view(np.uint8)
        if pad:
            row = np.hstack([row, np.zeros((h, pad), np.uint8)])
        return self.Image(header=self.header(ns, "camera"), height=h, width=w, encoding=encoding, is_bigendian=0,
                          step=row.shape[1], data=np.ascontiguousarray(row).reshape(-1))

    def compressed(self, ns, fmt: str, data: bytes):
        return self.CompressedImage(header=self.header(ns, "camera"), format=fmt,
                                    data=np.frombuffer(data, np.uint8))

    def joints(self, ns, names, pos, vel=(), eff=()):
        return self.JointState(header=self.header(ns), name=list(names), position=np.asarray(pos, np.float64),
                               velocity=np.asarray(vel, np.float64), effort=np.asarray(eff, np.float64))

    def vector3(self, x, y, z):
        return self.Vector3(x=float(x), y=float(y), z=float(z))

    def quaternion(self, xyzw):
        return self.Quaternion(**dict(zip("xyzw", map(float, xyzw))))

    def wrench(self, ns, f, tq):
        return self.WrenchStamped(header=self.header(ns, "ft"), wrench=self.Wrench(
            force=self.vector3(*f), torque=self.vector3(*tq)))

    def pose(self, ns, xyz, quat):
        return self.PoseStamped(header=self.header(ns, "world"), pose=self.Pose(
            position=self.Point(**dict(zip("xyz", map(float, xyz)))), orientation=self.quaternion(quat)))

    def tf(self, ns, edges):
        """edges: [(parent, child, xyz, quat xyzw)]"""
        out = []
        for parent, child, xyz, quat in edges:
            out.append(self.TransformStamped(header=self.header(ns, parent), child_frame_id=child,
                                             transform=self.Transform(translation=self.vector3(*xyz),
                                                                      rotation=self.quaternion(quat))))
        return self.TFMessage(transforms=out)

    def audio(self, pcm: np.ndarray):
        return self.AudioData(data=np.frombuffer(np.ascontiguousarray(pcm, "<i2").tobytes(), np.uint8))

    def audio_stamped(self, ns, pcm: np.ndarray):
        return self.AudioDataStamped(header=self.header(ns, "mic"), audio=self.audio(pcm))

    def audio_info(self, rate, channels=1, fmt="S16LE", coding="wave"):
        return self.AudioInfo(channels=channels, sample_rate=rate, sample_format=fmt, bitrate=0,
                              coding_format=coding)

    def empty(self):
        return self.Empty()


def rgb_frame(i: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    return np.stack([(xx * 8 + i * 5) % 256, (yy * 10) % 256, np.full_like(xx, 40 * i % 256)], -1).astype(np.uint8)


def depth_frame(i: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    d = (500 + 20 * xx + 7 * yy + 3 * i).astype(np.uint16)
    d[0, 0] = 0   # no reading
    return d


def compressed_depth(mm: np.ndarray, source: str) -> bytes:
    """A compressed_depth_image_transport frame: the 12-byte header, then a 16-bit PNG (inverse depth for 32FC1,
    quantised with the transport's defaults: depth_quantization 100, depth_max 10 m)."""
    a = 100.0 * (100.0 + 1.0)
    b = 1.0 - a / 10.0
    if source == "16UC1":
        q = mm
    else:
        m = mm.astype(np.float64) / 1000
        q = np.where(m > 0, np.rint(a / np.where(m > 0, m, 1) + b), 0).astype(np.uint16)
    ok, png = cv2.imencode(".png", q)
    assert ok
    return struct.pack("<iff", 0, a, b) + png.tobytes()


def yaw_quat(a: float):
    return (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))


@dataclass
class Truth:
    """What a scene wrote, to compare an import against."""
    rgb: list = field(default_factory=list)
    depth: list = field(default_factory=list)
    jpeg: list = field(default_factory=list)
    joint_t: list = field(default_factory=list)      # header stamps
    joints: list = field(default_factory=list)
    command_t: list = field(default_factory=list)    # receive times (the command has no stamp)
    commands: list = field(default_factory=list)
    yaw: list = field(default_factory=list)
    pcm: list = field(default_factory=list)
    audio_t: list = field(default_factory=list)      # receive times of the chunks


JOINT_NAMES = ("shoulder", "elbow", "gripper_joint")


def scene(storage: str, seconds: float = 1.0, gaps=(), starts=()) -> tuple[dict, Truth]:
    """A take with every converted type: cameras at 10 Hz, joints and TF at 20 Hz, commands at 10 Hz, audio in
    0.1 s chunks. `gaps`: (from_s, to_s) spans with no commands; `starts`: times of /episode_start messages."""
    m, truth = Msgs(storage), Truth()
    topics: dict[str, tuple[str, list]] = {}

    def add(topic, msgtype, t, msg):
        topics.setdefault(topic, (msgtype, []))[1].append((t, msg))

    def quiet(s):
        return any(a <= s < b for a, b in gaps)

    n_cam = int(seconds * 10)
    for i in range(n_cam):
        t = T0 + i * 100_000_000 + 1_000_000
        stamp = t - HEADER_LAG_NS
        rgb, mm = rgb_frame(i), depth_frame(i)
        truth.rgb.append(rgb)
        truth.depth.append(mm)
        add("/camera/color/image_raw", "sensor_msgs/msg/Image", t, m.image(stamp, "rgb8", rgb))
        add("/camera/bgr", "sensor_msgs/msg/Image", t, m.image(stamp, "bgr8", rgb[..., ::-1].copy(), pad=4))
        add("/camera/depth/image_raw", "sensor_msgs/msg/Image", t, m.image(stamp, "16UC1", mm))
        add("/camera/depth32", "sensor_msgs/msg/Image", t, m.image(stamp, "32FC1", (mm / 1000).astype(np.float32)))
        jpeg = cv2.imencode(".jpg", rgb[..., ::-1])[1].tobytes()
        truth.jpeg.append(jpeg)
        add("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage", t,
            m.compressed(stamp, "rgb8; jpeg compressed bgr8", jpeg))
        add("/camera/depth/image_raw/compressedDepth", "sensor_msgs/msg/CompressedImage", t,
            m.compressed(stamp, "16UC1; compressedDepth png", compressed_depth(mm, "16UC1")))
        add("/camera/depth32/compressedDepth", "sensor_msgs/msg/CompressedImage", t,
            m.compressed(stamp, "32FC1; compressedDepth png", compressed_depth(mm, "32FC1")))
    for i in range(int(seconds * 20)):
        t = T0 + i * 50_000_000 + 2_000_000
        s = i * 0.05
        pos = [math.sin(s), math.cos(s), 0.01 * i]
        truth.joint_t.append(t - HEADER_LAG_NS)
        truth.joints.append(pos)
        add("/joint_states", "sensor_msgs/msg/JointState", t,
            m.joints(t - HEADER_LAG_NS, JOINT_NAMES, pos, [0.1 * i] * 3, [1.0, 2.0, 3.0]))
        add("/ft_sensor", "geometry_msgs/msg/WrenchStamped", t, m.wrench(t - HEADER_LAG_NS, (i, 0, -1), (0, 0.5, 0)))
        yaw = 0.1 * i
        truth.yaw.append(yaw)
        add("/tf", "tf2_msgs/msg/TFMessage", t, m.tf(t - HEADER_LAG_NS, [
            ("base_link", "link1", (0.1, 0, 0), yaw_quat(yaw)), ("link1", "tool0", (0.2, 0, 0), yaw_quat(0))]))
        if i % 2 == 0:
            add("/ee_pose", "geometry_msgs/msg/PoseStamped", t, m.pose(t - HEADER_LAG_NS, (s, 0, 0.3), yaw_quat(yaw)))
        if i % 2 == 0 and not quiet(s):
            cmd = [p + 0.05 for p in pos]
            truth.command_t.append(t + 500_000)
            truth.commands.append(cmd)
            add("/arm/joint_command", "sensor_msgs/msg/JointState", t + 500_000, m.joints(None, JOINT_NAMES, cmd))
    add("/tf_static", "tf2_msgs/msg/TFMessage", T0, m.tf(T0, [("world", "base_link", (0, 0, 0.5), yaw_quat(0))]))
    add("/audio/audio_info", "audio_common_msgs/msg/AudioInfo", T0, m.audio_info(AUDIO_RATE))
    add("/audio/audio_info", "audio_common_msgs/msg/AudioInfo", T0 + 10**9 // 2, m.audio_info(AUDIO_RATE))
    rng = np.random.default_rng(0)
    for i in range(int(seconds * AUDIO_RATE / AUDIO_CHUNK)):
        t = T0 + (i + 1) * AUDIO_CHUNK * 10**9 // AUDIO_RATE
        pcm = rng.integers(-3000, 3000, AUDIO_CHUNK).astype(np.int16)
        truth.pcm.append(pcm)
        truth.audio_t.append(t)
        add("/audio/audio", "audio_common_msgs/msg/AudioData", t, m.audio(pcm))
        stereo = np.repeat(pcm, 2)          # both channels alike: the mono mix is the same samples
        add("/mic/audio_stamped", "audio_common_msgs/msg/AudioDataStamped", t, m.audio_stamped(t - HEADER_LAG_NS,
                                                                                             stereo))
    add("/mic/audio_info", "audio_common_msgs/msg/AudioInfo", T0, m.audio_info(AUDIO_RATE, channels=2))
    for s in starts:
        add("/episode_start", "std_msgs/msg/Empty", T0 + int(s * 1e9), m.empty())
    return topics, truth
