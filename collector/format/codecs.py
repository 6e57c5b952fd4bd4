"""How each stream's frames are stored: the encodings a recording chooses per stream, and their message schemas.

    kind   encoding                 schema                       frames
    image  jpeg[:quality=90]        foxglove.CompressedImage     each on its own (what versions before 0.2 wrote)
           h264[:crf=23,gop_s=1]    foxglove.CompressedVideo     one Annex B access unit per frame, closed GOPs
    depth  raw                      foxglove.RawImage 16UC1      millimetres, only the chunk's zstd
           delta[:step_mm=1]        msbot.CompressedDepth        left-neighbour residuals + zstd (depth_codec);
                                                                 step_mm > 1 keeps every pixel within step_mm // 2

The defaults (DEFAULTS) come from bench/encodings.py and bench/episode_io.py: colour and tactile as h264 (colour at
crf 23 and tactile at crf 12 keep every frame >= 40 dB PSNR against the raw simulator frames; today's JPEG q90 keeps
tactile at 39.3), depth in 5 mm steps (within 2 mm, below the few-mm noise of a RealSense at 1 m; 3 mm steps keep
1 mm, `delta` alone is exact). A channel's metadata names its encoding ("msbot.encoding") and, for video, its GOP
length in frames ("msbot.gop") and its frame size ("msbot.size": h264 needs even sides, so odd frames are padded by
one row or column and cropped again on decoding).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf import timestamp_pb2  # noqa: F401  (registers google/protobuf/timestamp.proto in the pool)

from ..errors import EpisodeError, UserError
from . import depth_codec
from .video import VideoEncoder


def _compressed_depth_class():
    """msbot.CompressedDepth, built from its descriptor (no generated module: it is four fields)."""
    pool = descriptor_pool.Default()
    try:
        return message_factory.GetMessageClass(pool.FindMessageTypeByName("msbot.CompressedDepth"))
    except KeyError:
        pass
    f = descriptor_pb2.FileDescriptorProto(name="msbot/CompressedDepth.proto", package="msbot", syntax="proto3",
                                           dependency=["google/protobuf/timestamp.proto"])
    m = f.message_type.add(name="CompressedDepth")
    F = descriptor_pb2.FieldDescriptorProto
    for number, (name, kind) in enumerate([("timestamp", F.TYPE_MESSAGE), ("frame_id", F.TYPE_STRING),
                                           ("width", F.TYPE_UINT32), ("height", F.TYPE_UINT32),
                                           ("format", F.TYPE_STRING), ("step_mm", F.TYPE_UINT32),
                                           ("data", F.TYPE_BYTES)], 1):
        field = m.field.add(name=name, number=number, type=kind, label=F.LABEL_OPTIONAL)
        if kind == F.TYPE_MESSAGE:
            field.type_name = ".google.protobuf.Timestamp"
    pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("msbot.CompressedDepth"))


CompressedDepth = _compressed_depth_class()
DELTA_FORMAT = "delta-zstd"

# codec -> (kind, schema class, options with their defaults)
CODECS = {
    "jpeg": ("image", CompressedImage, {"quality": 90}),
    "h264": ("image", CompressedVideo, {"crf": 23, "gop_s": 1.0}),
    "raw": ("depth", RawImage, {}),
    "delta": ("depth", CompressedDepth, {"step_mm": 1}),
}
CODEC_OF_SCHEMA = {cls.DESCRIPTOR.full_name: codec for codec, (_, cls, _) in CODECS.items()}
LEGACY = {"image": "jpeg", "depth": "raw"}                      # what files without "msbot.encoding" hold
DEFAULTS = {"rgb": "h264:crf=23", "tactile": "h264:crf=12", "depth": "delta:step_mm=5"}
DEFAULT_OF_KIND = {"image": "h264:crf=23", "depth": "delta:step_mm=5"}
LIMITS = {"quality": (1, 100), "crf": (0, 51), "gop_s": (0.1, 10.0), "step_mm": (1, 50)}


@dataclass(frozen=True)
class Encoding:
    codec: str
    options: tuple = ()          # ((name, value), ...) sorted, every option present

    @property
    def kind(self) -> str:
        return CODECS[self.codec][0]

    @property
    def schema(self):
        return CODECS[self.codec][1]

    def opt(self, name: str):
        return dict(self.options)[name]

    def __str__(self) -> str:
        return ":".join([self.codec, ",".join(f"{k}={v:g}" for k, v in self.options)]) if self.options \
            else self.codec


def parse_encoding(text: str, kind: str | None = None, where: str = "encoding") -> Encoding:
    """'h264', 'h264:crf=18', 'jpeg:quality=95', 'raw', 'delta:step_mm=3' -> Encoding; a bad one is one line
    naming `where`."""
    codec, _, rest = str(text).strip().partition(":")
    if codec not in CODECS:
        raise UserError(f"{where}: unknown encoding {codec!r} (choose from {', '.join(CODECS)})")
    if kind is not None and CODECS[codec][0] != kind:
        allowed = ", ".join(c for c, v in CODECS.items() if v[0] == kind) or "none"
        raise UserError(f"{where}: {codec} encodes {CODECS[codec][0]} streams, not {kind} (choose from {allowed})")
    opts = dict(CODECS[codec][2])
    for part in filter(None, rest.split(",")):
        name, eq, value = part.partition("=")
        if not eq or name not in opts:
            raise UserError(f"{where}: {codec} takes {', '.join(f'{k}=' for k in opts) or 'no options'}, "
                            f"not {part!r}")
        try:
            v = float(value)
        except ValueError:
            raise UserError(f"{where}: {name}={value!r} is not a number") from None
        if isinstance(opts[name], int):
            if not v.is_integer():
                raise UserError(f"{where}: {name} must be a whole number, not {value}")
            v = int(v)
        lo, hi = LIMITS[name]
        if not lo <= v <= hi:
            raise UserError(f"{where}: {name}={value} is outside {lo:g}..{hi:g}")
        opts[name] = v
    return Encoding(codec, tuple(sorted(opts.items())))


def choose(streams: dict[str, str], chosen: dict[str, str] | None = None) -> dict[str, Encoding]:
    """The encoding of every image and depth stream ({stream: kind}): the chosen one, else DEFAULTS."""
    chosen = dict(chosen or {})
    for name in chosen:
        if name not in streams:
            raise UserError(f"--encode {name}=...: no such stream here (streams: {', '.join(sorted(streams))})")
    out = {}
    for name, kind in streams.items():
        if kind not in DEFAULT_OF_KIND:
            continue
        text = chosen.get(name) or DEFAULTS.get(name) or DEFAULT_OF_KIND[kind]
        out[name] = parse_encoding(text, kind, f"--encode {name}")
    return out


# ---------------------------------------------------------------- encoding (one per stream and episode)

def _stamp(msg, ns: int):
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(ns), 1_000_000_000)


def jpeg_bytes(rgb: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf


class StreamEncoder:
    """Frames of one stream in, serialised messages out, in order. Video keeps state (the GOP), so every episode
    gets its own encoder per stream, used by one thread."""

    def __init__(self, encoding: Encoding, rate_hz: float):
        self.encoding, self.rate_hz = encoding, float(rate_hz)
        self._video: VideoEncoder | None = None
        self.size: tuple[int, int] | None = None    # (width, height) of the first frame

    def channel_metadata(self) -> dict[str, str]:
        md = {"msbot.encoding": str(self.encoding)}
        if self.encoding.codec == "h264":
            md["msbot.gop"] = str(max(1, round(self.rate_hz * self.encoding.opt("gop_s"))))
            if self.size:
                md["msbot.size"] = f"{self.size[0]}x{self.size[1]}"
        return md

    def encode(self, value: np.ndarray, stamp_ns: int, frame_id: str) -> bytes:
        e = self.encoding
        if e.codec == "jpeg":
            msg = CompressedImage(frame_id=frame_id, data=jpeg_bytes(value, e.opt("quality")).tobytes(), format="jpeg")
        elif e.codec == "h264":
            msg = CompressedVideo(frame_id=frame_id, data=self._h264(value), format="h264")
        elif e.codec == "raw":
            d = np.ascontiguousarray(value, dtype="<u2")   # millimetres, never wrapped into uint8
            h, w = d.shape
            msg = RawImage(frame_id=frame_id, width=w, height=h, encoding="16UC1", step=2 * w, data=d.tobytes())
        else:
            d = np.asarray(value, np.uint16)
            h, w = d.shape
            msg = CompressedDepth(frame_id=frame_id, width=w, height=h, format=DELTA_FORMAT,
                                  step_mm=e.opt("step_mm"), data=depth_codec.pack(d, e.opt("step_mm")))
        _stamp(msg, stamp_ns)
        return msg.SerializeToString()

    def _h264(self, rgb: np.ndarray) -> bytes:
        rgb = np.asarray(rgb, np.uint8)
        h, w = rgb.shape[:2]
        if self._video is None:
            self.size = (w, h)
            self._video = VideoEncoder(w + w % 2, h + h % 2, self.rate_hz, crf=self.encoding.opt("crf"),
                                       gop_s=self.encoding.opt("gop_s"))
        elif (w, h) != self.size:
            raise EpisodeError(f"video frame {w}x{h}: the stream started at {self.size[0]}x{self.size[1]}")
        if w % 2 or h % 2:
            rgb = cv2.copyMakeBorder(rgb, 0, h % 2, 0, w % 2, cv2.BORDER_REPLICATE)
        unit, _ = self._video.encode(rgb)
        return unit


# ---------------------------------------------------------------- decoding helpers

def is_keyframe(unit: bytes | memoryview) -> bool:
    """Whether the access unit's first slice is an IDR slice (NAL type 5); stops at the first slice."""
    unit = bytes(unit)
    i = unit.find(b"\x00\x00\x01")
    while 0 <= i < len(unit) - 3:
        t = unit[i + 3] & 0x1F
        if 1 <= t <= 5:
            return t == 5
        i = unit.find(b"\x00\x00\x01", i + 3)
    return False


def delta_value(msg) -> np.ndarray:
    if msg.format != DELTA_FORMAT:
        raise EpisodeError(f"compressed depth format {msg.format!r} is not {DELTA_FORMAT!r}")
    return depth_codec.unpack(msg.data, (msg.height, msg.width), max(1, msg.step_mm))


class StoredLook:
    """A live frame as it reads back once recorded, for policies that were trained on recorded frames: images
    through the stream's codec (h264: as a keyframe at the stream's crf, which stands for any frame of the GOP),
    depth through its steps. Stateless per frame, so a policy may pass any frame it picks."""

    def __init__(self, encoding: Encoding):
        self.encoding = encoding
        self._enc: dict[tuple[int, int], object] = {}

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        e = self.encoding
        if e.codec == "jpeg":
            buf = jpeg_bytes(np.asarray(frame, np.uint8), e.opt("quality"))
            return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        if e.codec == "h264":
            from .video import VideoDecoder
            rgb = np.asarray(frame, np.uint8)
            h, w = rgb.shape[:2]
            if w % 2 or h % 2:
                rgb = cv2.copyMakeBorder(rgb, 0, h % 2, 0, w % 2, cv2.BORDER_REPLICATE)
            enc = self._enc.get((w, h))
            if enc is None:   # every frame a keyframe: each decodes on its own
                enc = self._enc[(w, h)] = VideoEncoder(rgb.shape[1], rgb.shape[0], 30.0, crf=e.opt("crf"),
                                                       gop_s=1 / 30)
            unit, _ = enc.encode(rgb)
            return VideoDecoder().decode(unit)[:h, :w]
        if e.codec == "delta" and e.opt("step_mm") > 1:
            s = e.opt("step_mm")
            d = np.asarray(frame, np.uint16).astype(np.uint32)
            return np.minimum((d + s // 2) // s * s, 65535).astype(np.uint16)
        return frame
