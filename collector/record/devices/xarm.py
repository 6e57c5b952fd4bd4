"""UFACTORY xArm through xArm-Python-SDK: relative Cartesian moves at the control rate, pose polled as a sensor."""
from __future__ import annotations

import math
import threading
import time

from ..clock import Clock
from .base import DeviceError, Frame, StepResult, require


class XArmRobot:
    name = "xarm"
    realtime = True

    def __init__(self, ip: str, control_hz: float = 5.0, speed_mm_s: float = 50.0, phi_axis: str = "yaw"):
        self.ip, self.control_hz, self.speed, self.phi_axis = ip, control_hz, speed_mm_s, phi_axis
        self.arm = None
        self.clock: Clock | None = None
        self._lock = threading.Lock()         # the SDK's socket is shared by the control loop and the pose thread
        self._pose = XArmPose(self, control_hz)

    def connect(self, clock: Clock):
        xarm = require("xarm.wrapper", "xArm-Python-SDK")
        self.clock = clock
        try:
            self.arm = xarm.XArmAPI(self.ip, is_radian=False)
        except Exception as e:
            raise DeviceError(f"xArm: no robot at {self.ip} ({e})") from None
        if not getattr(self.arm, "connected", False):
            raise DeviceError(f"xArm: no robot answers at {self.ip} (check the address and the cable)")
        self.arm.clean_error()
        self.arm.motion_enable(enable=True)
        self.arm.set_mode(0)                  # position control
        self.arm.set_state(0)
        self._pose.connect(clock)

    def sensors(self):
        return [self._pose]

    def reset(self, seed: int, start_ns: int):
        self._check("reset")

    def _check(self, what: str):
        code = getattr(self.arm, "error_code", 0)
        if code:
            raise DeviceError(f"xArm: error code {code} during {what}; clear it on the arm, then restart")

    def step(self, move) -> StepResult:
        """One relative move [dx m, dy m, dz m, dphi rad], sent without waiting (the next comes 1/rate later)."""
        dx, dy, dz, dphi = (float(v) for v in move)
        t = self.clock.now_ns()
        if any((dx, dy, dz, dphi)):
            rot = {self.phi_axis: math.degrees(dphi)}
            with self._lock:
                code = self.arm.set_position(x=dx * 1000, y=dy * 1000, z=dz * 1000, relative=True, wait=False,
                                             speed=self.speed, **rot)
            if code not in (0, None):
                raise DeviceError(f"xArm: set_position failed with code {code}")
        return StepResult(t)

    def position(self) -> list[float]:
        with self._lock:
            code, pos = self.arm.get_position(is_radian=False)
        if code != 0:
            raise DeviceError(f"xArm: get_position failed with code {code}")
        x, y, z, roll, pitch, yaw = pos
        phi = {"roll": roll, "pitch": pitch, "yaw": yaw}[self.phi_axis]
        return [x / 1000, y / 1000, z / 1000, math.radians(phi)]

    def end_episode(self):
        pass

    def describe(self) -> dict:
        return {"backend": "xarm", "ip": self.ip, "speed_mm_s": self.speed, "phi_axis": self.phi_axis}

    def disconnect(self):
        if self.arm is not None:
            self.arm.disconnect()


class XArmPose:
    """The arm's pose polled at the control rate in its own thread."""
    kind = "pose"

    def __init__(self, robot: XArmRobot, rate_hz: float):
        self.name, self.robot, self.rate_hz = "pose", robot, rate_hz
        self.n = 0

    def connect(self, clock: Clock):
        self.clock = clock
        self.t0 = clock.now_ns()

    def read(self) -> Frame:
        due = self.t0 + int(self.n * 1e9 / self.rate_hz)
        wait = (due - self.clock.now_ns()) / 1e9
        if wait > 0:
            time.sleep(wait)
        self.n += 1
        t = self.clock.now_ns()
        return Frame(self.robot.position(), t)

    def disconnect(self):
        pass

    def describe(self) -> dict:
        return {"rate_hz": self.rate_hz, "shape": [4], "device": f"xarm {self.robot.ip}"}
