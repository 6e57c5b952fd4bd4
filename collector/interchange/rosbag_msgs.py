"""ROS bags as msbot reads them: opening a bag (ROS 1 `.bag`, a ROS 2 bag folder with sqlite3 or MCAP storage, a
bare `.mcap` file) through `rosbags`, which needs no ROS install, and turning its messages into what an episode
stores.

Message types come from the definitions the bag carries (every ROS 1 bag; ROS 2 bags that store them, so types no
built-in store knows, such as audio_common_msgs, read too); a type the bag does not define falls back to the
newest ROS 2 distribution's standard definitions. Conversions, by type:
  sensor_msgs/Image             rgb8 bgr8 rgba8 bgra8 mono8 -> RGB uint8; 16UC1 (mm) and 32FC1 (m) -> depth in mm
  sensor_msgs/CompressedImage   JPEG and PNG kept as they are (recognised by their bytes, whatever `format` says);
                                compressedDepth (its 12-byte header, then PNG of 16UC1 mm or of quantised inverse
                                depth for 32FC1) -> depth in mm
  JointState, Wrench, Twist, Pose (and their Stamped forms), Float32/64(MultiArray) -> vectors with element names
  PoseStamped, or a frame pair of /tf and /tf_static composed through the tree -> a full pose (quaternion kept)
  audio_common_msgs/AudioData(Stamped) with AudioInfo -> 16-bit mono PCM
Every error names the bag, the topic and what is wrong, in one line.
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import UserError

COMMAND_WORDS = ("command", "cmd", "target", "goal", "desired", "setpoint", "reference", "action")
IMAGE_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")
JOINT_FIELDS = ("position", "velocity", "effort")
JOINT_UNITS = {"position": "rad", "velocity": "rad/s", "effort": "Nm"}   # REP 103 (a prismatic joint: m, m/s, N)
JPEG_MAGIC, PNG_MAGIC = b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n"
AUDIO_FORMATS = ("S16LE", "S16BE", "S32LE", "F32LE", "U8", "S8")

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
JOINTS = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF = "tf2_msgs/msg/TFMessage"
AUDIO = "audio_common_msgs/msg/AudioData"
AUDIO_STAMPED = "audio_common_msgs/msg/AudioDataStamped"
AUDIO_INFO = "audio_common_msgs/msg/AudioInfo"
TF_TOPICS = ("/tf", "/tf_static")


# ---------------------------------------------------------------- vectors

def _xyz(v) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _pose7(p) -> list[float]:
    return _xyz(p.position) + [float(p.orientation.x), float(p.orientation.y), float(p.orientation.z),
                               float(p.orientation.w)]


_AXES = ("x", "y", "z")
POSE_NAMES = ("x", "y", "z", "qx", "qy", "qz", "qw")
POSE_UNITS = ("m",) * 3 + ("unitless",) * 4
# msgtype -> (element names, units, values of a message); JointState and the arrays name their elements per message
FIXED_VECTORS = {
    "geometry_msgs/msg/Wrench": ([f"force_{a}" for a in _AXES] + [f"torque_{a}" for a in _AXES],
                                 ["N"] * 3 + ["Nm"] * 3, lambda m: _xyz(m.force) + _xyz(m.torque)),
    "geometry_msgs/msg/Twist": ([f"linear_{a}" for a in _AXES] + [f"angular_{a}" for a in _AXES],
                                ["m/s"] * 3 + ["rad/s"] * 3, lambda m: _xyz(m.linear) + _xyz(m.angular)),
    "geometry_msgs/msg/Pose": (list(POSE_NAMES), list(POSE_UNITS), _pose7),
    "std_msgs/msg/Float64": (["value"], ["unknown"], lambda m: [float(m.data)]),
    "std_msgs/msg/Float32": (["value"], ["unknown"], lambda m: [float(m.data)]),
}
STAMPED = {"geometry_msgs/msg/WrenchStamped": ("geometry_msgs/msg/Wrench", "wrench"),
           "geometry_msgs/msg/TwistStamped": ("geometry_msgs/msg/Twist", "twist"),
           "geometry_msgs/msg/PoseStamped": ("geometry_msgs/msg/Pose", "pose")}
ARRAYS = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
VECTOR_TYPES = (JOINTS, *FIXED_VECTORS, *STAMPED, *ARRAYS)
VECTOR_MODES_OF = {"geometry_msgs/msg/Twist": "velocity", "geometry_msgs/msg/TwistStamped": "velocity",
                   "geometry_msgs/msg/Wrench": "effort", "geometry_msgs/msg/WrenchStamped": "effort"}


class VectorSource:
    """One vector per message of a topic: a JointState's positions (or velocities, efforts) by joint name, a
    wrench's six components, an array's elements. `names` picks and orders the elements (default: the first
    message's); a message that lacks one of them gives None (a JointState topic that alternates joint groups)."""

    def __init__(self, msgtype: str, first, fld: str | None = None, names=None, where: str = ""):
        self.msgtype, self.field = msgtype, fld
        base = STAMPED.get(msgtype, (msgtype, None))[0]
        if msgtype == JOINTS:
            self.field = fld or "position"
            have = [str(n) for n in first.name]
            if len(getattr(first, self.field)) != len(have):
                raise UserError(f"{where}: its JointState messages carry no {self.field} values "
                                f"({len(getattr(first, self.field))} for {len(have)} joints)")
            self.all_names = have
            self.units = [JOINT_UNITS[self.field]] * len(have)
        elif msgtype in ARRAYS:
            labels = [d.label for d in first.layout.dim] if len(first.layout.dim) == 1 else []
            n = len(first.data)
            self.all_names = [str(x) for x in labels] if len(labels) == n and all(labels) and \
                len(set(labels)) == n else [f"data_{i}" for i in range(n)]
            self.units = ["unknown"] * n
        else:
            names0, units, self._values = FIXED_VECTORS[base]
            self.all_names, self.units = list(names0), list(units)
        self._stamped = STAMPED.get(msgtype, (None, None))[1]
        self.names = list(names) if names else list(self.all_names)
        missing = [n for n in self.names if n not in self.all_names]
        if missing:
            raise UserError(f"{where}: no element {missing[0]!r} in its first message "
                            f"(has {', '.join(self.all_names)})")
        self.units = [self.units[self.all_names.index(n)] for n in self.names]
        self._index_of: dict[tuple, list[int] | None] = {}

    @property
    def mode(self) -> str:
        if self.msgtype == JOINTS:
            return {"velocity": "velocity", "effort": "effort"}.get(self.field, "position")
        return VECTOR_MODES_OF.get(self.msgtype, "position")

    def values(self, msg) -> np.ndarray | None:
        if self.msgtype == JOINTS:
            key = tuple(msg.name)
            idx = self._index_of.get(key, ...)
            if idx is ...:
                where = {str(n): i for i, n in enumerate(key)}
                idx = self._index_of[key] = [where[n] for n in self.names] if all(n in where for n in self.names) \
                    else None
            data = getattr(msg, self.field)
            if idx is None or len(data) != len(key):
                return None
            return np.asarray(data, np.float64)[idx]
        if self.msgtype in ARRAYS:
            data = np.asarray(msg.data, np.float64)
            if len(data) != len(self.all_names):
                return None
            return data[[self.all_names.index(n) for n in self.names]]
        inner = getattr(msg, self._stamped) if self._stamped else msg
        row = FIXED_VECTORS[STAMPED.get(self.msgtype, (self.msgtype, None))[0]][2](inner)
        return np.asarray([row[self.all_names.index(n)] for n in self.names], np.float64)


def pose_of(msg) -> tuple[list[float], list[float]]:
    """(position xyz, orientation xyzw) of a PoseStamped."""
    v = _pose7(msg.pose)
    return v[:3], v[3:]


# ---------------------------------------------------------------- images

def image_array(msg, where: str) -> tuple[str, np.ndarray]:
    """A sensor_msgs/Image as ("image", RGB uint8 HxWx3) or ("depth", millimetres uint16 HxW)."""
    enc, h, w, step = str(msg.encoding), int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    if enc in IMAGE_ENCODINGS:
        channels = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}[enc]
        if step < w * channels or data.size < h * step:
            raise UserError(f"{where}: a {w}x{h} {enc} image with step {step} holds {data.size} bytes")
        px = data[:h * step].reshape(h, step)[:, :w * channels].reshape(h, w, channels)
        if enc == "mono8":
            return "image", np.repeat(px, 3, axis=2)
        if enc.startswith("bgr"):
            px = px[..., 2::-1]
        return "image", np.ascontiguousarray(px[..., :3])
    if enc in DEPTH_ENCODINGS:
        size = 2 if enc == "16UC1" else 4
        if step < w * size or data.size < h * step:
            raise UserError(f"{where}: a {w}x{h} {enc} image with step {step} holds {data.size} bytes")
        dtype = np.dtype("u2" if size == 2 else "f4").newbyteorder(">" if msg.is_bigendian else "<")
        rows = data[:h * step].reshape(h, step)[:, :w * size]
        values = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
        return "depth", values.astype(np.uint16) if size == 2 else metres_to_mm(values)
    raise UserError(f"{where}: image encoding {enc!r} is not one msbot converts "
                    f"({', '.join(IMAGE_ENCODINGS + DEPTH_ENCODINGS)})")


def metres_to_mm(m: np.ndarray) -> np.ndarray:
    """Depth in metres (float) as uint16 millimetres; NaN, infinite and non-positive readings (no return) are 0."""
    m = np.asarray(m, np.float64)
    mm = np.where(np.isfinite(m) & (m > 0), np.rint(m * 1000), 0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def compressed_format(data: bytes, fmt: str) -> str | None:
    """What a CompressedImage holds: "jpeg", "png", "depth" (compressedDepth) or None (something else)."""
    if "compresseddepth" in fmt.lower():
        return "depth"
    if data[:3] == JPEG_MAGIC:
        return "jpeg"
    if data[:8] == PNG_MAGIC:
        return "png"
    return None


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of a JPEG or PNG, decoded once; None when it does not decode."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return None if img is None else (img.shape[1], img.shape[0])


COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")   # format (0: inverse depth), depthQuantA, depthQuantB


def compressed_depth_mm(data: bytes, fmt: str, where: str) -> np.ndarray:
    """compressed_depth_image_transport's frames as millimetres: a 12-byte header (format, two quantisation
    parameters), then a 16-bit PNG: raw millimetres for 16UC1, quantised inverse depth q for 32FC1, with
    depth = A / (q - B) in metres and q = 0 meaning no reading."""
    source = fmt.split(";")[0].strip()
    if "rvl" in fmt.lower():
        raise UserError(f"{where}: compressedDepth in RVL ({fmt!r}) is not decoded; record with png")
    if source not in DEPTH_ENCODINGS:
        raise UserError(f"{where}: compressedDepth of {source!r} images; msbot reads 16UC1 and 32FC1")
    data = bytes(data)
    if len(data) <= COMPRESSED_DEPTH_HEADER.size or data[12:20] != PNG_MAGIC:
        raise UserError(f"{where}: a compressedDepth frame is its 12-byte header then PNG; this one is not")
    _, a, b = COMPRESSED_DEPTH_HEADER.unpack_from(data)
    q = cv2.imdecode(np.frombuffer(data, np.uint8, offset=12), cv2.IMREAD_UNCHANGED)
    if q is None or q.dtype != np.uint16 or q.ndim != 2:
        raise UserError(f"{where}: a compressedDepth frame's PNG is not a 16-bit single-channel image")
    if source == "16UC1":
        return q
    with np.errstate(divide="ignore", invalid="ignore"):
        metres = np.where(q > 0, a / (q.astype(np.float64) - b), 0.0)
    return metres_to_mm(metres)


# ---------------------------------------------------------------- audio

@dataclass(frozen=True)
class AudioFormat:
    """How an AudioData topic's bytes are laid out (AudioInfo's sample_rate, channels, sample_format)."""
    sample_rate: int
    channels: int = 1
    sample_format: str = "S16LE"

    def pcm(self, data) -> np.ndarray:
        """16-bit mono PCM (channels averaged) of one message's bytes."""
        raw = np.asarray(data, np.uint8).tobytes()
        f = self.sample_format
        if f == "S16LE":
            x = np.frombuffer(raw[:len(raw) // 2 * 2], "<i2").astype(np.float64)
        elif f == "S16BE":
            x = np.frombuffer(raw[:len(raw) // 2 * 2], ">i2").astype(np.float64)
        elif f == "S32LE":
            x = np.frombuffer(raw[:len(raw) // 4 * 4], "<i4") / 65536.0
        elif f == "F32LE":
            x = np.frombuffer(raw[:len(raw) // 4 * 4], "<f4") * 32767.0
        elif f == "U8":
            x = (np.frombuffer(raw, np.uint8).astype(np.float64) - 128) * 256
        else:   # S8
            x = np.frombuffer(raw, np.int8).astype(np.float64) * 256
        frames = len(x) // self.channels
        x = x[:frames * self.channels].reshape(frames, self.channels).mean(axis=1)
        return np.clip(np.rint(x), -32768, 32767).astype(np.int16)


def audio_format_of_info(info, where: str) -> AudioFormat:
    coding = str(getattr(info, "coding_format", "") or "wave").lower()
    if coding not in ("wave", "wav", "pcm", "raw"):
        raise UserError(f"{where}: audio coded as {coding!r} is not decoded; msbot reads wave (PCM) audio")
    fmt = str(getattr(info, "sample_format", "") or "S16LE").upper()
    if fmt not in AUDIO_FORMATS:
        raise UserError(f"{where}: sample format {fmt!r} is not one of {', '.join(AUDIO_FORMATS)}")
    if int(info.sample_rate) <= 0 or int(info.channels) <= 0:
        raise UserError(f"{where}: AudioInfo gives {info.sample_rate} Hz and {info.channels} channels")
    return AudioFormat(int(info.sample_rate), int(info.channels), fmt)


def audio_bytes(msg):
    """The samples of an AudioData or AudioDataStamped message."""
    inner = getattr(msg, "audio", None)
    return inner.data if inner is not None else msg.data


# ---------------------------------------------------------------- the TF tree

class TfTree:
    """The transforms of /tf and /tf_static, newest per child frame; `lookup(parent, child)` composes the chain
    between two frames through their common ancestor (the pose of `child` in `parent`)."""

    def __init__(self):
        self.edges: dict[str, tuple[str, np.ndarray, "object"]] = {}   # child -> (parent, translation, Rotation)

    @staticmethod
    def frame(name: str) -> str:
        return str(name).lstrip("/")   # tf1 wrote "/base_link"

    def update(self, msg) -> set[str]:
        """Add a TFMessage's transforms; returns the child frames updated."""
        from scipy.spatial.transform import Rotation
        changed = set()
        for t in msg.transforms:
            child, parent = self.frame(t.child_frame_id), self.frame(t.header.frame_id)
            q = t.transform.rotation
            quat = np.array([q.x, q.y, q.z, q.w], np.float64)
            if not np.any(quat):
                quat = np.array([0.0, 0.0, 0.0, 1.0])
            self.edges[child] = (parent, np.array(_xyz(t.transform.translation)), Rotation.from_quat(quat))
            changed.add(child)
        return changed

    def frames(self) -> set[str]:
        return set(self.edges) | {p for p, _, _ in self.edges.values()}

    def _up(self, frame: str) -> list[str]:
        out = [frame]
        while out[-1] in self.edges and len(out) <= len(self.edges):
            out.append(self.edges[out[-1]][0])
        return out

    def _paths(self, parent: str, child: str) -> tuple[list[str], list[str]] | None:
        """The frames from each of the two up to their common ancestor (inclusive), or None (not connected)."""
        up_p, up_c = self._up(parent), self._up(child)
        common = next((f for f in up_c if f in up_p), None)
        if common is None:
            return None
        return up_p[:up_p.index(common) + 1], up_c[:up_c.index(common) + 1]

    def between(self, parent: str, child: str) -> set[str]:
        """The child frames whose transforms a lookup of this pair composes (empty: not connected)."""
        paths = self._paths(parent, child)
        return set() if paths is None else set(paths[0][:-1]) | set(paths[1][:-1])

    def _from(self, root_path: list[str]):
        """The pose of path[0] in the frame at the end of the path (frames going up)."""
        from scipy.spatial.transform import Rotation
        t, r = np.zeros(3), Rotation.identity()
        for f in root_path[:-1]:
            _, tf, rf = self.edges[f]
            t, r = rf.apply(t) + tf, rf * r
        return t, r

    def lookup(self, parent: str, child: str) -> tuple[list[float], list[float]] | None:
        paths = self._paths(parent, child)
        if paths is None:
            return None
        tp, rp = self._from(paths[0])   # the parent in the common ancestor
        tc, rc = self._from(paths[1])   # the child in it
        inv = rp.inv()
        t, r = inv.apply(tc - tp), inv * rc
        return [float(x) for x in t], [float(x) for x in r.as_quat()]


# ---------------------------------------------------------------- the bag

@dataclass
class Topic:
    name: str
    msgtype: str
    count: int
    connections: list = field(repr=False, default_factory=list)


def header_stamp(msg) -> int | None:
    """The message's header stamp in ns, None without a header or with a zero stamp (not set by its driver)."""
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns or None


def frame_id(msg, default: str) -> str:
    header = getattr(msg, "header", None)
    return str(getattr(header, "frame_id", "") or default)


def _bag_path(path: Path) -> Path:
    """The path rosbags opens: a .bag file, a ROS 2 bag folder (a .db3 or .mcap inside one names its folder) or a
    bare .mcap file; anything else is one line."""
    if not path.exists():
        raise UserError(f"{path}: no such file or folder")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return path
        raise UserError(f"{path}: not a ROS 2 bag (no metadata.yaml in the folder)")
    if path.suffix == ".db3" or (path.suffix == ".mcap" and (path.parent / "metadata.yaml").is_file()):
        if (path.parent / "metadata.yaml").is_file():
            return path.parent
        raise UserError(f"{path}: a .db3 file reads with its bag folder's metadata.yaml, which is missing")
    if path.suffix in (".bag", ".mcap"):
        return path
    raise UserError(f"{path}: not a ROS bag (a ROS 1 .bag file, a ROS 2 bag folder or a .mcap file)")


class Bag:
    """One bag: its topics, their first messages, and its messages in receive-time order (deserialised). Open
    while in use; `close()` lets it go (an import of many bags plans them all, then reads one at a time), and
    any read opens it again."""

    def __init__(self, path: str | Path):
        self.given = Path(path)
        self.path = _bag_path(self.given)
        self.name = re.sub(r"[^A-Za-z0-9_.-]+", "_", self.path.stem if self.path.is_file() else self.path.name)
        self._reader = None
        self._first: dict[str, object] = {}
        self._times: dict[str, np.ndarray] = {}
        self.reader   # opened now: a bag that does not read is refused before anything else

    @property
    def reader(self):
        if self._reader is None:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
            default = get_typestore(Stores.LATEST)
            try:
                reader = AnyReader([self.path], default_typestore=default)
                reader.open()
            except Exception as e:   # rosbags' reader errors, and what a damaged file makes its parsers raise
                raise UserError(f"{self.given}: not a readable ROS bag ({type(e).__name__}: {_why(e)})") from None
            _add_standard_types(reader.typestore, default, {c.msgtype for c in reader.connections})
            topics: dict[str, Topic] = {}
            for c in reader.connections:
                t = topics.setdefault(c.topic, Topic(c.topic, c.msgtype, 0))
                t.count += c.msgcount
                t.connections.append(c)
            self.topics = dict(sorted(topics.items()))
            self._reader = reader
        return self._reader

    def close(self):
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def start_ns(self) -> int:
        return self.reader.start_time

    @property
    def end_ns(self) -> int:
        return self.reader.end_time

    def receive_times(self, topics) -> dict[str, np.ndarray]:
        """Every message's receive time per topic, read in one pass over the topics not read before (the
        messages are not deserialised)."""
        todo = [t for t in topics if t not in self._times]
        if todo:
            got: dict[str, list[int]] = {t: [] for t in todo}
            reader = self.reader
            conns = [c for t in todo for c in self.topics[t].connections]
            try:
                for c, t, _ in reader.messages(connections=conns):
                    got[c.topic].append(t)
            except Exception as e:
                raise UserError(f"{self.given}: unreadable ({type(e).__name__}: {_why(e)})") from None
            self._times.update({t: np.array(v, np.int64) for t, v in got.items()})
        return {t: self._times[t] for t in topics}

    def rate_hz(self, topic: str) -> float:
        """A topic's typical rate: one over the median interval between its messages (0 for fewer than two)."""
        d = np.diff(self.receive_times([topic])[topic])
        d = d[d > 0]
        return 1e9 / float(np.median(d)) if len(d) else 0.0

    def decodable(self, topic: str) -> bool:
        return self.topics[topic].msgtype in self.reader.typestore.fielddefs

    def first(self, topic: str):
        """The topic's first message, deserialised (None for a topic without messages)."""
        return self._first_of(topic)[1]

    def first_receive_ns(self, topic: str) -> int | None:
        return self._first_of(topic)[0]

    def _first_of(self, topic: str):
        if topic not in self._first:
            self._first[topic] = next(((t, m) for _, t, m in self.messages([topic])), (None, None))
        return self._first[topic]

    def messages(self, topics, start: int | None = None, stop: int | None = None):
        """(topic, receive time ns, message) of the topics' messages with start <= receive time < stop."""
        reader = self.reader
        conns = [c for t in topics for c in self.topics[t].connections]
        if not conns:
            return
        it = reader.messages(connections=conns, start=start, stop=stop)
        while True:
            try:
                c, t, raw = next(it)
            except StopIteration:
                return
            except Exception as e:   # a damaged chunk or record
                raise UserError(f"{self.given}: unreadable ({type(e).__name__}: {_why(e)})") from None
            try:
                msg = reader.deserialize(raw, c.msgtype)
            except Exception as e:
                raise UserError(f"{self.given}: {c.topic}: a {c.msgtype} message at {t} ns does not "
                                f"deserialise ({type(e).__name__}: {_why(e)})") from None
            yield c.topic, t, msg


def _add_standard_types(store, default, wanted: set[str]):
    """The standard definitions of the types a bag uses but does not define (and of the types they hold)."""
    from rosbags.typesys.base import Nodetype
    todo, add = [t for t in wanted if t not in store.fielddefs and t in default.fielddefs], {}
    while todo:
        name = todo.pop()
        if name in add or name in store.fielddefs or name not in default.fielddefs:
            continue
        add[name] = default.fielddefs[name]
        for _, (kind, detail) in add[name][1]:
            if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
                kind, detail = detail[0]
            if kind == Nodetype.NAME:
                todo.append(detail)
    if add:
        store.register(add)


def _why(e: Exception) -> str:
    return (str(e).splitlines() or [""])[0][:200]
