"""A trained model's per-episode analysis: what it attended to and which stage it believed it was in, per step.

The trainer writes it, the viewer and the Rerun export read it; neither imports the other, so the format lives here.
File: DATASET/analysis/<episode_id>.npz with arrays
  step       int64 [N]      control-step indices the rows belong to (ascending)
  modalities str   [M]      e.g. ("rgb", "audio", "tactile")
  attention  float32 [N×M]  per-modality aggregated cross-attention weight (rows sum to ~1)
  stages     str   [S]      the task's stage names
  gate       float32 [N×S]  the stage gate's softmax scores
  model      str   []       what produced it (checkpoint path or run name)
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserError
from .atomic import write_bytes

ANALYSIS_DIR = "analysis"


@dataclass(frozen=True)
class Analysis:
    episode_id: str
    step: np.ndarray
    modalities: tuple[str, ...]
    attention: np.ndarray
    stages: tuple[str, ...]
    gate: np.ndarray
    model: str = ""


def analysis_path(ds_root: str | Path, episode_id: str) -> Path:
    return Path(ds_root) / ANALYSIS_DIR / f"{episode_id}.npz"


def write_analysis(ds_root: str | Path, episode_id: str, steps, modalities, attention, stages, gate,
                   model: str = "") -> Path:
    """Write (atomically) the analysis of one episode; returns its path."""
    a = Analysis(episode_id, np.asarray(steps, np.int64), tuple(modalities), np.asarray(attention, np.float32),
                 tuple(stages), np.asarray(gate, np.float32), model)
    _validate(a, f"analysis of {episode_id}")
    buf = io.BytesIO()
    np.savez(buf, step=a.step, modalities=np.array(a.modalities), attention=a.attention,
             stages=np.array(a.stages), gate=a.gate, model=np.array(model))
    path = analysis_path(ds_root, episode_id)
    write_bytes(path, buf.getvalue())
    return path


def read_analysis(ds_root: str | Path, episode_id: str) -> Analysis | None:
    """The episode's analysis, or None when no model has analysed it."""
    path = analysis_path(ds_root, episode_id)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            a = Analysis(episode_id, z["step"].astype(np.int64), tuple(str(m) for m in z["modalities"]),
                         z["attention"].astype(np.float32), tuple(str(s) for s in z["stages"]),
                         z["gate"].astype(np.float32), str(z["model"]) if "model" in z else "")
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"{path}: not an analysis file ({type(e).__name__}: {e})") from None
    _validate(a, str(path))
    return a


def _validate(a: Analysis, where: str):
    n = len(a.step)
    if a.attention.shape != (n, len(a.modalities)):
        raise UserError(f"{where}: attention has shape {a.attention.shape}, expected ({n}, {len(a.modalities)})")
    if a.gate.shape != (n, len(a.stages)):
        raise UserError(f"{where}: gate has shape {a.gate.shape}, expected ({n}, {len(a.stages)})")
    if n > 1 and np.any(np.diff(a.step) <= 0):
        raise UserError(f"{where}: step must be strictly ascending")
