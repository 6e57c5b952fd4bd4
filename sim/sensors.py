"""Sense renderers shared by the tasks: side camera view, sound from impacts, GelSight-like touch."""
import cv2
import numpy as np


class View:
    """Side camera: world centimetres (x right, z up) -> pixels, with a per-frame noise bank."""

    def __init__(self, size, x_range, z_low, noise, dtype=np.uint8, channels=3, bank=6):
        self.w, self.h = size
        self.ppc = self.w / (x_range[1] - x_range[0])
        self.x0, self.z0 = x_range[0], z_low
        shape = (self.h, self.w, channels) if channels > 1 else (self.h, self.w)
        # noise drawn once per env, picked per frame: per-frame Gaussian draws would cost more than the drawing
        r = np.random.default_rng(12345).normal(0, noise, (bank,) + shape) if noise > 0 else None
        self.noise = None if r is None else [(np.clip(n, 0, None).round().astype(dtype),
                                              np.clip(-n, 0, None).round().astype(dtype)) for n in r]
        self.buf = np.zeros(shape, dtype)

    def px(self, pts, scale=1.0, about=(0.0, 0.0)):
        """Pixel coordinates (int32, for cv2) of world points; scale shrinks about a point (perspective)."""
        p = (np.asarray(pts, float) - about) * scale + about
        return np.stack([(p[..., 0] - self.x0) * self.ppc, self.h - (p[..., 1] - self.z0) * self.ppc],
                        -1).round().astype(np.int32)

    def finish(self, rng):
        out = self.buf.copy()
        if self.noise is not None:
            pos, neg = self.noise[rng.integers(len(self.noise))]
            cv2.add(out, pos, out)
            cv2.subtract(out, neg, out)
        return out


def box(cx, cz, w, h, angle=0.0, pivot=None):
    """Corners of a w x h rectangle centred at (cx, cz), rotated by angle (rad) about pivot (default: centre)."""
    pts = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]) + (cx, cz)
    if angle:
        px, pz = pivot if pivot is not None else (cx, cz)
        c, s = np.cos(angle), np.sin(angle)
        d = pts - (px, pz)
        pts = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], 1) + (px, pz)
    return pts


class AudioSynth:
    """Mono sound: each impact is a damped modal click (pitch from the surface) added at its physics tick."""

    def __init__(self, sr, physics_hz, noise, gain, rng, click_s=0.03):
        self.sr, self.per_tick, self.noise, self.gain, self.rng = sr, sr / physics_hz, noise, gain, rng
        self.t = np.arange(int(click_s * sr)) / sr
        self.tail = np.zeros(len(self.t), np.float32)
        self.pending, self.bank, self.done = [], {}, 0

    def hit(self, tick, impulse, freq):
        self.pending.append((tick, impulse, freq))

    def _click(self, freq):
        f = int(round(freq / 20.0)) * 20           # cache templates on a 20 Hz grid
        if f not in self.bank:
            tau = 0.002 + 6.0 / f                  # higher modes ring shorter, like a struck shell
            t = self.t
            x = (np.sin(2 * np.pi * f * t) * np.exp(-t / tau) + 0.5 * np.sin(2 * np.pi * 2.76 * f * t)
                 * np.exp(-t / (0.6 * tau)) + 0.25 * np.sin(2 * np.pi * 5.4 * f * t) * np.exp(-t / (0.35 * tau)))
            self.bank[f] = (x / np.abs(x).max()).astype(np.float32)
        return self.bank[f]

    def first_sample(self):
        self.done, self.pending = 1, []
        return self._pcm(self.rng.normal(0, self.noise, 1))

    def chunk(self, tick):
        end = int(round(tick * self.per_tick)) + 1     # samples up to and including the one at this tick
        n, L = end - self.done, len(self.t)
        buf = np.zeros(n + L, np.float32)
        buf[:L] += self.tail
        jitter = self.rng.normal(1.0, 0.04, len(self.pending))
        for (tk, amp, freq), j in zip(self.pending, jitter):
            i = max(0, int(round(tk * self.per_tick)) - self.done)
            buf[i:i + L] += amp * self._click(freq * j)
        self.pending = []
        self.tail, self.done = buf[n:].copy(), end
        return self._pcm(buf[:n] + self.rng.normal(0, self.noise, n))

    def _pcm(self, x):
        return (np.clip(x * self.gain, -1, 1) * 32767).astype(np.int16)


class Tactile:
    """GelSight-like image: a gel height map lit by red, green and blue lights, plus a marker grid moved by shear.

    Shading runs on a coarse grid and is upsampled: the gel's deformation is smooth, so nothing is lost."""

    def __init__(self, size, noise, low=(80, 60), grid=(9, 7)):
        self.w, self.h = size
        lw, lh = low
        self.yy, self.xx = np.mgrid[-1:1:lh * 1j, -1:1:lw * 1j]
        az = np.deg2rad([90, 210, 330])
        self.lights = np.stack([np.cos(az), np.sin(az), np.ones(3)], 1) / np.sqrt(2)   # 45 deg elevation
        self.colors = np.eye(3, dtype=np.float32) * 180.0                               # red, green, blue lights
        gx, gy = np.meshgrid(np.linspace(-0.8, 0.8, grid[0]), np.linspace(-0.75, 0.75, grid[1]))
        self.markers = np.stack([gx.ravel(), gy.ravel()], 1)
        self.noise = noise

    def band(self, cx=0.0, width=0.35, depth=1.0, slope=0.0):
        """Height map (mm-like units) of a cylinder pressed along the vertical axis; slope tilts the pressure."""
        along = np.clip(1.0 - (np.abs(self.yy) / 0.85) ** 6, 0, 1)
        return depth * np.exp(-((self.xx - cx) / width) ** 2) * along * np.clip(1 + slope * self.yy, 0, 2)

    def render(self, height, shear, torsion, rng):
        """height: coarse map; shear: (dx, dy) marker shift in gel units; torsion: in-plane rotation (rad)."""
        gy, gx = np.gradient(height * 12.0)
        n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        light = np.clip(n @ self.lights.T, 0, None) - self.lights[:, 2]              # 0 on flat gel
        img = np.clip(150.0 + light @ self.colors - 30.0 * height[..., None], 0, 255).astype(np.uint8)
        img = cv2.resize(img, (self.w, self.h), interpolation=cv2.INTER_LINEAR)
        # markers move with the gel where it is gripped, less at the edges
        m = self.markers
        hi = np.clip(((m + 1) / 2 * (np.array(height.shape[::-1]) - 1)).round().astype(int), 0, None)
        weight = 0.25 + 0.75 * np.clip(height[hi[:, 1], hi[:, 0]] / max(height.max(), 1e-6), 0, 1)
        c, s = np.cos(torsion), np.sin(torsion)
        rot = np.stack([c * m[:, 0] - s * m[:, 1], s * m[:, 0] + c * m[:, 1]], 1) - m
        p = m + (np.asarray(shear) + rot) * weight[:, None] + rng.normal(0, 0.004, m.shape)
        pix = np.stack([(p[:, 0] + 1) / 2 * self.w, (p[:, 1] + 1) / 2 * self.h], 1).round().astype(int)
        r = max(2, self.w // 80)
        for x, y in pix:
            cv2.circle(img, (int(x), int(y)), r, (25, 25, 30), -1, cv2.LINE_AA)
        if self.noise > 0:   # illumination flicker
            img = cv2.convertScaleAbs(img, alpha=1.0, beta=float(rng.normal(0, self.noise)))
        return img
