"""Intel RealSense (D435i in the paper) through pyrealsense2: colour and depth aligned to colour, one pipeline.

The colour sensor's thread waits for each frameset and aligns it; the depth sensor reads the aligned depth frames
it hands over. Device frame numbers let the recorder count frames the camera itself dropped."""
from __future__ import annotations

import queue

import numpy as np

from ..clock import Clock
from .base import DeviceError, Frame, next_frame, require


class RealSense:
    def __init__(self, serial: str | None = None, size=(640, 480), fps: int = 30, depth: bool = True):
        self.serial, self.size, self.fps, self.with_depth = serial, size, fps, depth
        self.pipeline = None
        self.color = _Stream(self, "rgb", "image", (size[1], size[0], 3))
        self.depth = _Stream(self, "depth", "depth", (size[1], size[0]))
        self._depth_frames: queue.Queue = queue.Queue(maxsize=2)
        self.clock: Clock | None = None

    def start(self, clock: Clock):
        if self.pipeline is not None:
            return
        rs = require("pyrealsense2", "pyrealsense2")
        self.rs, self.clock = rs, clock
        devices = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if not devices:
            raise DeviceError("no Intel RealSense camera found (is it plugged in, on a USB 3 port?)")
        if self.serial and self.serial not in devices:
            raise DeviceError(f"RealSense {self.serial} not found (connected: {', '.join(devices)})")
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        w, h = self.size
        cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, self.fps)
        if self.with_depth:
            cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, self.fps)
        self.pipeline = rs.pipeline()
        try:
            profile = self.pipeline.start(cfg)
        except RuntimeError as e:
            raise DeviceError(f"RealSense: cannot start {w}x{h}@{self.fps} colour+depth ({e})") from None
        self.depth_mm = 1000.0 * profile.get_device().first_depth_sensor().get_depth_scale() if self.with_depth else 1
        self.align = rs.align(rs.stream.color)

    def read_color(self) -> Frame:
        frames = self.pipeline.wait_for_frames(2000)
        t = self.clock.now_ns()
        if self.with_depth:
            frames = self.align.process(frames)
            d = frames.get_depth_frame()
            if d:
                mm = np.asanyarray(d.get_data()).astype(np.float32) * self.depth_mm
                frame = Frame(np.clip(mm, 0, 65535).astype(np.uint16), t, int(d.get_timestamp() * 1e6),
                              d.get_frame_number())
                try:
                    self._depth_frames.put_nowait(frame)
                except queue.Full:
                    pass                      # its frame number gap is counted as a drop
        c = frames.get_color_frame()
        return Frame(np.asanyarray(c.get_data()).copy(), t, int(c.get_timestamp() * 1e6), c.get_frame_number())

    def read_depth(self) -> Frame:
        return next_frame(self._depth_frames, "RealSense: no depth frame")

    def stop(self):
        if self.pipeline is not None:
            self.pipeline.stop()
            self.pipeline = None


class _Stream:
    def __init__(self, cam: RealSense, name: str, kind: str, shape):
        self.cam, self.name, self.kind, self.shape = cam, name, kind, shape
        self.rate_hz = float(cam.fps)

    def connect(self, clock: Clock):
        self.cam.start(clock)

    def read(self) -> Frame:
        return self.cam.read_color() if self.name == "rgb" else self.cam.read_depth()

    def disconnect(self):
        if self.name == "rgb":
            self.cam.stop()

    def describe(self) -> dict:
        return {"rate_hz": self.rate_hz, "shape": list(self.shape), "device": f"realsense {self.cam.serial or ''}",
                **({"aligned_to": "rgb", "unit": "mm"} if self.name == "depth" else {})}
