"""The small protocols every recording backend implements (after LeRobot's Robot and Camera classes).

A Sensor yields Frames: a value (numpy array) stamped on the recorder's one Clock. A Robot takes relative Cartesian
moves at the control rate and may bring sensors of its own (the simulator brings all of them; the xArm its pose).
Backends import their hardware packages lazily, so `import collector.record.devices` never needs them.
"""
from __future__ import annotations

import queue
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from ...errors import UserError
from ..clock import Clock

HARDWARE_EXTRA = "pip install .[hardware]"


class DeviceError(UserError):
    """A device or the package that drives it is missing or failed (one line, names what to do)."""


def require(module: str, package: str):
    """Import a hardware package or fail with the line that says how to get it."""
    import importlib
    try:
        return importlib.import_module(module)
    except ImportError:
        raise DeviceError(f"the {package} package is not installed (install the hardware extra: "
                          f"{HARDWARE_EXTRA})") from None


@dataclass
class Frame:
    value: Any                 # image HxWx3 uint8 RGB, depth HxW uint16 mm, audio int16 1-D, pose [x,y,z,phi]
    t_ns: int                  # capture time on the recorder's clock
    stamp_ns: int | None = None   # the device's own stamp (defaults to t_ns)
    seq: int | None = None     # the device's frame counter: gaps are frames the device dropped
    end: bool = False          # end-of-episode marker (simulated sensors): nothing more for this episode


def next_frame(frames: "queue.Queue", silent: str, timeout_s: float = 2.0) -> Frame:
    """The next frame a device callback queued, or a DeviceError naming what fell silent."""
    try:
        return frames.get(timeout=timeout_s)
    except queue.Empty:
        raise DeviceError(f"{silent} for {timeout_s:g} s") from None


def end_marker(start_ns: int) -> Frame:
    """The end of the episode that began at start_ns (so a late marker never ends the next episode)."""
    return Frame(None, start_ns, end=True)


@runtime_checkable
class Sensor(Protocol):
    name: str          # stream name ("rgb", "depth", "tactile", "audio", "pose")
    kind: str          # episode stream kind: image | depth | audio | pose
    rate_hz: float     # expected units per second: frames, or samples for audio

    def connect(self, clock: Clock) -> None: ...

    def read(self) -> Frame:
        """Block until the next frame; raise on failure (the recorder reports the sensor as dead)."""

    def disconnect(self) -> None: ...

    def describe(self) -> dict:
        """The sensor's configuration for the episode metadata (rate_hz, shape, device...)."""


@dataclass
class StepResult:
    t_ns: int                              # when the move took effect (the action's log time)
    info: dict = field(default_factory=dict)   # truth and scores (simulator), {} on hardware
    done: bool = False                     # the episode cannot go on (simulator terminated or truncated)


@runtime_checkable
class Robot(Protocol):
    name: str            # "sim", "xarm", "synthetic" (stored as the episode's robot)
    realtime: bool       # True: it runs at wall-clock pace and its sensors drop frames rather than wait

    def connect(self, clock: Clock) -> None: ...

    def sensors(self) -> list[Sensor]:
        """The sensors this robot brings (pose, and for the simulator every sense)."""

    def reset(self, seed: int, start_ns: int) -> None:
        """Begin an episode that starts at start_ns on the clock (the recorder is already listening)."""

    def step(self, move: list[float]) -> StepResult:
        """Apply one relative move [dx m, dy m, dz m, dphi rad] (the task spec's Action.move())."""

    def end_episode(self) -> None:
        """The episode is over: the robot's own sensors deliver their last frames, then an END marker."""

    def describe(self) -> dict: ...

    def disconnect(self) -> None: ...
