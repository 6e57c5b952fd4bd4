"""GelSight Mini as a UVC camera through OpenCV (the paper records 400x300 at about 15 Hz)."""
from __future__ import annotations

import cv2

from ..clock import Clock
from .base import DeviceError, Frame


class GelSight:
    kind = "image"

    def __init__(self, device: str | int = 0, size=(400, 300), rate_hz: float = 15.0, name: str = "tactile"):
        self.device = int(device) if str(device).isdigit() else device
        self.size, self.rate_hz, self.name = size, rate_hz, name
        self.cap = None

    def connect(self, clock: Clock):
        self.clock = clock
        quiet = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)   # a missing camera is our one line, not
        try:                                                               # OpenCV's warnings from each backend
            self.cap = cv2.VideoCapture(self.device)
        finally:
            cv2.utils.logging.setLogLevel(quiet)
        if not self.cap.isOpened():
            raise DeviceError(f"GelSight: no camera at {self.device!r} (see --tactile-device; v4l2-ctl --list-devices)")
        self.cap.set(cv2.CAP_PROP_FPS, self.rate_hz)
        self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)      # the newest frame, not a stale one from the driver's queue

    def read(self) -> Frame:
        ok, bgr = self.cap.read()
        t = self.clock.now_ns()
        if not ok:
            raise DeviceError(f"GelSight {self.device!r}: the camera stopped delivering frames")
        if (bgr.shape[1], bgr.shape[0]) != tuple(self.size):
            bgr = cv2.resize(bgr, self.size, interpolation=cv2.INTER_AREA)
        return Frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), t)

    def disconnect(self):
        if self.cap is not None:
            self.cap.release()

    def describe(self) -> dict:
        return {"rate_hz": self.rate_hz, "shape": [self.size[1], self.size[0], 3], "device": f"gelsight {self.device}"}
