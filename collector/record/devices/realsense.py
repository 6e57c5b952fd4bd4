"""Intel RealSense (D435i in the paper) through pyrealsense2: colour and depth aligned to colour, one pipeline.

The colour sensor's thread waits for each frameset and aligns it; the depth sensor reads the aligned depth frames
it hands over (each depth frame once: at different rates the pipeline repeats the newest depth in several
framesets). Device frame numbers let the recorder count frames the camera itself dropped. `source` is a serial
number, or a recording (.bag, or .db3 from librealsense 2.57 on) played back through the same pipeline in real time,
which is also how the tests drive this code without a camera."""
from __future__ import annotations

import queue
from pathlib import Path

import numpy as np

from ..clock import Clock
from .base import DeviceError, Frame, next_frame, require

RECORDINGS = (".bag", ".db3")


class RealSense:
    def __init__(self, serial: str | None = None, size=(640, 480), fps: int = 30, depth: bool = True,
                 color: bool = True, depth_fps: int | None = None, timeout_s: float = 2.0):
        self.serial, self.size, self.fps, self.depth_fps = serial, size, fps, depth_fps or fps
        self.with_color, self.with_depth, self.timeout_s = color, depth, timeout_s
        self.pipeline = None
        self.color = _Stream(self, "rgb", "image", (size[1], size[0], 3), fps)
        self.depth = _Stream(self, "depth", "depth", (size[1], size[0]), self.depth_fps)
        self._depth_frames: queue.Queue = queue.Queue(maxsize=2)
        self._last_depth = None
        self.clock: Clock | None = None

    @property
    def name(self) -> str:
        return f"RealSense {self.serial}" if self.serial else "RealSense"

    def streams(self) -> list:
        return [self.color] * self.with_color + [self.depth] * self.with_depth

    def start(self, clock: Clock):
        if self.pipeline is not None:
            return
        rs = require("pyrealsense2", "pyrealsense2")
        self.rs, self.clock = rs, clock
        cfg = rs.config()
        if self.serial and Path(self.serial).suffix in RECORDINGS:
            if not Path(self.serial).is_file():
                raise DeviceError(f"RealSense recording {self.serial}: no such file")
            cfg.enable_device_from_file(self.serial, repeat_playback=False)
        else:
            devices = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
            if not devices:
                raise DeviceError("no Intel RealSense camera found (is it plugged in, on a USB 3 port?)")
            if self.serial and self.serial not in devices:
                raise DeviceError(f"RealSense {self.serial} not found (connected: {', '.join(devices)})")
            if self.serial:
                cfg.enable_device(self.serial)
        w, h = self.size
        if self.with_color:
            cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, self.fps)
        if self.with_depth:
            cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, self.depth_fps)
        self.pipeline = rs.pipeline()
        try:
            profile = self.pipeline.start(cfg)
        except RuntimeError as e:
            self.pipeline = None
            raise DeviceError(f"{self.name}: cannot start {w}x{h} colour@{self.fps} depth@{self.depth_fps} "
                              f"({e})") from None
        self.depth_mm = 1000.0 * profile.get_device().first_depth_sensor().get_depth_scale() if self.with_depth else 1
        self.align = rs.align(rs.stream.color) if self.with_color and self.with_depth else None

    def _frameset(self):
        try:
            return self.pipeline.wait_for_frames(int(self.timeout_s * 1000))
        except RuntimeError:   # the camera was unplugged, or its USB link stalled
            raise DeviceError(f"{self.name}: no frames for {self.timeout_s:g} s (unplugged?)") from None

    def _offer_depth(self, d, t: int):
        if not d or d.get_frame_number() == self._last_depth:
            return
        self._last_depth = d.get_frame_number()
        mm = np.asanyarray(d.get_data()).astype(np.float32) * self.depth_mm
        frame = Frame(np.clip(mm, 0, 65535).astype(np.uint16), t, int(d.get_timestamp() * 1e6), d.get_frame_number())
        try:
            self._depth_frames.put_nowait(frame)
        except queue.Full:
            pass                      # its frame number gap is counted as a drop

    def read_color(self) -> Frame:
        while True:
            frames = self._frameset()
            t = self.clock.now_ns()
            if self.align is not None:
                frames = self.align.process(frames)
                self._offer_depth(frames.get_depth_frame(), t)
            c = frames.get_color_frame()
            if c:
                return Frame(np.asanyarray(c.get_data()).copy(), t, int(c.get_timestamp() * 1e6),
                             c.get_frame_number())

    def read_depth(self) -> Frame:
        if not self.with_color:       # depth alone: this thread owns the pipeline
            while True:
                frames = self._frameset()
                self._offer_depth(frames.get_depth_frame(), self.clock.now_ns())
                if not self._depth_frames.empty():
                    return self._depth_frames.get_nowait()
        return next_frame(self._depth_frames, f"{self.name}: no depth frame", self.timeout_s)

    def stop(self):
        if self.pipeline is not None:
            self.pipeline.stop()
            self.pipeline = None


class _Stream:
    def __init__(self, cam: RealSense, name: str, kind: str, shape, fps: int):
        self.cam, self.name, self.kind, self.shape = cam, name, kind, shape
        self.rate_hz = float(fps)

    def connect(self, clock: Clock):
        self.cam.start(clock)

    def read(self) -> Frame:
        return self.cam.read_color() if self.name == "rgb" else self.cam.read_depth()

    def disconnect(self):
        if self is self.cam.streams()[0]:
            self.cam.stop()

    def describe(self) -> dict:
        return {"rate_hz": self.rate_hz, "shape": list(self.shape), "device": f"realsense {self.cam.serial or ''}",
                **({"aligned_to": "rgb", "unit": "mm"} if self.name == "depth" and self.cam.with_color else {})}


def list_cameras() -> list[dict]:
    """Every RealSense attached: name, serial, firmware, USB type and its colour and depth modes."""
    rs = require("pyrealsense2", "pyrealsense2")
    out = []
    for dev in rs.context().query_devices():
        def info(key):
            return dev.get_info(key) if dev.supports(key) else ""
        modes = set()
        for sensor in dev.query_sensors():
            for p in sensor.get_stream_profiles():
                if p.stream_type() in (rs.stream.color, rs.stream.depth) and p.is_video_stream_profile():
                    v = p.as_video_stream_profile()
                    modes.add((p.stream_name().lower(), v.width(), v.height(), p.fps(), str(p.format()).split(".")[-1]))
        out.append({"kind": "realsense", "name": info(rs.camera_info.name),
                    "serial": info(rs.camera_info.serial_number),
                    "firmware": info(rs.camera_info.firmware_version), "usb": info(rs.camera_info.usb_type_descriptor),
                    "modes": [f"{s} {w}x{h}@{f} {fmt}" for s, w, h, f, fmt in sorted(modes)]})
    return out
