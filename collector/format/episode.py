"""The episode format: one MCAP file per episode, in Foxglove's protobuf schemas.

Streams (topic "/<name>"; the image and depth encodings are chosen per stream, see collector.format.codecs):
  image  foxglove.CompressedVideo (h264;      rgb, tactile, any other camera (an imported one by its name)
         h265, av1, vp9 as imported)
         or foxglove.CompressedImage (jpeg, png)
  depth  msbot.CompressedDepth (delta-zstd)   depth, millimetres
         or foxglove.RawImage 16UC1
  audio  foxglove.RawAudio pcm-s16 chunks     audio
  pose   foxglove.PoseInFrame                 pose (x, y, z in metres; a quaternion: phi about z as MS-Bot's arm
                                              turns, or any rotation, as imported from ROS)
  vector JSON {"values": [...]} (msbot.Vector) state, and any vector sensor (a wrench); the channel's metadata
                                              names the elements ("msbot.names", "msbot.units", JSON lists)
  json   JSON with a named JSON schema        action, truth, stage
  log    foxglove.Log                         log (sensor stalls, errors)
A control step is one /action message: a named action of the spec ({"action": id, "name", "key", "move"}), a
continuous action vector ({"values": [...]}, the spec's [action]), or both.
Every message's log_time is its capture time on the recorder's one monotonic clock (collector.record.clock); the
sensor's own stamp is publish_time and the message's `timestamp`. Metadata record "msbot.episode" (episode_meta)
describes the episode (task, parameters, operator, robot, sensors, software version, the task spec's text);
"msbot.recording" is written when the recording ends (status, steps, dropped frames, stalled sensors). The writer writes "<name>.mcap.partial" and renames
it when the file is complete, so a finished name always means a complete, indexed file.
"""
from __future__ import annotations

import bisect
import dataclasses
import functools
import io
import json
import math
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import mcap.writer
import numpy as np
import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import DecodeError
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawAudio_pb2 import RawAudio
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from ..errors import EpisodeError, UserError
from ..version import __version__
from .codecs import (CODEC_OF_SCHEMA, CODECS, LEGACY, VIDEO, Encoding, StoredLook, StreamEncoder, delta_value,
                     is_keyframe)

try:
    import fcntl
except ImportError:   # Windows: no advisory locks; a second collector must not share a dataset there
    fcntl = None


class _Zstd1:
    """The mcap writer compresses chunks with zstandard.compress at level 3, which on depth costs three times what
    level 1 does for a ratio within a few percent; recording must keep up with the sensors, so use level 1. Each
    frame carries zstd's own checksum of its content (XXH64), which zstd checks as it decompresses: several times
    cheaper than the chunk's CRC-32, which readers then need not compute (the CRC is still written, for others)."""
    @staticmethod
    def compress(data: bytes) -> bytes:
        flag, c = getattr(_LOCAL, "zstd_c", (None, None))
        if c is None or flag != ZSTD_CHECKSUM:
            c = zstandard.ZstdCompressor(level=1, write_checksum=ZSTD_CHECKSUM)
            _LOCAL.zstd_c = (ZSTD_CHECKSUM, c)
        return c.compress(data)


mcap.writer.zstandard = _Zstd1
_LOCAL = threading.local()   # zstandard (de)compressor objects are not thread-safe: one per thread


def _decompress(data: bytes, size: int) -> bytes:
    d = getattr(_LOCAL, "zstd", None)
    if d is None:
        d = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return d.decompress(data, max_output_size=size)


class DamagedChunk(EpisodeError):
    """A chunk whose records do not match its CRC."""


FORMAT_VERSION = "2"         # 2: per-stream encodings (collector.format.codecs); 1: JPEG images, raw depth
MAGIC = b"\x89MCAP0\r\n"
PARTIAL = ".partial"
CHECK_CRC = True             # every chunk read is checked (bench/episode_io.py turns it off to measure its cost)
ZSTD_CHECKSUM = True         # new chunks carry zstd content checksums (off: files as older versions wrote them)
PARALLEL_BYTES = 4 << 20     # a read decompresses its chunks in threads when they hold more than this
FLUSH_EVERY_NS = 500_000_000  # end a chunk at least twice a second: a crash loses at most ~0.5 s

PROTO = {"image": CompressedImage, "depth": RawImage, "audio": RawAudio, "pose": PoseInFrame, "log": Log}
KIND_OF_SCHEMA = {**{cls.DESCRIPTOR.full_name: kind for kind, cls in PROTO.items()},
                  **{cls.DESCRIPTOR.full_name: kind for kind, cls, _ in CODECS.values()}}
# Named JSON schemas so that Foxglove shows the JSON channels' fields.
JSON_SCHEMAS = {
    "action": ("msbot.Action", {"type": "object", "properties": {
        "step": {"type": "integer"}, "action": {"type": "integer"}, "name": {"type": "string"},
        "key": {"type": ["string", "null"]}, "move": {"type": "array", "items": {"type": "number"}},
        "values": {"type": "array", "items": {"type": "number"}}}}),
    "truth": ("msbot.Truth", {"type": "object", "properties": {
        "step": {"type": "integer"}, "stage": {"type": "integer"}, "events": {"type": "array"},
        "state": {"type": "object"}}}),
    "stage": ("msbot.Stage", {"type": "object", "properties": {
        "step": {"type": "integer"}, "stage": {"type": "integer"}, "name": {"type": "string"},
        "source": {"type": "string"}, "revision": {"type": ["integer", "null"]}}}),
}
VECTOR_SCHEMA = ("msbot.Vector", {"type": "object", "properties": {
    "values": {"type": "array", "items": {"type": "number"}}}})
DEFAULT_KINDS = {"rgb": "image", "tactile": "image", "depth": "depth", "audio": "audio", "pose": "pose",
                 "action": "json", "truth": "json", "stage": "json", "log": "log", "state": "vector"}
JSON_KINDS = ("json", "vector")


def _stamp(msg, ns: int):
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(ns), 1_000_000_000)


# ---------------------------------------------------------------- encoding (runs in sensor threads: cv2 and zstd
# release the GIL, so encoding in parallel with the writer is real parallelism)

IMAGE_QUALITY = 90   # JPEG quality of every recorded image stream


# The encodings before 0.2, one frame at a time, for writers without per-stream encoders (test and import helpers);
# the messages are built by collector.format.codecs, like every recorded frame.
def encode_image(rgb: np.ndarray, stamp_ns: int, frame_id: str = "camera", quality: int = IMAGE_QUALITY) -> bytes:
    return StreamEncoder(Encoding("jpeg", (("quality", int(quality)),)), 0).encode(rgb, stamp_ns, frame_id)


def encode_depth(depth_mm: np.ndarray, stamp_ns: int, frame_id: str = "camera") -> bytes:
    return StreamEncoder(Encoding("raw"), 0).encode(depth_mm, stamp_ns, frame_id)


def as_stored(kind: str, frame: np.ndarray) -> np.ndarray:
    """A live frame as it reads back from a JPEG/raw recording (the encodings before 0.2): images pass through JPEG at
    the recording quality; depth and the rest are stored losslessly. codecs.StoredLook does this for any encoding."""
    return StoredLook(Encoding("jpeg", (("quality", IMAGE_QUALITY),)))(frame) if kind == "image" else frame


def encode_audio(pcm: np.ndarray, stamp_ns: int, sample_rate: int) -> bytes:
    msg = RawAudio(data=np.ascontiguousarray(pcm, dtype="<i2").tobytes(), format="pcm-s16",
                   sample_rate=int(sample_rate), number_of_channels=1)
    _stamp(msg, stamp_ns)
    return msg.SerializeToString()


def encode_pose(xyzphi, stamp_ns: int, frame_id: str = "world") -> bytes:
    """A gripper pose as MS-Bot's arm moves: a position and a rotation phi about z."""
    x, y, z, phi = (float(v) for v in xyzphi)
    return encode_pose_full((x, y, z), (0.0, 0.0, math.sin(phi / 2), math.cos(phi / 2)), stamp_ns, frame_id)


def encode_pose_full(position, orientation, stamp_ns: int, frame_id: str = "world") -> bytes:
    """Any pose: a position in metres and an orientation quaternion (x, y, z, w), as ROS and Foxglove write it.
    Readers that take [x, y, z, phi] read phi as the rotation about z."""
    msg = PoseInFrame(frame_id=frame_id)
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in position)
    q.x, q.y, q.z, q.w = (float(v) for v in orientation)
    _stamp(msg, stamp_ns)
    return msg.SerializeToString()


def encode_log(text: str, stamp_ns: int, level: int = 3, name: str = "msbot") -> bytes:
    msg = Log(level=level, message=text, name=name)
    _stamp(msg, stamp_ns)
    return msg.SerializeToString()


def encode_json(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def encode_vector(values) -> bytes:
    return encode_json({"values": [float(v) for v in values]})


# ---------------------------------------------------------------- writing

def episode_meta(spec, params: dict, episode_id: str, operator: str, robot: str, sensors: dict,
                 **extra) -> dict:
    """The "msbot.episode" metadata record of a new episode; `spec` is its TaskSpec, stored whole."""
    return {"episode_id": episode_id, "task": spec.name, "parameters": params, "operator": operator,
            "robot": robot, "sensors": sensors, "control_hz": spec.control_hz,
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "spec": spec.source, **extra}


class EpisodeWriter:
    """Writes one episode. Not thread-safe: the recorder gives it to one writer thread.

    The file is "<path>.partial" until close() renames it; chunks are zstd-compressed and ended at least every
    FLUSH_EVERY_NS of log time, so a killed writer leaves a file that `msbot recover` restores up to that point.
    """

    def __init__(self, path: str | Path, meta: dict, chunk_size: int = 1 << 20):
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + PARTIAL)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.partial, "wb")
        hold_lock(self._file)   # while this writer lives, Dataset.unfinished() leaves the file alone
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library=f"msbot {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[str, int] = {}
        self._encoders: dict[str, StreamEncoder] = {}
        self._last_flush_ns: int | None = None
        self.counts: dict[str, int] = {}
        self.bytes_written = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self._mcap.add_metadata("msbot.episode", _strings({"format_version": FORMAT_VERSION,
                                                            "software_version": __version__, **meta}))
        self._mcap.flush()

    def declare(self, stream: str, encoder: StreamEncoder):
        """The stream's payloads come from this encoder: its channel gets the encoding's schema and metadata."""
        self._encoders[stream] = encoder

    def channel(self, stream: str, kind: str | None = None, metadata: dict | None = None) -> int:
        """The stream's channel, registered on first use with its schema; `metadata` adds to the channel's (a vector
        stream's element names: {"msbot.names": [...], "msbot.units": [...]})."""
        kind = kind or DEFAULT_KINDS.get(stream)
        if kind is None:
            raise ValueError(f"stream {stream!r} needs an explicit kind")
        if stream in self._channels:
            return self._channels[stream][0]
        if kind in JSON_KINDS:
            schema_name, schema = VECTOR_SCHEMA if kind == "vector" else \
                JSON_SCHEMAS.get(stream, (f"msbot.{stream}", {"type": "object"}))
            sid = self._schema(schema_name, "jsonschema", json.dumps(schema).encode())
            encoding = "json"
        else:
            enc = self._encoders.get(stream)
            cls = enc.encoding.schema if enc else PROTO[kind]
            sid = self._schema(cls.DESCRIPTOR.full_name, "protobuf",
                               build_file_descriptor_set(cls).SerializeToString())
            encoding = "protobuf"
        extra = self._encoders[stream].channel_metadata() if stream in self._encoders else {}
        extra.update(_strings(metadata or {}))
        cid = self._mcap.register_channel(topic=f"/{stream}", message_encoding=encoding, schema_id=sid,
                                          metadata={"msbot.kind": kind, **extra})
        self._channels[stream] = (cid, kind)
        return cid

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._mcap.register_schema(name=name, encoding=encoding, data=data)
        return self._schemas[name]

    def write(self, stream: str, log_ns: int, payload: bytes, stamp_ns: int | None = None, kind: str | None = None):
        """Append one encoded message (see the encode_* functions)."""
        cid = self.channel(stream, kind)
        seq = self._seq.get(stream, 0)
        self._seq[stream] = seq + 1
        self._mcap.add_message(channel_id=cid, log_time=int(log_ns), data=payload,
                               publish_time=int(log_ns if stamp_ns is None else stamp_ns), sequence=seq)
        self.counts[stream] = seq + 1
        self.bytes_written += len(payload)
        self.start_ns = log_ns if self.start_ns is None else min(self.start_ns, log_ns)
        self.end_ns = log_ns if self.end_ns is None else max(self.end_ns, log_ns)
        if self._last_flush_ns is None:
            self._last_flush_ns = log_ns
        elif log_ns - self._last_flush_ns >= FLUSH_EVERY_NS:
            self.flush()
            self._last_flush_ns = log_ns

    def write_json(self, stream: str, log_ns: int, obj: dict, stamp_ns: int | None = None):
        self.write(stream, log_ns, encode_json(obj), stamp_ns, "json")

    def name_vectors(self, spec):
        """Register /action and /state with their element names and units from the spec's [action] and [state] (a
        file then says what its vectors hold without its spec, in Foxglove too)."""
        for stream, kind, vec in (("action", "json", spec.action_vector), ("state", "vector", spec.state)):
            if vec is not None:
                self.channel(stream, kind, {"msbot.names": list(vec.names), "msbot.units": list(vec.units)})

    def write_vector(self, stream: str, log_ns: int, values, stamp_ns: int | None = None):
        self.write(stream, log_ns, encode_vector(values), stamp_ns, "vector")

    def flush(self):
        self._mcap.flush()

    def add_metadata(self, name: str, record: dict):
        """A metadata record of the episode (values that are not strings are stored as JSON)."""
        self._mcap.add_metadata(name, _strings(record))

    def close(self, recording: dict | None = None) -> Path:
        """Finish the file (summary and indexes), make it durable, then give it its final name."""
        self._mcap.add_metadata("msbot.recording", _strings({"status": "complete", **(recording or {})}))
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        if fcntl is None:   # Windows renames no open file (nor has the lock)
            self._file.close()
        os.replace(self.partial, self.path)   # renamed under the lock: never seen unlocked as unfinished
        self._file.close()
        _fsync_dir(self.path.parent)
        return self.path

    def discard(self):
        """Drop the episode (re-record)."""
        try:
            self._file.close()
        finally:
            self.partial.unlink(missing_ok=True)


def hold_lock(f):
    """An exclusive advisory lock on an open episode file, released when it is closed (or its process dies)."""
    if fcntl is not None:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)


def being_written(path: Path) -> bool:
    """Whether a live writer (this process or another) holds the file: a partial file of a recording under way,
    not one a dead writer left."""
    if fcntl is None:
        return False
    try:
        with open(path, "rb") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:   # gone meanwhile: finished or discarded
        return False
    return False


def _strings(d: dict) -> dict[str, str]:
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in d.items()}


def _fsync_dir(path: Path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ---------------------------------------------------------------- reading

@dataclass
class Sample:
    """One message of a stream. `value` decodes lazily: a window read never decodes a frame it does not show.
    A video frame decodes through its read's `_VideoRun`, which starts at the keyframe before it."""
    stream: str
    kind: str
    t_ns: int        # capture time on the recorder's clock (log_time)
    stamp_ns: int    # the sensor's own stamp (publish_time)
    data: bytes | memoryview = field(repr=False)
    codec: str = ""  # collector.format.codecs name ("jpeg", "h264", "av1", "raw", "delta"); "" for other kinds
    run: "_VideoRun | None" = field(default=None, repr=False, compare=False)
    index: int = -1  # this frame's place in `run`

    @cached_property
    def message(self):
        data = bytes(self.data)    # a window read hands out views into the chunk; copy only what is parsed
        try:
            if self.kind in JSON_KINDS:
                return json.loads(data)
            msg = (CODECS[self.codec][1] if self.codec in CODECS else PROTO[self.kind])()
            msg.ParseFromString(data)
            return msg
        except (ValueError, DecodeError) as e:   # json's and protobuf's: bytes that are not a message
            raise EpisodeError(f"/{self.stream}: undecodable message at {self.t_ns} ({type(e).__name__})") from None

    @cached_property
    def value(self):
        """The decoded frame (image RGB uint8, depth uint16 mm, audio int16, pose [x, y, z, phi]), kept."""
        return self.decode()

    def decode(self):
        """The decoded value, not kept (a pass over a whole stream holds one frame at a time)."""
        if self.codec in VIDEO:
            if self.run is None:
                raise EpisodeError(f"/{self.stream}: a video frame at {self.t_ns} read without its keyframe")
            return self.run.frame(self.index)
        m = self.message
        if self.codec == "delta":
            return delta_value(m)
        if self.kind == "image":
            img = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise EpisodeError(f"/{self.stream}: undecodable {m.format} image at {self.t_ns}")
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if self.kind == "depth":
            return np.frombuffer(m.data, "<u2").reshape(m.height, m.width)
        if self.kind == "audio":
            return np.frombuffer(m.data, "<i2")
        if self.kind == "pose":
            p, q = m.pose.position, m.pose.orientation
            return np.array([p.x, p.y, p.z, 2 * math.atan2(q.z, q.w)])
        if self.kind == "log":
            return m.message
        if self.kind == "vector":
            return np.asarray(m["values"], np.float64)
        return m


@dataclass
class StreamInfo:
    name: str
    kind: str
    schema: str
    count: int
    first_ns: int
    last_ns: int

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@dataclass
class Step:
    """One control step: the action and, per stream, the samples in the window before it."""
    index: int
    t_ns: int
    action: dict
    window: dict[str, list[Sample]]


class Episode:
    """A finished episode, read through the MCAP summary and indexes (never by scanning the file)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self._file = open(self.path, "rb")
        except OSError as e:
            raise EpisodeError(f"{self.path}: cannot open ({e.strerror})") from None
        try:
            head = self._file.read(len(MAGIC))
            if not head:
                raise EpisodeError(f"{self.path}: empty file, not an episode")
            if head != MAGIC:
                raise EpisodeError(f"{self.path}: not an MCAP file")
            self._file.seek(0)
            self._reader = make_reader(self._file)
            summary = self._reader.get_summary()
        except EpisodeError:
            self._file.close()
            raise
        except (McapError, struct.error, ValueError, EOFError, OSError) as e:
            self._file.close()
            raise EpisodeError(f"{self.path}: no readable index ({type(e).__name__}); "
                               f"if its writer died, run: msbot recover {self.path}") from None
        if summary is None or summary.statistics is None:
            self._file.close()
            raise EpisodeError(f"{self.path}: no summary section (its writer did not finish); "
                               f"run: msbot recover {self.path}")
        self._summary = summary
        self._topic_of = {cid: ch.topic for cid, ch in summary.channels.items()}
        self._kind, self._codec, self._gop, self._size, self._keys = {}, {}, {}, {}, {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            kind = ch.metadata.get("msbot.kind") or (
                "json" if ch.message_encoding == "json" else KIND_OF_SCHEMA.get(schema.name if schema else "", "raw"))
            name = ch.topic.lstrip("/")
            self._kind[name] = kind
            if kind in LEGACY:   # the channel's own record, else the schema's (other writers' files)
                named = ch.metadata.get("msbot.encoding", "").partition(":")[0]
                self._codec[name] = named if named in CODECS else \
                    CODEC_OF_SCHEMA.get(schema.name if schema else "", LEGACY[kind])
            gop, size = ch.metadata.get("msbot.gop", ""), ch.metadata.get("msbot.size", "")
            if gop.isdigit() and int(gop) > 0:
                self._gop[name] = int(gop)
            keys = ch.metadata.get("msbot.keyframes", "")
            if keys:   # an imported video's keyframes where they are not evenly spaced (frame indices)
                self._keys[name] = np.array([int(k) for k in keys.split(",")], np.int64)
            w, _, h = size.partition("x")
            if w.isdigit() and h.isdigit():
                self._size[name] = (int(w), int(h))

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- description
    @cached_property
    def metadata(self) -> dict[str, dict[str, str]]:
        try:
            return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        except (McapError, struct.error, ValueError) as e:
            raise EpisodeError(f"{self.path}: unreadable metadata ({e})") from None

    @cached_property
    def meta(self) -> dict:
        """The "msbot.episode" record with JSON values decoded."""
        raw = self.metadata.get("msbot.episode")
        if raw is None:
            raise EpisodeError(f"{self.path}: not an msbot episode (no msbot.episode metadata)")
        return {k: _maybe_json(v) for k, v in raw.items()}

    @cached_property
    def recording(self) -> dict:
        return {k: _maybe_json(v) for k, v in self.metadata.get("msbot.recording", {}).items()}

    @cached_property
    def spec(self):
        """The task spec the episode was recorded with (its text is stored in the file)."""
        text = self.meta.get("spec")
        if not text:
            raise EpisodeError(f"{self.path}: episode metadata has no task spec")
        return _spec_of(text, f"{self.path}#spec")

    @property
    def file_stamp(self) -> tuple[int, int]:
        """The file's size and modification time (ns) as opened: what data derived from it is keyed by."""
        st = os.fstat(self._file.fileno())
        return st.st_size, st.st_mtime_ns

    @property
    def start_ns(self) -> int:
        return self._summary.statistics.message_start_time

    @property
    def end_ns(self) -> int:
        return self._summary.statistics.message_end_time

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @cached_property
    def _times(self) -> dict[str, np.ndarray]:
        """Every message's log time per stream, from the uncompressed message indexes (chunks stay untouched)."""
        per: dict[int, list[np.ndarray]] = {cid: [] for cid in self._topic_of}
        for ci in self._summary.chunk_indexes:
            if not ci.message_index_length:
                continue
            self._file.seek(ci.chunk_start_offset + ci.chunk_length)
            buf = self._file.read(ci.message_index_length)
            pos = 0
            while pos < len(buf):
                length = int.from_bytes(buf[pos + 1:pos + 9], "little")
                cid = int.from_bytes(buf[pos + 9:pos + 11], "little")
                n = int.from_bytes(buf[pos + 11:pos + 15], "little") // 16
                entries = np.frombuffer(buf, "<u8", count=2 * n, offset=pos + 15)
                per.setdefault(cid, []).append(entries[0::2])
                pos += 9 + length
        return {self._topic_of[cid].lstrip("/"): np.sort(np.concatenate(v)) if v else np.zeros(0, np.uint64)
                for cid, v in per.items()}

    def times(self, stream: str) -> np.ndarray:
        self._check(stream)
        return self._times[stream]

    def _index_times(self, ci, cid: int) -> np.ndarray:
        """The log times one chunk's message index lists for one channel."""
        off = ci.message_index_offsets[cid]
        head = os.pread(self._file.fileno(), 15, off)
        n = int.from_bytes(head[11:15], "little") // 16
        return np.frombuffer(os.pread(self._file.fileno(), 16 * n, off + 15), "<u8")[0::2]

    @cached_property
    def streams(self) -> dict[str, StreamInfo]:
        """Per stream: counts from the statistics, first and last times from the first and last chunk holding it
        (two small index reads per stream, whatever the length of the episode)."""
        counts = self._summary.statistics.channel_message_counts
        out = {}
        for cid, topic in sorted(self._topic_of.items()):
            name = topic.lstrip("/")
            holding = [ci for ci in self._summary.chunk_indexes if cid in ci.message_index_offsets]
            if holding:
                first, last = self._index_times(holding[0], cid), self._index_times(holding[-1], cid)
                t0, t1 = int(first.min()), int(last.max())
            else:   # an unindexed file of another writer: fall back to the full index scan
                t = self._times[name]
                t0, t1 = (int(t[0]), int(t[-1])) if len(t) else (0, 0)
            schema = self._summary.schemas.get(self._summary.channels[cid].schema_id)
            out[name] = StreamInfo(name, self._kind[name], schema.name if schema else "", counts.get(cid, 0), t0, t1)
        return out

    def kind(self, stream: str) -> str:
        self._check(stream)
        return self._kind[stream]

    def encoding(self, stream: str) -> str:
        """How the stream's frames are stored ("h264:crf=23,gop_s=1", "jpeg", "raw", ...; "" for the other
        kinds): the channel's own record of it, else the codec its schema implies."""
        self._check(stream)
        cid = next(c for c, t in self._topic_of.items() if t[1:] == stream)
        return self._summary.channels[cid].metadata.get("msbot.encoding") or self._codec.get(stream, "")

    def _check(self, stream: str):
        if stream not in self._kind:
            raise EpisodeError(f"{self.path}: no stream {stream!r} (has {', '.join(sorted(self._kind))})")

    # -- messages
    def read(self, stream: str, start_ns: int | None = None, end_ns: int | None = None) -> list[Sample]:
        """The stream's samples with start_ns <= t < end_ns, read through the chunk index."""
        return self.read_many([stream], start_ns, end_ns)[stream]

    def read_many(self, streams, start_ns: int | None = None, end_ns: int | None = None) -> dict[str, list[Sample]]:
        for s in streams:
            self._check(s)
        start = 0 if start_ns is None else start_ns
        end = (1 << 64) if end_ns is None else end_ns
        # a video stream is read from the keyframe before `start`: its frames decode from there
        first = {s: self._keyframe_before(s, start) if self._codec.get(s) in VIDEO else start for s in streams}
        got = self._read_raw(streams, min(first.values(), default=start), end, first)
        out = {}
        for name, items in got.items():
            items.sort(key=lambda x: x[0])
            codec = self._codec.get(name, "")
            samples = [Sample(name, self._kind[name], t, p, d, codec) for t, p, d in items]
            if codec in VIDEO:
                if samples and first[name] > int(self._times[name][0]) and \
                        not is_keyframe(samples[0].message.data, codec):
                    # not where the GOP arithmetic says (a recovered file with a chunk skipped, another writer):
                    # decode from the stream's first frame
                    samples = [Sample(name, self._kind[name], t, p, d, codec)
                               for t, p, d in sorted(self._read_raw([name], 0, end, {name: 0})[name])]
                run = _VideoRun(name, samples, self._size.get(name), codec)
                for i, x in enumerate(samples):
                    x.run, x.index = run, i
                samples = [x for x in samples if x.t_ns >= start]
            out[name] = samples
        return out

    def gop(self, stream: str) -> int | None:
        """Frames per GOP of a video stream (a keyframe every `gop` frames), None where the file does not say."""
        self._check(stream)
        return self._gop.get(stream)

    def _keyframe_before(self, stream: str, t_ns: int) -> int:
        """The log time of the keyframe at or before the stream's first frame at or after t_ns: frame i's GOP
        starts at i - i % gop (the recorder never drops a frame it has encoded). Without a GOP length: the
        stream's first frame."""
        times = self._times[stream]
        i = int(np.searchsorted(times, np.uint64(max(t_ns, 0)), side="left"))
        if i == 0 or not len(times):
            return t_ns
        keys = self._keys.get(stream)
        if keys is not None:
            k = int(np.searchsorted(keys, min(i, len(times) - 1), side="right")) - 1
            return int(times[keys[k]]) if k >= 0 else int(times[0])
        gop = self._gop.get(stream)
        return int(times[i - i % gop]) if gop else int(times[0])

    def _read_raw(self, streams, start: int, end: int, first: dict) -> dict[str, list]:
        """(log time, publish time, data) of each stream's messages with first[stream] <= t < end."""
        wanted = {cid: t[1:] for cid, t in self._topic_of.items() if t[1:] in streams}
        out = {s: [] for s in streams}
        try:
            chunks = [ci for ci in self._summary.chunk_indexes
                      if ci.message_end_time >= start and ci.message_start_time < end
                      and (not ci.message_index_offsets or wanted.keys() & ci.message_index_offsets.keys())]
            if not chunks and self._summary.chunk_indexes:
                return out
            if not self._summary.chunk_indexes:   # an unchunked file from another writer
                for _, channel, m in self._reader.iter_messages(topics=[f"/{s}" for s in streams],
                                                                starting_at=start, ending_before=end):
                    name = channel.topic[1:]
                    if m.log_time >= first[name]:
                        out[name].append((m.log_time, m.publish_time, m.data))
                return out
            # in parallel only where there is enough to decompress: for small chunks the hand-off costs more
            big = len(chunks) > 1 and sum(ci.uncompressed_size for ci in chunks) > PARALLEL_BYTES
            for records in (_pool().map if big else map)(self._chunk_records, chunks):
                taken = [(wanted[cid], t, p, data) for cid, t, p, data in _messages(records)
                         if cid in wanted and first[wanted[cid]] <= t < end]
                # Views into the chunk avoid copying ~20 MB per second of depth, but keep the whole chunk alive:
                # copy instead when the samples taken are a small part of it (reading one stream of a long episode).
                if 2 * sum(len(x[3]) for x in taken) < len(records):
                    taken = [(n, t, p, bytes(d)) for n, t, p, d in taken]
                for name, t, p, data in taken:
                    out[name].append((t, p, data))
        except (McapError, struct.error, ValueError, zstandard.ZstdError) as e:
            raise EpisodeError(f"{self.path}: damaged data ({type(e).__name__}: {e})") from None
        return out

    def scan(self, streams, chunks_of: str | None = None):
        """(stream, log time, data) of the given streams' messages in the chunks that hold stream `chunks_of`
        (None: any of them), chunk by chunk in time order, a few chunks at a time: memory stays bounded whatever
        the episode's length (the quality flags' one pass over an episode)."""
        streams = set(streams)
        cids = {cid: t[1:] for cid, t in self._topic_of.items() if t[1:] in streams}
        if not self._summary.chunk_indexes:   # an unchunked file from another writer
            got = self.read_many(sorted(streams))
            yield from sorted(((n, s.t_ns, s.data) for n, v in got.items() for s in v), key=lambda x: x[1])
            return
        need = {cid for cid, n in cids.items() if n == chunks_of} if chunks_of else set(cids)
        chunks = [ci for ci in self._summary.chunk_indexes if not ci.message_index_offsets
                  or need & ci.message_index_offsets.keys()]
        try:
            for i in range(0, len(chunks), 8):
                part = chunks[i:i + 8]
                big = sum(ci.uncompressed_size for ci in part) > PARALLEL_BYTES
                for records in (_pool().map if big else map)(self._chunk_records, part):
                    yield from sorted(((cids[cid], t, data) for cid, t, _, data in _messages(records) if cid in cids),
                                      key=lambda x: x[1])
        except (McapError, struct.error, ValueError, zstandard.ZstdError) as e:
            raise EpisodeError(f"{self.path}: damaged data ({type(e).__name__}: {e})") from None

    def _chunk_records(self, ci) -> bytes:
        """One chunk's records, decompressed. Runs in a thread pool: zstd releases the GIL, so the chunks of a
        window decompress in parallel (os.pread needs no shared file position)."""
        raw = os.pread(self._file.fileno(), ci.chunk_length, ci.chunk_start_offset)
        pos = 1 + 8 + 8 + 8          # opcode, record length, message start and end times
        size = int.from_bytes(raw[pos:pos + 8], "little")
        crc = int.from_bytes(raw[pos + 8:pos + 12], "little")
        pos += 8 + 4                 # uncompressed size, crc
        n = int.from_bytes(raw[pos:pos + 4], "little")
        compression = raw[pos + 4:pos + 4 + n].decode()
        pos += 4 + n
        length = int.from_bytes(raw[pos:pos + 8], "little")
        data = raw[pos + 8:pos + 8 + length]
        verified = False
        if compression == "zstd":
            try:
                out = _decompress(data, size)
            except zstandard.ZstdError as e:
                raise DamagedChunk(f"{self.path}: damaged chunk at byte {ci.chunk_start_offset} ({e}); "
                                   f"'msbot recover {self.path}' keeps every other chunk") from None
            verified = len(data) > 4 and bool(data[4] & 0x04)   # the frame's content checksum, checked by zstd
        elif compression == "lz4":
            import lz4.frame
            out = lz4.frame.decompress(data)
        elif compression == "":
            out = data
        else:
            raise ValueError(f"unsupported chunk compression {compression!r}")
        # The chunk's CRC-32 of its records (0: the writer computed none). Bytes damaged on disk can still
        # decompress; this catches them before protobuf decoding sees them.
        if crc and CHECK_CRC and not verified and zlib.crc32(out) != crc:
            raise DamagedChunk(f"{self.path}: damaged chunk at byte {ci.chunk_start_offset} (CRC mismatch); "
                               f"'msbot recover {self.path}' keeps every other chunk")
        return out

    def window(self, t_ns: int, seconds: float, streams=None) -> dict[str, list[Sample]]:
        """Every stream's samples in the `seconds` before t_ns."""
        streams = list(streams or self._kind)
        return self.read_many(streams, t_ns - int(seconds * 1e9), t_ns)

    def actions(self, samples: list[Sample] | None = None) -> np.ndarray:
        """The action id of every control step, in order (a spec of named actions). `samples`: /action as read
        already (one read for several views of it)."""
        msgs = [s.message for s in (self.read("action") if samples is None else samples)]
        if msgs and "action" not in msgs[0]:
            raise EpisodeError(f"{self.path}: its actions are continuous vectors, not named actions")
        return np.array([m["action"] for m in msgs], dtype=np.int64)

    def action_values(self, samples: list[Sample] | None = None) -> np.ndarray:
        """Every control step's action as a vector (n, D): the continuous action vector, or a named action's move
        [dx_m, dy_m, dz_m, dphi_rad]. `samples`: /action as read already."""
        msgs = [s.message for s in (self.read("action") if samples is None else samples)]
        rows = [m.get("values", m.get("move", ())) for m in msgs]
        width = max((len(r) for r in rows), default=0)
        if any(len(r) != width for r in rows):
            raise EpisodeError(f"{self.path}: /action vectors of different lengths")
        return np.array(rows, np.float64).reshape(len(rows), width)

    def vectors(self, stream: str, samples: list[Sample] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A vector stream whole: (log times, values (n, D)). `samples`: the stream as read already."""
        samples = self.read(stream) if samples is None else samples
        if self.kind(stream) != "vector":
            raise EpisodeError(f"{self.path}: /{stream} is a {self.kind(stream)} stream, not a vector")
        rows = [s.message["values"] for s in samples]
        width = len(rows[0]) if rows else 0
        if any(len(r) != width for r in rows):
            raise EpisodeError(f"{self.path}: /{stream} holds vectors of different lengths")
        return np.array([s.t_ns for s in samples], np.int64), np.array(rows, np.float64).reshape(len(rows), width)

    def names(self, stream: str) -> list[str]:
        """A vector stream's element names, as its channel records them (else its index numbers)."""
        self._check(stream)
        cid = next(c for c, t in self._topic_of.items() if t[1:] == stream)
        got = _maybe_json(self._summary.channels[cid].metadata.get("msbot.names", ""))
        return [str(n) for n in got] if isinstance(got, list) else []

    def truth(self) -> list[dict]:
        return [s.message for s in self.read("truth")] if "truth" in self._kind else []

    def stage_labels(self) -> dict[str, list[int]]:
        """The per-step stage labels an exported copy carries on /stage, by the source they came from."""
        if "stage" not in self._kind:
            return {}
        out: dict[str, list[int]] = {}
        for m in (s.message for s in self.read("stage")):
            out.setdefault(m.get("source") or "stage", []).append(int(m["stage"]))
        return out

    def steps(self, window_s: float = 3.0, streams=None):
        """The control-step view: for each action, the samples of each stream in the window before it."""
        streams = [s for s in (streams or self._kind) if s not in ("action", "truth", "stage", "log")]
        for i, a in enumerate(self.read("action")):
            yield Step(i, a.t_ns, a.message, self.window(a.t_ns, window_s, streams))

    def nearest(self, stream: str, t_ns: int) -> Sample | None:
        """The latest sample of `stream` at or before t_ns (one indexed read)."""
        t = self.times(stream)
        i = bisect.bisect_right(t, t_ns) - 1
        if i < 0:
            return None
        got = self.read(stream, int(t[i]), int(t[i]) + 1)
        return got[-1] if got else None


class _VideoRun:
    """The frames of one video stream that one read returned, from the keyframe before the first one asked for.
    A frame decodes forward from the nearest keyframe, or from the last frame decoded when that is nearer: reading a
    stream in order decodes each frame once. A decoder that holds frames back (imported video) is fed the next units
    until the frame asked for comes out, and drained at the end of the run."""

    def __init__(self, stream: str, samples: list[Sample], size: tuple[int, int] | None, fmt: str = "h264"):
        self.stream, self.samples, self.size, self.fmt = stream, samples, size, fmt
        self._keys: dict[int, bool] = {}
        self._decoder = None
        self._fed = -1       # the last unit given to the decoder
        self._out = 0        # the index of the next frame it gives back
        self._ready: dict[int, object] = {}   # frames given back after the one asked for (a late decoder's)
        self._lock = threading.Lock()   # a viewer's prefetch thread and its page may ask at once

    def _is_key(self, j: int) -> bool:
        if j not in self._keys:
            self._keys[j] = is_keyframe(self.samples[j].message.data, self.fmt)
        return self._keys[j]

    def frame(self, i: int) -> np.ndarray:
        from .video import VideoDecoder
        with self._lock:
            if i not in self._ready:
                going = self._decoder is not None and i >= self._out
                floor = self._out if going else 0
                key = next((j for j in range(i, floor - 1, -1) if self._is_key(j) and (not going or j > self._fed)),
                           None)
                if key is None and not going:
                    raise EpisodeError(f"/{self.stream}: video frame at {self.samples[i].t_ns} has no keyframe "
                                       "before it in the file")
                if key is not None:   # a keyframe after what was decoded: start afresh there
                    self._decoder, self._fed, self._out, self._ready = VideoDecoder(self.fmt), key - 1, key, {}
                try:
                    while self._out <= i:
                        if self._fed + 1 < len(self.samples):
                            self._fed += 1
                            frames = self._decoder.send(self.samples[self._fed].message.data)
                        else:
                            frames = self._decoder.drain()
                            if not frames:
                                raise EpisodeError("the decoder gave back fewer frames than the file holds")
                        for f in frames:
                            if self._out >= i:
                                self._ready[self._out] = f
                            self._out += 1
                except EpisodeError as e:
                    self._decoder, self._fed, self._out, self._ready = None, -1, 0, {}
                    raise EpisodeError(f"/{self.stream}: frame at {self.samples[i].t_ns}: {e}") from None
            img = self._ready.pop(i).to_ndarray(format="rgb24")
            for k in [k for k in self._ready if k < i]:
                del self._ready[k]
        if self.size and img.shape[:2] != (self.size[1], self.size[0]):
            img = img[:self.size[1], :self.size[0]]   # the padding to even sides
        return img


_POOL = None


def _spec_of(text: str, where: str):
    """The spec stored in an episode, parsed once per distinct text (a dataset's episodes share a few); a bad one
    is reported with the episode's own path."""
    from .spec import parse_task
    try:
        spec = _parsed_spec(text)
    except UserError:
        return parse_task(text, where)
    return dataclasses.replace(spec, path=where)


@functools.lru_cache(maxsize=32)
def _parsed_spec(text: str):
    from .spec import parse_task
    return parse_task(text, "<episode spec>")


def _pool():
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor
        _POOL = ThreadPoolExecutor(max(2, min(4, os.cpu_count() or 2)), thread_name_prefix="mcap-read")
    return _POOL


_MESSAGE_HEAD = struct.Struct("<HIQQ")   # channel id, sequence, log time, publish time


def _messages(records: bytes):
    """(channel id, log time, publish time, data) of every Message record in a chunk's records."""
    pos, n = 0, len(records)
    view = memoryview(records)
    while pos + 9 <= n:
        opcode = records[pos]
        length = int.from_bytes(view[pos + 1:pos + 9], "little")
        body = pos + 9
        if opcode == 0x05:
            cid, _, log_time, publish_time = _MESSAGE_HEAD.unpack_from(records, body)
            yield cid, log_time, publish_time, view[body + 22:body + length]   # zero-copy until parsed
        pos = body + length


def _maybe_json(v: str):
    try:
        return json.loads(v)
    except (json.JSONDecodeError, TypeError):
        return v


def open_episode(path: str | Path) -> Episode:
    return Episode(path)


# ---------------------------------------------------------------- recovery

@dataclass
class Recovered:
    source: Path
    output: Path
    messages: int
    chunks: int
    channels: int
    damaged_tail: bool
    damaged_chunks: int = 0   # chunks inside the file that failed their CRC or did not decompress, skipped


def recover(src: str | Path, dst: str | Path | None = None) -> Recovered:
    """Copy every complete record of an MCAP file whose writer died into a new, indexed file.

    The source is only read. Works for any MCAP writer's files: schemas, channels, messages (chunked or not),
    metadata and attachments are copied; a chunk damaged inside (CRC mismatch, undecompressable) is skipped and
    the rest kept; reading stops at the first incomplete record.
    """
    from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    src = Path(src)
    if dst is None:
        dst = src.with_name(src.name[:-len(PARTIAL)]) if src.name.endswith(PARTIAL) else \
            src.with_name(src.stem + ".recovered.mcap")
    dst = Path(dst)
    if dst.resolve() == src.resolve():
        raise EpisodeError(f"{src}: the output must be a different file")
    if dst.exists():
        raise EpisodeError(f"{dst}: already exists; choose another output with -o")
    try:
        data = src.read_bytes()
    except OSError as e:
        raise EpisodeError(f"{src}: cannot read ({e.strerror})") from None
    if not data:
        raise EpisodeError(f"{src}: empty file, nothing to recover")
    if not data.startswith(MAGIC):
        raise EpisodeError(f"{src}: not an MCAP file")

    tmp = dst.with_name(dst.name + ".tmp")
    out = Writer(str(tmp), compression=CompressionType.ZSTD)
    out.start(profile="", library=f"msbot {__version__} (recovered)")
    schema_map, channel_map = {}, {}
    pending: dict[int, Channel] = {}
    messages = chunks = 0
    damaged = False
    has_episode = False
    bad: list[int] = []   # start times of the chunks skipped as damaged

    def emit(m: Message):
        nonlocal messages
        if m.channel_id not in channel_map and m.channel_id in pending:
            ch = pending.pop(m.channel_id)
            channel_map[ch.id] = out.register_channel(ch.topic, ch.message_encoding,
                                                      schema_map.get(ch.schema_id, 0), ch.metadata)
        if m.channel_id in channel_map:
            out.add_message(channel_map[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
            messages += 1

    def take(record):
        nonlocal chunks, has_episode
        if isinstance(record, Schema):
            if record.id not in schema_map:
                schema_map[record.id] = out.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in channel_map:
                pending[record.id] = record
        elif isinstance(record, Message):
            emit(record)
        elif isinstance(record, Chunk):
            try:
                records = list(breakup_chunk(record, validate_crc=True))
            except (McapError, struct.error, ValueError, EOFError, zstandard.ZstdError):
                bad.append(record.message_start_time)   # damaged inside, framing intact: skip it, read on
                return
            chunks += 1
            for inner in records:
                take(inner)
        elif isinstance(record, Metadata):
            has_episode |= record.name == "msbot.episode"
            if record.name != "msbot.recording":
                out.add_metadata(record.name, record.metadata)
        elif isinstance(record, Attachment):
            out.add_attachment(record.log_time, record.create_time, record.name, record.media_type, record.data)

    try:   # a finished file names its schemas and channels in its summary: a damaged first chunk loses none
        summary = make_reader(io.BytesIO(data)).get_summary()
        for record in [*summary.schemas.values(), *summary.channels.values()] if summary else []:
            take(record)
    except (McapError, struct.error, ValueError, EOFError, KeyError):
        pass   # no summary (the writer died): they come with the chunks
    try:
        for record in StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=True).records:
            take(record)
    except (McapError, struct.error, ValueError, EOFError, KeyError):
        damaged = True   # the incomplete tail the dead writer left
    if messages == 0:
        out.finish()
        tmp.unlink(missing_ok=True)
        raise EpisodeError(f"{src}: no complete message to recover")
    if has_episode:
        out.add_metadata("msbot.recording", {"status": "recovered", "recovered_messages": str(messages),
                                             "damaged_chunks_skipped": str(len(bad))})
    out.finish()
    os.replace(tmp, dst)
    return Recovered(src, dst, messages, chunks, len(channel_map), damaged, len(bad))
