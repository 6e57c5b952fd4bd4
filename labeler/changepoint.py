"""The change-point labeler, for tasks without rules: cut each episode into its known number of stages where the
mix of actions and the sensor activity change.

Why exact change-point search rather than a left-to-right HMM: the stages are contiguous, in a known order and of a
known number, so "split the sequence into S pieces with the least within-piece variance" (ruptures' Dynp, exact
dynamic programming, with the number of breakpoints fixed to S-1) already is the left-to-right constraint. An HMM
would need per-stage emission models fitted from labelled episodes, which a task without rules does not have, plus
transition probabilities to tune; the change-point cost has one scale (feature weights) and no training.

Features per control step: the one-hot action, smoothed over a few steps (the policy's intent), and, from the
episode's sensor streams, audio RMS and the mean frame-to-frame intensity change of each image/depth stream
(z-scored, down-weighted; opt-in, for tasks whose actions alone do not show the stages).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from collector import Episode

from .stages import labels_from_boundaries
from .store import load_target, select_rows, store

SENSOR_KINDS = ("audio", "image", "depth")


@dataclass(frozen=True)
class ChangepointConfig:
    smooth_steps: int = 5          # moving-average width over the one-hot actions
    sensor_weight: float = 0.5     # scale of each z-scored sensor feature next to the action features
    sensors: bool = False          # add the sensor features (off by default: on simulated demonstrations they
                                   # lowered accuracy against truth, 99.6% -> 92.5% pouring; see bench/label_report.py)
    min_size: int = 2              # shortest stage, in steps
    max_points: int = 400          # longer episodes are searched on a coarser grid (Dynp is quadratic)

    @property
    def author(self) -> str:
        return "changepoint:dynp-l2" + ("+sensors" if self.sensors else "")


def smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average along axis 0, edges padded with the end values."""
    if width <= 1 or len(x) == 0:
        return x.astype(float)
    pad = width // 2
    xp = np.pad(x.astype(float), ((pad, width - 1 - pad), (0, 0)), mode="edge")
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), xp]), axis=0)
    return (c[width:] - c[:-width]) / width


def action_features(actions: np.ndarray, num_actions: int, width: int) -> np.ndarray:
    onehot = np.eye(num_actions)[np.asarray(actions, dtype=np.int64)]
    return smooth(onehot, width)


def _per_step(t_ns: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of the values whose time falls in each step [edges[k], edges[k+1]); empty steps carry the last value."""
    n = len(edges) - 1
    k = np.searchsorted(edges, t_ns, side="right") - 1
    ok = (k >= 0) & (k < n)
    sums = np.bincount(k[ok], values[ok], minlength=n)
    counts = np.bincount(k[ok], minlength=n)
    out = np.full(n, np.nan)
    out[counts > 0] = sums[counts > 0] / counts[counts > 0]
    for i in range(n):   # forward then backward fill (n is small)
        if np.isnan(out[i]) and i > 0:
            out[i] = out[i - 1]
    first = np.flatnonzero(~np.isnan(out))
    return np.nan_to_num(np.where(np.isnan(out), out[first[0]] if len(first) else 0.0, out))


def _frame_change(samples, kind: str) -> np.ndarray:
    """Mean absolute change from the previous frame, on a reduced image (cheap decode)."""
    prev, out = None, []
    for s in samples:
        m = s.message
        if kind == "image":
            f = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
            f = f.astype(np.float32) if f is not None else prev
        else:
            f = np.frombuffer(m.data, "<u2").reshape(m.height, m.width)[::8, ::8].astype(np.float32)
        out.append(0.0 if prev is None or f is None or f.shape != prev.shape else float(np.abs(f - prev).mean()))
        prev = f
    return np.asarray(out)


def sensor_features(ep: Episode, spec) -> tuple[np.ndarray, list[str]]:
    """Per-step audio RMS and frame change of each sensor stream of the task's modalities present in the file."""
    edges = np.r_[ep.times("action").astype(np.int64), np.int64(ep.end_ns) + 1]
    cols, names = [], []
    for name in spec.modalities:
        if name not in ep.streams or ep.streams[name].kind not in SENSOR_KINDS:
            continue
        kind = ep.streams[name].kind
        samples = ep.read(name)
        if not samples:
            continue
        if kind == "audio":
            vals = np.array([np.sqrt(np.mean(np.square(s.value.astype(np.float64)))) if len(s.value) else 0.0
                             for s in samples])
        else:
            vals = _frame_change(samples, kind)
        t = np.array([s.t_ns for s in samples], dtype=np.int64)
        cols.append(_per_step(t, vals, edges))
        names.append(f"{name}_{'rms' if kind == 'audio' else 'change'}")
    return (np.stack(cols, 1) if cols else np.zeros((len(edges) - 1, 0))), names


def zscore(x: np.ndarray) -> np.ndarray:
    sd = x.std(axis=0)
    return np.where(sd > 0, (x - x.mean(axis=0)) / np.where(sd > 0, sd, 1), 0.0)


def segment(features: np.ndarray, num_stages: int, cfg: ChangepointConfig = ChangepointConfig()) -> list[int]:
    """S-1 boundaries (first step of each later stage) minimising the within-stage squared error."""
    import ruptures as rpt
    n, k = len(features), num_stages - 1
    if n < num_stages:   # fewer steps than stages: one step each, the rest empty at the end
        return [min(i + 1, n) for i in range(k)]
    min_size = cfg.min_size if n >= num_stages * cfg.min_size else 1
    jump = max(1, -(-n // cfg.max_points))
    try:
        bkps = rpt.Dynp(model="l2", min_size=min_size, jump=jump).fit(features).predict(n_bkps=k)
    except rpt.exceptions.BadSegmentationParameters:
        bkps = rpt.Dynp(model="l2", min_size=1, jump=1).fit(features).predict(n_bkps=k)
    return [int(b) for b in bkps[:-1]]


def changepoint_labels(ep: Episode, spec, actions, cfg: ChangepointConfig = ChangepointConfig()):
    feats = [action_features(actions, spec.num_actions, cfg.smooth_steps)]
    names = ["actions"]
    if cfg.sensors:
        sens, sens_names = sensor_features(ep, spec)
        if sens.shape[1] and len(sens) == len(actions):
            feats.append(cfg.sensor_weight * zscore(sens))
            names += sens_names
    bounds = segment(np.hstack(feats), spec.num_stages, cfg)
    info = {"method": "ruptures Dynp, l2 cost", "features": names, "boundaries": bounds,
            "smooth_steps": cfg.smooth_steps, "sensor_weight": cfg.sensor_weight}
    return labels_from_boundaries(bounds, len(actions)), info


def label_dataset(ds, cfg: ChangepointConfig = ChangepointConfig(), episodes=None, spec_override=None,
                  on_progress=None) -> dict:
    rows = select_rows(ds, episodes)
    summary = {"episodes": len(rows), "stored": 0, "unchanged": 0}
    for row in rows:
        target = load_target(ds, row, spec_override)
        with Episode(ds.path_of(row)) as ep:
            labels, info = changepoint_labels(ep, target.spec, target.actions, cfg)
        rev = store(ds, row.id, labels, "changepoint", cfg.author, info)
        summary["stored" if rev else "unchanged"] += 1
        if on_progress:
            on_progress(row)
    return summary
