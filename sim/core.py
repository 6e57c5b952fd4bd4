"""Shared env machinery: sensor configuration, the per-stream sample clock, and the step loop."""
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .sensors import AudioSynth, Tactile

PHYSICS_HZ = 240          # physics substeps per sim second; sensor rates dividing it are sampled exactly
CONTROL_HZ = 5.0


class StreamInfo(NamedTuple):
    rate_hz: float        # frames per second; for audio the sample rate (chunks arrive once per step)
    kind: str             # "rgb" | "depth" | "tactile" | "audio" | "pose"
    shape: tuple          # one sample's shape; audio chunks are (None,): variable length
    dtype: np.dtype


@dataclass
class SensorConfig:
    enabled: tuple | None = None       # None: the task's default senses; () renders nothing (fast physics-only runs)
    rgb_hz: float = 30.0
    rgb_size: tuple = (640, 480)       # (width, height) as cameras quote it
    depth_hz: float = 30.0
    depth_size: tuple = (640, 480)
    tactile_hz: float = 15.0
    tactile_size: tuple = (400, 300)
    audio_hz: int = 44100
    pose_hz: float = 5.0
    rgb_noise: float = 2.0             # pixel noise std (intensity levels)
    depth_noise_mm: float = 1.0
    tactile_noise: float = 1.5
    audio_noise: float = 0.004         # background noise std, fraction of full scale
    audio_gain: float = 1.0


class Env:
    """Gymnasium-style base: subclasses build the physics and render each sense from it."""
    control_hz = CONTROL_HZ
    default_senses: tuple = ()
    step_sizes = np.zeros(4)           # official code's step per sign, [dx m, dy m, dz m, dphi rad]
    substeps = int(PHYSICS_HZ / CONTROL_HZ)

    def __init__(self, cfg, sensors: SensorConfig):
        if cfg.distractor not in (None, "color", "clutter"):
            raise ValueError(f"unknown distractor {cfg.distractor!r}")
        self.cfg, self.sensors = cfg, sensors
        s = sensors
        senses = self.default_senses if s.enabled is None else tuple(s.enabled)
        known = {"rgb": StreamInfo(s.rgb_hz, "rgb", (s.rgb_size[1], s.rgb_size[0], 3), np.dtype(np.uint8)),
                 "depth": StreamInfo(s.depth_hz, "depth", (s.depth_size[1], s.depth_size[0]), np.dtype(np.uint16)),
                 "tactile": StreamInfo(s.tactile_hz, "tactile", (s.tactile_size[1], s.tactile_size[0], 3),
                                       np.dtype(np.uint8)),
                 "audio": StreamInfo(float(s.audio_hz), "audio", (None,), np.dtype(np.int16)),
                 "pose": StreamInfo(s.pose_hz, "pose", (4,), np.dtype(np.float64))}
        bad = set(senses) - set(known)
        if bad:
            raise ValueError(f"unknown sensor(s) {sorted(bad)}; choose from {sorted(known)}")
        self.streams = {k: known[k] for k in senses}
        # step_scale: one factor for every axis or one per axis (x, y, z, phi)
        self.scale = np.broadcast_to(np.asarray(cfg.step_scale, float), (4,)).copy()
        self.tactile = Tactile(s.tactile_size, s.tactile_noise) if "tactile" in self.streams else None
        self.audio = None

    # ---- public API -------------------------------------------------------------------------------------------
    @classmethod
    def default_steps(cls) -> dict:
        return {name: signs * cls.step_sizes for name, signs in cls.sign_patterns().items()}

    @classmethod
    def sign_patterns(cls) -> dict:
        pats = {"hold": np.zeros(4)}
        for i, axis in enumerate("xyzφ"):
            for sign in (1, -1):
                v = np.zeros(4); v[i] = sign
                pats[("+" if sign > 0 else "-") + ("phi" if axis == "φ" else axis)] = v
        return {k: v for k, v in pats.items() if k in cls.action_names}

    def move_for(self, signs) -> np.ndarray:
        return np.asarray(signs, float) * self.step_sizes

    def reset(self, seed: int):
        ss = np.random.SeedSequence(seed)
        # separate streams so that, e.g., extra impacts (audio draws) never shift the camera noise
        self.rng, self.rng_cam, self.rng_audio, self.rng_touch = (np.random.default_rng(s) for s in ss.spawn(4))
        self.tick, self.events, self.fired = 0, [], {}
        self._next = {k: 0 for k in self.streams}
        if "audio" in self.streams:
            s = self.sensors
            self.audio = AudioSynth(s.audio_hz, PHYSICS_HZ, s.audio_noise, s.audio_gain, self.rng_audio)
        self._build()
        samples = {k: [] for k in self.streams}
        self._capture(samples)
        if self.audio:
            samples["audio"] = [(0.0, self.audio.first_sample())]
        return {"t": 0.0, "samples": samples}

    def step(self, move):
        move = np.asarray(move, float).reshape(4) * self.scale
        self.events = []
        self._command(move)
        samples = {k: [] for k in self.streams}
        t0 = self.tick / PHYSICS_HZ
        for _ in range(self.substeps):
            self._substep(1.0 / PHYSICS_HZ)
            self.tick += 1
            self._capture(samples)
        if self.audio:
            samples["audio"] = [(t0 + 1.0 / self.sensors.audio_hz, self.audio.chunk(self.tick))]
        t = self.tick / PHYSICS_HZ
        info = self._info()
        info["truth"]["events"] = sorted(self.events, key=lambda e: e[1])
        terminated = self._terminated()
        truncated = t >= self.cfg.max_seconds - 1e-9
        return {"t": t, "samples": samples}, float(terminated and info["success"]), terminated, truncated, info

    def render(self, stream: str):
        """Render one sample of a stream from the current state (also used by the sample clock)."""
        return {"rgb": self._rgb, "depth": self._depth, "tactile": self._touch, "pose": self._pose}[stream]()

    def info(self) -> dict:
        """Truth and scores for the current state (the same dict step() returns)."""
        return self._info()

    def close(self):
        self.space = None

    # ---- internals ----------------------------------------------------------------------------------------------
    def _capture(self, samples):
        t = self.tick / PHYSICS_HZ
        for k, info in self.streams.items():
            if k == "audio":
                continue
            n = self._next[k]
            if n * PHYSICS_HZ <= self.tick * info.rate_hz + 1e-6:   # sample n is due at n / rate seconds
                samples[k].append((t, self.render(k)))
                while self._next[k] * PHYSICS_HZ <= self.tick * info.rate_hz + 1e-6:
                    self._next[k] += 1

    def _event(self, name, t=None):
        if name not in self.fired:   # each truth event fires once per episode
            self.fired[name] = self.tick / PHYSICS_HZ if t is None else t
            self.events.append((name, self.fired[name]))

    def _touch(self):
        return self.tactile.render(*self._contact(), self.rng_touch)

    def _pose(self):
        return np.array(self._pose_vec(), dtype=np.float64)
