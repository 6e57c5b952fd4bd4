"""A synthetic robot and sensors: the paper's sensor set from collector.record.synthetic's pre-rendered pool.

For the recorder benchmark and for dry runs of the recording pipeline (`msbot collect --robot synthetic`): no
physics, but real frame sizes, rates and content, so encoding and writing cost what they cost with the real setup.
Paced (realtime=True), each frame is handed over when it comes due on the clock; unpaced, as fast as it is taken.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from ..clock import Clock
from ..synthetic import AUDIO_CHUNK, AUDIO_RATE, PAPER_SENSORS, SyntheticSource
from .base import Frame, StepResult, end_marker

KINDS = {"rgb": "image", "tactile": "image", "depth": "depth", "audio": "audio", "pose": "pose"}


class _Unpaced:
    """Unpaced sensors run only inside an episode (else they would race ahead of it) and end it with a marker."""

    def _init_episodes(self):
        self._active = threading.Event()
        self._ending = False

    def begin(self, t0_ns: int):
        self.restart(t0_ns)
        self._ending = False
        self._active.set()

    def end(self):
        self._ending = True

    def _gate(self, due_ns: int, horizon) -> Frame | None:
        """Wait until the episode reached the next frame's time; past the episode's end, the end marker."""
        while not self._active.wait(0.1):
            pass
        while horizon() < due_ns:
            if self._ending:
                self._active.clear()
                return end_marker(self.t0_ns)
            time.sleep(0.0005)
        return None


class SyntheticSensor(_Unpaced):
    def __init__(self, name: str, source: SyntheticSource, realtime: bool = True, rate_hz: float | None = None,
                 horizon=None):
        self.name, self.kind, self.source, self.realtime = name, KINDS[name], source, realtime
        self.horizon = horizon    # unpaced: the robot's time; a frame is made only once the episode got that far
        if name == "audio":
            self.rate_hz, self.frame_hz = float(AUDIO_RATE), AUDIO_RATE / AUDIO_CHUNK
        else:
            self.rate_hz = self.frame_hz = float(rate_hz or PAPER_SENSORS[name][0])
        self.t0_ns = 0
        self.n = 0
        self.clock: Clock | None = None
        self._lock = threading.Lock()
        self._init_episodes()

    def connect(self, clock: Clock):
        self.clock = clock
        self.restart(clock.now_ns())

    def restart(self, t0_ns: int):
        with self._lock:
            self.t0_ns, self.n = t0_ns, 0

    def _due(self, n: int) -> int:
        return self.t0_ns + int(n * 1e9 / self.frame_hz)

    def read(self) -> Frame:
        if not self.realtime and (marker := self._gate(self._due(self.n), self.horizon)) is not None:
            return marker
        with self._lock:
            n = self.n
            self.n += 1
            due = self._due(n)
        if self.realtime:
            wait = (due - self.clock.now_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
        return Frame(self.value(n), due, seq=n)

    def value(self, n: int):
        src = self.source
        if self.name == "audio":
            k = (n * AUDIO_CHUNK) % (AUDIO_RATE - AUDIO_CHUNK)
            return src.audio[k:k + AUDIO_CHUNK]
        return getattr(src, self.name)[n % src.pool]

    def disconnect(self):
        pass

    def describe(self) -> dict:
        shapes = {"rgb": (480, 640, 3), "depth": (480, 640), "tactile": (300, 400, 3), "audio": (AUDIO_CHUNK,)}
        d = {"rate_hz": self.rate_hz, "shape": list(shapes[self.name]), "device": "synthetic"}
        if self.name == "audio":
            d["chunks_per_s"] = self.frame_hz
        return d


class PoseSensor(_Unpaced):
    """The robot's pose at the control rate, read from the robot's state (as the xArm backend polls the arm)."""
    kind = "pose"

    def __init__(self, robot: "SyntheticRobot", rate_hz: float):
        self.name, self.robot, self.rate_hz = "pose", robot, rate_hz
        self._init_episodes()

    def connect(self, clock: Clock):
        self.clock = clock
        self.restart(clock.now_ns())

    def restart(self, t0_ns: int):
        self.t0_ns, self.n = t0_ns, 0

    def read(self) -> Frame:
        due = self.t0_ns + int(self.n * 1e9 / self.rate_hz)
        if not self.robot.realtime and (marker := self._gate(due, lambda: self.robot.t_ns)) is not None:
            return marker
        n = self.n
        self.n += 1
        if self.robot.realtime:
            wait = (due - self.clock.now_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
        return Frame(self.robot.pose.copy(), due, seq=n)

    def disconnect(self):
        pass

    def describe(self) -> dict:
        return {"rate_hz": self.rate_hz, "shape": [4], "device": "synthetic"}


class SyntheticRobot:
    """Integrates the relative moves into a pose; brings synthetic sensors for the task's modalities."""
    name = "synthetic"

    def __init__(self, spec, realtime: bool = True, modalities=None, seed: int = 0):
        self.spec, self.realtime = spec, realtime
        self.source = SyntheticSource(seed=seed)
        self._sensors = [SyntheticSensor(m, self.source, realtime, horizon=lambda: self.t_ns) for m in (spec.modalities if modalities is None else modalities)]
        self._sensors.append(PoseSensor(self, spec.control_hz))
        self.pose = np.array([0.0, 0.0, 0.3, 0.0])
        self.t_ns = 0
        self.start_ns = 0
        self.ended = False
        self.clock: Clock | None = None

    def connect(self, clock: Clock):
        self.clock = clock
        for s in self._sensors:
            s.connect(clock)

    def sensors(self):
        return list(self._sensors)

    def reset(self, seed: int, start_ns: int):
        self.pose[:] = (0.0, 0.0, 0.3, 0.0)
        self.start_ns = self.t_ns = start_ns
        self.ended = False
        self.steps = 0
        if not self.realtime:
            for s in self._sensors:
                s.begin(start_ns)

    def step(self, move) -> StepResult:
        if self.realtime:
            t = self.clock.now_ns()
        else:
            t = self.start_ns + int(self.steps * 1e9 / self.spec.control_hz)
        self.pose += np.asarray(move, float)
        self.steps += 1
        self.t_ns = t + int(1e9 / self.spec.control_hz) if not self.realtime else t
        return StepResult(t)

    def end_episode(self):
        self.ended = True
        if not self.realtime:
            for s in self._sensors:
                s.end()

    def describe(self) -> dict:
        return {"backend": "synthetic", "realtime": self.realtime}

    def disconnect(self):
        pass
