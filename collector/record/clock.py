"""One monotonic clock for every stamp of a recording.

Stamps are monotonic nanoseconds shifted once, at start, onto UNIX time: they never jump when NTP adjusts the wall
clock, yet Foxglove and Rerun show them as dates. Simulated runs pass `sim_time` instead, so that a sim episode's
stamps are its physics time on the same scale.
"""
import time


class Clock:
    def __init__(self):
        self._mono0 = time.monotonic_ns()
        self.epoch_ns = time.time_ns()

    def now_ns(self) -> int:
        return self.epoch_ns + time.monotonic_ns() - self._mono0

    def at(self, sim_seconds: float) -> int:
        """The stamp of a moment `sim_seconds` after the clock started."""
        return self.epoch_ns + int(round(sim_seconds * 1e9))
