"""Colour streams as video (the "h264" encoding of collector.format.codecs): one h264 access unit per frame, in the
layout `foxglove.CompressedVideo` asks for (Annex B, no B-frames, SPS and PPS with every keyframe), so Foxglove plays it
and Rerun's `VideoStream` takes it.

Every GOP is closed and one second long: a reader decodes any frame from the nearest keyframe before it (at most one
second of frames), and a file cut by a crash loses at most the GOP being written. x264 runs at preset ultrafast with
zerolatency (one packet out per frame in, nothing held back) on one thread; bench/encoding_study.py has the figures.
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np

from ..errors import EpisodeError

START_CODE = b"\x00\x00\x00\x01"


class VideoEncoder:
    """RGB frames in, (access unit, is keyframe) out, one for one."""

    def __init__(self, width: int, height: int, rate_hz: float, crf: int = 23, gop_s: float = 1.0):
        import av
        self.gop = max(1, round(rate_hz * gop_s))
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height, ctx.pix_fmt = int(width), int(height), "yuv420p"
        ctx.time_base = Fraction(1, 1000)
        ctx.framerate = Fraction(rate_hz).limit_denominator(1000)
        ctx.thread_count = 1
        ctx.options = {"preset": "ultrafast", "tune": "zerolatency", "crf": str(crf),
                       "x264-params": f"keyint={self.gop}:min-keyint={self.gop}:scenecut=0:bframes=0:open-gop=0:"
                                      "repeat-headers=1"}
        self._ctx, self._n = ctx, 0

    def encode(self, rgb: np.ndarray) -> tuple[bytes, bool]:
        import av
        if rgb.shape[:2] != (self._ctx.height, self._ctx.width) or rgb.dtype != np.uint8:
            raise EpisodeError(f"video frame {rgb.shape} {rgb.dtype}: expected {self._ctx.height}x{self._ctx.width}x3 "
                               "uint8")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24").reformat(format="yuv420p")
        frame.pts = self._n
        self._n += 1
        packets = self._ctx.encode(frame)
        if len(packets) != 1:   # zerolatency: never holds a frame back
            raise EpisodeError(f"h264 encoder returned {len(packets)} packets for one frame")
        return bytes(packets[0]), bool(packets[0].is_keyframe)


DECODERS = {"h264": ("h264",), "h265": ("hevc",), "av1": ("libdav1d", "av1"), "vp9": ("vp9", "libvpx-vp9")}


class VideoDecoder:
    """Access units of one format (collector.format.codecs.VIDEO) in order, the first a keyframe -> frames, on one
    thread. Video we encode comes out one frame per unit; imported video may come out a frame or two late (x264 at
    LeRobot's short GOP declares reordering it never uses), so `send` returns what is ready and `drain` the rest."""

    def __init__(self, fmt: str = "h264"):
        import av
        for name in DECODERS.get(fmt, ()):
            try:
                self._ctx = av.CodecContext.create(name, "r")
                break
            except (av.error.FFmpegError, ValueError, av.codec.codec.UnknownCodecError):
                continue
        else:
            raise EpisodeError(f"no decoder for {fmt!r} video in this PyAV build")
        self._ctx.thread_count = 1
        if name == "libdav1d":
            self._ctx.options = {"max_frame_delay": "1"}
        self.fmt = fmt

    def send(self, unit: bytes) -> list:
        """Decode one access unit: the frames (av.VideoFrame) it completes, in display order."""
        import av
        try:
            return self._ctx.decode(av.Packet(bytes(unit)))
        except av.error.FFmpegError as e:
            raise EpisodeError(f"{self.fmt} frame does not decode ({e})") from None

    def drain(self) -> list:
        """The frames still held back at the end of the units; the decoder is spent afterwards."""
        import av
        try:
            return self._ctx.decode(None)
        except av.error.FFmpegError as e:
            raise EpisodeError(f"{self.fmt} video does not decode ({e})") from None

    def decode(self, unit: bytes, convert: bool = True) -> np.ndarray | None:
        """The frame of one access unit as RGB, for streams that give one frame per unit (what we encode);
        convert=False only advances the decoder (frames before the one wanted, from its keyframe on)."""
        frames = self.send(unit)
        if len(frames) != 1:
            raise EpisodeError(f"{self.fmt} frame does not decode on its own: decode from its keyframe")
        return frames[0].to_ndarray(format="rgb24") if convert else None


def luma(frame) -> np.ndarray:
    """A decoded frame's (av.VideoFrame) luma plane (H, W), 8 bits, without a colour conversion where it is 8-bit
    already (comparing frames needs no more)."""
    plane = frame.planes[0]
    if frame.format.name in ("yuv420p", "yuvj420p", "yuv422p", "yuv444p", "nv12", "gray"):
        return np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)[:, :frame.width]
    return frame.to_ndarray(format="gray")


def decode_at(units: list[bytes], keyframes: list[bool], index: int) -> np.ndarray:
    """Frame `index` of a stream, decoded from the nearest keyframe at or before it (what a window read or a
    viewer scrub does)."""
    start = max((k for k in range(index + 1) if keyframes[k]), default=None)
    if start is None:
        raise EpisodeError(f"video frame {index}: no keyframe before it")
    dec = VideoDecoder()
    for k in range(start, index):
        dec.decode(units[k])
    return dec.decode(units[index])


def nal_types(unit: bytes) -> list[int]:
    """The NAL unit types in an Annex B access unit (7 SPS, 8 PPS, 5 IDR slice, 1 other slice)."""
    out, i = [], unit.find(b"\x00\x00\x01")
    while i >= 0:
        out.append(unit[i + 3] & 0x1F)
        i = unit.find(b"\x00\x00\x01", i + 3)
    return out
