"""How each stream's frames are stored: the encodings a recording chooses per stream, and their message schemas.

    kind   encoding                 schema                       frames
    image  jpeg[:quality=90]        foxglove.CompressedImage     each on its own (what versions before 0.2 wrote)
           h264[:crf=23,gop_s=1]    foxglove.CompressedVideo     one Annex B access unit per frame, closed GOPs
           h265, av1, vp9           foxglove.CompressedVideo     imported video kept as it was encoded (remuxed,
                                                                 never decoded): Annex B (h265), low-overhead
                                                                 OBUs, a sequence header with every keyframe (av1)
    depth  raw                      foxglove.RawImage 16UC1      millimetres, only the chunk's zstd
           delta[:step_mm=1]        msbot.CompressedDepth        left-neighbour residuals + zstd (depth_codec);
                                                                 step_mm > 1 keeps every pixel within step_mm // 2

The defaults (DEFAULTS) come from bench/encoding_study.py and bench/episode_io.py: colour and tactile as h264 (colour at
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
    "h265": ("image", CompressedVideo, {}),
    "av1": ("image", CompressedVideo, {}),
    "vp9": ("image", CompressedVideo, {}),
}
VIDEO = ("h264", "h265", "av1", "vp9")      # foxglove.CompressedVideo's formats: decoded from a keyframe on
STORED_ONLY = ("h265", "av1", "vp9")        # kept from an import, never encoded here
# what a file without "msbot.encoding" holds, by its schema (another writer's CompressedVideo: h264, Foxglove's own)
CODEC_OF_SCHEMA = {cls.DESCRIPTOR.full_name: codec for codec, (_, cls, _) in CODECS.items()
                   if codec not in STORED_ONLY}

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
    if codec not in CODECS or codec in STORED_ONLY:
        raise UserError(f"{where}: unknown encoding {codec!r} "
                        f"(choose from {', '.join(c for c in CODECS if c not in STORED_ONLY)})")
    if kind is not None and CODECS[codec][0] != kind:
        allowed = ", ".join(c for c, v in CODECS.items() if v[0] == kind and c not in STORED_ONLY) or "none"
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


class PassThrough:
    """Frames encoded elsewhere (an import), kept as they were: each video access unit (or AV1 temporal unit) or
    image one foxglove message, never decoded. The channel records the format, the frame size and the keyframes
    (as a GOP length where they are evenly spaced from the first frame, else as frame indices)."""

    def __init__(self, fmt: str, size: tuple[int, int] | None = None, keyframes=(), frames: int = 0):
        self.fmt, self.size = fmt, size
        self.encoding = Encoding(fmt) if fmt in CODECS else Encoding("jpeg")
        self.keyframes, self.frames = list(keyframes), frames

    def channel_metadata(self) -> dict[str, str]:
        md = {"msbot.encoding": self.fmt}
        if self.size:
            md["msbot.size"] = f"{self.size[0]}x{self.size[1]}"
        if self.fmt in VIDEO and self.keyframes:
            k = self.keyframes
            gop = k[1] - k[0] if len(k) > 1 else max(self.frames, 1)
            if k == list(range(0, self.frames, gop)):
                md["msbot.gop"] = str(gop)
            else:
                md["msbot.keyframes"] = ",".join(map(str, k))
        return md

    def message(self, data: bytes, stamp_ns: int, frame_id: str) -> bytes:
        msg = CompressedVideo(frame_id=frame_id, data=data, format=self.fmt) if self.fmt in VIDEO else \
            CompressedImage(frame_id=frame_id, data=data, format=self.fmt)
        _stamp(msg, stamp_ns)
        return msg.SerializeToString()


# ---------------------------------------------------------------- decoding helpers

def is_keyframe(unit: bytes | memoryview, fmt: str = "h264") -> bool:
    """Whether a foxglove.CompressedVideo message of this format starts a GOP: a decoder can begin with it (h264 an
    IDR slice, h265 an IRAP picture, av1 a key frame with its sequence header, vp9 a key frame). Reads headers only."""
    unit = bytes(unit)
    if fmt == "av1":
        return _av1_keyframe(unit)
    if fmt == "vp9":
        return _vp9_keyframe(unit)
    i = unit.find(b"\x00\x00\x01")
    while 0 <= i < len(unit) - 3:
        if fmt == "h265":
            t = (unit[i + 3] >> 1) & 0x3F
            if t < 32:                 # the first slice (VCL NAL unit): IRAP types 16..23
                return 16 <= t <= 23
        else:
            t = unit[i + 3] & 0x1F
            if 1 <= t <= 5:
                return t == 5
        i = unit.find(b"\x00\x00\x01", i + 3)
    return False


def _leb128(b: bytes, pos: int) -> tuple[int, int]:
    value = 0
    for k in range(8):
        byte = b[pos + k]
        value |= (byte & 0x7F) << (7 * k)
        if not byte & 0x80:
            return value, pos + k + 1
    raise ValueError("leb128 longer than 8 bytes")


def av1_obus(unit: bytes):
    """(type, start, end) of each OBU in a low-overhead AV1 temporal unit (start: where its header begins)."""
    pos = 0
    while pos < len(unit):
        head = unit[pos]
        kind, ext, has_size = (head >> 3) & 0xF, (head >> 2) & 1, (head >> 1) & 1
        body = pos + 1 + ext
        if has_size:
            size, body = _leb128(unit, body)
        else:
            size = len(unit) - body
        yield kind, pos, body, body + size
        pos = body + size


def _av1_keyframe(unit: bytes) -> bool:
    seq = False
    try:
        for kind, _, body, end in av1_obus(unit):
            if kind == 1:              # OBU_SEQUENCE_HEADER: seq_profile(3) still_picture(1) reduced_header(1)
                seq = True
                if (unit[body] >> 3) & 1:
                    return True       # a reduced still-picture header: every frame is a key frame
            elif kind in (3, 6) and body < end:   # OBU_FRAME_HEADER, OBU_FRAME
                first = unit[body]
                return seq and not first >> 7 and (first >> 5) & 3 == 0   # shown anew, frame_type KEY_FRAME
    except (IndexError, ValueError):
        return False
    return False


def _vp9_keyframe(unit: bytes) -> bool:
    """The uncompressed header: frame_marker(2) profile(2) [reserved(1)] show_existing_frame(1) frame_type(1)."""
    if not unit or unit[0] >> 6 != 2:
        return False
    bits = "".join(f"{b:08b}" for b in unit[:2])
    pos = 2
    profile = int(bits[pos]) | int(bits[pos + 1]) << 1
    pos += 2 + (profile == 3)
    return bits[pos] == "0" and bits[pos + 1] == "0"


def delta_value(msg) -> np.ndarray:
    if msg.format != DELTA_FORMAT:
        raise EpisodeError(f"compressed depth format {msg.format!r} is not {DELTA_FORMAT!r}")
    return depth_codec.unpack(msg.data, (msg.height, msg.width), max(1, msg.step_mm))


def stored_look(text: str):
    """What storing a frame in this channel encoding ("h264:crf=23,gop_s=1", "jpeg", "png", "av1", ...) does to
    it, as a function of the frame: PNG is lossless, and video an import kept as it was encoded elsewhere
    (h265, av1, vp9) cannot be imitated frame by frame, so those frames pass unchanged."""
    codec = str(text).partition(":")[0]
    if codec == "png" or codec in STORED_ONLY:
        return lambda frame: frame
    return StoredLook(parse_encoding(text))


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
