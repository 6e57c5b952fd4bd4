"""Stage labels as boundaries: boundary k is the first step of stage k+1.

A label revision stores per-step stage indices; labellers produce S-1 boundaries (weakly increasing, within 0..n)
and turn them into per-step indices here, so their labels are monotonic by construction. The viewer edits
boundaries, and the quality flags compare sources by them.
"""
from __future__ import annotations

import numpy as np


def labels_from_boundaries(boundaries, n_steps: int) -> np.ndarray:
    """Per-step stage indices: the stage of step i is the number of boundaries at or before i."""
    b = np.asarray(boundaries, dtype=np.int64)
    if np.any(np.diff(b) < 0):
        raise ValueError(f"boundaries {list(b)} are not in order")
    return np.searchsorted(b, np.arange(n_steps), side="right").astype(np.int64)


def boundaries_from_labels(labels, num_stages: int) -> list[int]:
    """Boundary k = the first step whose stage is above k (n when there is none). For monotonic labels this inverts
    labels_from_boundaries; for others it is where each stage is first passed."""
    lab = np.asarray(labels, dtype=np.int64)
    out = []
    for k in range(num_stages - 1):
        above = np.flatnonzero(lab > k)
        out.append(int(above[0]) if len(above) else len(lab))
    return out
