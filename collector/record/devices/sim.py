"""The simulator as a Robot whose sensors are its rendered streams.

Each step renders 0.2 s of every sense; the samples are handed to one small feed per stream, which that stream's
sensor thread reads. At wall-clock pace (keyboard teleop) a sensor hands a sample over only when its stamp comes
due, so the simulator behaves like live hardware; at full speed (scripted) the feeds block the simulator instead.
"""
from __future__ import annotations

import queue
import time

from ..clock import Clock
from .base import Frame, StepResult, end_marker

KINDS = {"rgb": "image", "tactile": "image", "depth": "depth", "audio": "audio", "pose": "pose"}


class SimSensor:
    def __init__(self, name: str, info, control_hz: float, realtime: bool):
        self.name, self.kind, self.rate_hz = name, KINDS.get(info.kind, info.kind), float(info.rate_hz)
        self.info, self.control_hz, self.realtime = info, control_hz, realtime
        per_step = 1 if name == "audio" else max(1, round(self.rate_hz / control_hz))
        self.feed: queue.Queue = queue.Queue(maxsize=2 * per_step + 1)   # under half a second: stalls stay visible
        self.clock: Clock | None = None

    def connect(self, clock: Clock):
        self.clock = clock

    def push(self, frame: Frame):
        self.feed.put(frame)

    def read(self) -> Frame:
        frame = self.feed.get()
        if self.realtime and not frame.end:
            wait = (frame.t_ns - self.clock.now_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
        return frame

    def disconnect(self):
        try:
            self.feed.put_nowait(end_marker(-1))   # wakes a blocked read at session end
        except queue.Full:
            pass

    def describe(self) -> dict:
        d = {"rate_hz": self.rate_hz, "shape": list(self.info.shape), "dtype": str(self.info.dtype),
             "device": "simulator"}
        if self.name == "audio":
            d["chunks_per_s"] = self.control_hz
        return d


class SimRobot:
    name = "sim"

    def __init__(self, spec, params: dict, sim_params: dict | None = None, realtime: bool = False):
        try:
            import sim
        except ImportError:
            from .base import DeviceError
            raise DeviceError("the simulator package `sim` is not importable (reinstall: pip install -e .)") from None
        self.spec, self.realtime = spec, realtime
        self.sim_params = dict(sim_params or {})
        try:
            self.env = sim.make(spec.sim or spec.name, **params, **self.sim_params)
        except (TypeError, ValueError) as e:
            from ...errors import UserError
            raise UserError(f"simulator: {e}") from None
        self._sensors = {name: SimSensor(name, info, spec.control_hz, realtime) for name, info in self.env.streams.items()}
        self.start_ns = 0
        self.obs: dict = {}
        self.info: dict = {"truth": {}}

    def connect(self, clock: Clock):
        for s in self._sensors.values():
            s.connect(clock)

    def sensors(self):
        return list(self._sensors.values())

    def _push(self, obs):
        items = sorted(((t, name, v) for name, samples in obs["samples"].items() for t, v in samples),
                       key=lambda x: x[0])
        for t, name, value in items:
            if name in self._sensors:
                self._sensors[name].push(Frame(value, self.start_ns + int(round(t * 1e9)), int(round(t * 1e9))))

    def reset(self, seed: int, start_ns: int):
        self.start_ns = start_ns
        self.obs = self.env.reset(seed)
        self.info = self.env.info() if hasattr(self.env, "info") else {"truth": {}}
        self._push(self.obs)

    def expert(self, seed: int):
        return self.env.expert(seed)

    def step(self, move) -> StepResult:
        import numpy as np
        t = self.obs["t"]
        self.obs, _, terminated, truncated, self.info = self.env.step(np.asarray(move, float))
        self._push(self.obs)
        return StepResult(self.start_ns + int(round(t * 1e9)), self.info, bool(terminated or truncated))

    def end_episode(self):
        for s in self._sensors.values():
            s.push(end_marker(self.start_ns))

    def describe(self) -> dict:
        return {"backend": "sim", "sim_task": self.spec.sim or self.spec.name, "sim_params": self.sim_params,
                "realtime": self.realtime}

    def disconnect(self):
        self.env.close()
