"""Candidate stage boundaries for the LLM to choose from: where change points would cut.

The change-point labeller's optimal partition cuts an episode into exactly its S stages. Cut into S+1, ..., S+k
segments instead, it also places the cuts it ranks next (a short extra stage, a split that nearly won). The union of
those cuts is a short list of places where the motion changes; the model is shown each with the runs before and
after it and picks the candidate where each stage begins. The S-stage cuts themselves are always among them, so
choosing them reproduces the change-point labels, and a model that reads the task can do better.
"""
from __future__ import annotations

import numpy as np

from .changepoint import ChangepointConfig, cut, motion_kinds, segment_costs


def propose(spec, actions, extra_stages: int = 2, cfg: ChangepointConfig = ChangepointConfig()) -> list[int]:
    """Increasing candidate boundaries (steps in 1..n-1): the union of the optimal cuts into S..S+extra_stages
    segments of the span between the first and the last move (as `changepoint.segment` cuts it)."""
    a = np.asarray(actions, dtype=np.int64)
    n, s = len(a), spec.num_stages
    if s < 2 or n < 2:
        return []
    moving = np.flatnonzero(motion_kinds(spec)[a] != 0)
    lo, hi = (int(moving[0]), int(moving[-1]) + 1) if len(moving) >= s else (0, n)

    def cost_of(grid, c):
        return segment_costs(a[lo:hi], spec, c, grid)
    found: set[int] = set()
    for k in range(s, s + max(0, extra_stages) + 1):
        if hi - lo < k * max(1, cfg.min_size) and k > s:
            break   # too short to cut finer
        found.update(cut(n, k, lo, hi, cost_of, cfg))
    return sorted(b for b in found if 0 < b < n)
