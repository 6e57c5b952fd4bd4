"""UFACTORY xArm through xArm-Python-SDK: relative Cartesian moves at the control rate, pose polled as a sensor.

Faults end in a DeviceError naming the arm and what happened: a controller error (its code and the SDK's own title
for it), a refused command, a connection that is gone. A controller warning is not fatal: it is handed to the
recorder as a log line. Tested against collector.record.devices.xarm_fake through the SDK's own code."""
from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import threading
import time
from collections import deque

from ..clock import Clock
from .base import DeviceError, Frame, StepResult, require

# The SDK's own return codes (xarm/x3/code.py APIState) as a lab would want them said.
API_CODES = {-1: "not connected", -2: "not ready: motors disabled or state not set", 1: "the controller has an error",
             2: "the controller has a warning", 3: "no reply in time", 8: "the command could not be sent",
             9: "the arm is not ready to move", 10: "the controller refused the command",
             12: "a parameter was refused"}
CONNECTION_LOST = (-1, 3, 8)


def _sdk():
    """xarm.wrapper, imported without the banner it prints, its log lines kept off the terminal (MSBOT_DEBUG=1
    shows them): the recorder's status line owns the terminal, and faults reach the user as DeviceErrors."""
    with contextlib.redirect_stdout(io.StringIO()):
        wrapper = require("xarm.wrapper", "xArm-Python-SDK")
        from xarm.core.utils import log
    if not os.environ.get("MSBOT_DEBUG"):
        for logger in (log.logger, log.origin_logger):
            logger.setLevel(logging.CRITICAL + 1)
    return wrapper


def controller_code(code: int, kind: str = "error") -> str:
    """'error 22 (Self-Collision Error)': the code with the SDK's own title for it."""
    from xarm.core.config.x_code import ControllerErrorCodeMap, ControllerWarnCodeMap
    table = ControllerErrorCodeMap if kind == "error" else ControllerWarnCodeMap
    title = table.get(code, {}).get("en", {}).get("title")
    return f"{kind} {code}" + (f" ({title})" if title else "")


class XArmRobot:
    name = "xarm"
    realtime = True

    def __init__(self, ip: str, control_hz: float = 5.0, speed_mm_s: float = 50.0, phi_axis: str = "yaw"):
        self.ip, self.control_hz, self.speed, self.phi_axis = ip, control_hz, speed_mm_s, phi_axis
        self.arm = None
        self.clock: Clock | None = None
        self._lock = threading.Lock()         # the SDK's socket is shared by the control loop and the pose thread
        self._pose = XArmPose(self, control_hz)
        self._warned = 0

    def connect(self, clock: Clock):
        wrapper = _sdk()
        self.clock = clock
        with contextlib.redirect_stdout(io.StringIO()):   # the SDK prints its version and protocol on connect
            try:
                self.arm = wrapper.XArmAPI(self.ip, is_radian=False)
            except Exception as e:
                raise DeviceError(f"xArm {self.ip}: no controller answers ({e}; check the address and the cable)") \
                    from None
            if not getattr(self.arm, "connected", False):
                raise DeviceError(f"xArm {self.ip}: no controller answers (check the address and the cable)")
            self.arm.clean_error()
            # ask the controller: error_code otherwise comes from the report stream, whose first frame may not have
            # arrived yet (an E-stop at connect then read as no error)
            self.arm.get_err_warn_code()
            if self.arm.error_code:
                code = self.arm.error_code
                self.disconnect()
                raise DeviceError(f"xArm {self.ip}: controller {controller_code(code)} does not clear; fix it on "
                                  "the arm (emergency stop released?), then restart")
            for what, call in (("motion_enable", lambda: self.arm.motion_enable(enable=True)),
                               ("set_mode(0)", lambda: self.arm.set_mode(0)),     # position control
                               ("set_state(0)", lambda: self.arm.set_state(0))):
                code = call()
                if code != 0:
                    self.disconnect()
                    raise DeviceError(f"xArm {self.ip}: {what} failed with code {code} ({API_CODES.get(code, '?')})")
        self._pose.connect(clock)

    def sensors(self):
        return [self._pose]

    def reset(self, seed: int, start_ns: int):
        self._check("the episode's start")

    def _check(self, what: str) -> list[str]:
        """Raise on a lost connection or a controller error; a new warning comes back as a log line."""
        if not self.arm.connected:
            raise DeviceError(f"xArm {self.ip}: connection lost before {what}")
        if self.arm.error_code:
            raise DeviceError(f"xArm {self.ip}: controller {controller_code(self.arm.error_code)} before {what}; "
                              "the arm stopped (clear it on the arm, then record again)")
        warn = self.arm.warn_code
        if warn and warn != self._warned:
            self._warned = warn
            return [f"xArm {self.ip}: controller {controller_code(warn, 'warning')}"]
        self._warned = warn
        return []

    def step(self, move) -> StepResult:
        """One relative move [dx m, dy m, dz m, dphi rad], sent without waiting (the next comes 1/rate later)."""
        dx, dy, dz, dphi = (float(v) for v in move)
        log = self._check("a move")
        t = self.clock.now_ns()
        if any((dx, dy, dz, dphi)):
            rot = {self.phi_axis: math.degrees(dphi)}
            with self._lock:
                code = self.arm.set_position(x=dx * 1000, y=dy * 1000, z=dz * 1000, relative=True, wait=False,
                                             speed=self.speed, **rot)
            if code not in (0, None):
                raise self._failed("set_position", code)
        return StepResult(t, {"log": log} if log else {})

    def _failed(self, what: str, code: int) -> DeviceError:
        if code in CONNECTION_LOST or not self.arm.connected:
            return DeviceError(f"xArm {self.ip}: connection lost ({what} got no answer)")
        if self.arm.error_code:
            return DeviceError(f"xArm {self.ip}: controller {controller_code(self.arm.error_code)} during {what}; "
                               "the arm stopped")
        return DeviceError(f"xArm {self.ip}: {what} failed with code {code} ({API_CODES.get(code, '?')})")

    def position(self) -> list[float]:
        with self._lock:
            code, pos = self.arm.get_position(is_radian=False)
        if code != 0:
            raise self._failed("get_position", code)
        x, y, z, roll, pitch, yaw = pos
        phi = {"roll": roll, "pitch": pitch, "yaw": yaw}[self.phi_axis]
        return [x / 1000, y / 1000, z / 1000, math.radians(phi)]

    def info(self) -> dict:
        """What the controller says about itself (msbot devices, msbot check)."""
        a = self.arm
        return {"ip": self.ip, "version": a.version, "sn": a.sn, "error": a.error_code, "warning": a.warn_code,
                "state": a.state, "mode": a.mode}

    def end_episode(self):
        pass

    def describe(self) -> dict:
        return {"backend": "xarm", "ip": self.ip, "speed_mm_s": self.speed, "phi_axis": self.phi_axis}

    def disconnect(self):
        if self.arm is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self.arm.disconnect()


class XArmPose:
    """The arm's pose polled at the control rate in its own thread. Each poll is tick n of the schedule (its seq);
    a poll that runs late skips the ticks it missed rather than bursting to catch up, so a slow controller shows
    as a lower rate and counted drops, not as a rate that looks right."""
    kind = "pose"

    def __init__(self, robot: XArmRobot, rate_hz: float):
        self.name, self.robot, self.rate_hz = "pose", robot, rate_hz
        self.n = 0
        self.round_trips_ms: deque = deque(maxlen=500)   # for msbot check: how long the controller takes to answer

    def connect(self, clock: Clock):
        self.clock = clock
        self.t0 = clock.now_ns()
        self.n = 0

    def read(self) -> Frame:
        period = 1e9 / self.rate_hz
        now = self.clock.now_ns()
        due = self.t0 + int(self.n * period)
        if due < now - period:                      # over a period late: poll the newest tick due, at once
            self.n = int((now - self.t0) / period)
            due = self.t0 + int(self.n * period)
        wait = (due - now) / 1e9
        if wait > 0:
            time.sleep(wait)
        seq = self.n
        self.n += 1
        sent = self.clock.now_ns()
        pose = self.robot.position()
        answered = self.clock.now_ns()
        self.round_trips_ms.append((answered - sent) / 1e6)
        return Frame(pose, (sent + answered) // 2, seq=seq)    # the pose is as of some moment of the round trip

    def disconnect(self):
        pass

    def describe(self) -> dict:
        return {"rate_hz": self.rate_hz, "shape": [4], "device": f"xarm {self.robot.ip}"}
