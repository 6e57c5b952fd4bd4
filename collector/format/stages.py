"""Stage labels as boundaries: boundary k is the first step of stage k+1.

A label revision stores per-step stage indices; labellers produce S-1 boundaries (weakly increasing, within 0..n)
and turn them into per-step indices here, so their labels are monotonic by construction. The viewer edits
boundaries, and the quality flags compare sources by them.
"""
from __future__ import annotations

import numpy as np

from .primitives import STILL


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


def rule_boundaries(spec, primitives, rules: str | None = None) -> tuple[list[int], list[str], int]:
    """Where a spec's rule set puts the stage boundaries in a sequence of motion primitives (a Primitives, or its
    ids; for a spec of named actions the action ids): (boundaries, the stages whose boundary was not found (put at
    the end), leading hold steps trimmed before the search). Boundary k is the first (or last) step at or after
    boundary k-1 -- or, with `after`, after the first run of those primitives there -- whose primitive is one of the
    rule's, plus its offset. The labeler stores these; a policy tracks its own stage with them (trainer/infer.py:
    the stage of the actions so far)."""
    rs = spec.rule_set(rules)
    voc = spec.vocabulary
    a = np.asarray(getattr(primitives, "ids", primitives), dtype=np.int64)
    n = len(a)
    start = 0
    if rs.trim_leading_holds:   # the leading holds with index <= N (the official code's cleanup)
        hold = spec.hold.id if spec.discrete else voc.id(STILL)
        head = a[: rs.trim_leading_holds + 1] != hold
        start = int(np.argmax(head)) if head.any() else len(head)
    prev, bounds, missing = start, [], []
    for b in rs.boundaries:
        lo = prev
        if b.after:
            lo = _after_first_run(a, prev, [voc.id(p) for p in b.after])
        hits = np.flatnonzero(np.isin(a[lo:], [voc.id(p) for p in b.primitives])) if lo < n else []
        if len(hits) == 0:
            missing.append(b.enters)
            at = n
        else:
            at = min(max(lo + int(hits[0] if b.at == "first" else hits[-1]) + b.offset, prev), n)
        bounds.append(at)
        prev = at
    return bounds, missing, start


def _after_first_run(a: np.ndarray, lo: int, ids) -> int:
    """The first step after the first run (at or after lo) of any of ids; len(a) when there is none."""
    inside = np.isin(a[lo:], ids)
    if not inside.any():
        return len(a)
    first = int(np.argmax(inside))
    out = np.flatnonzero(~inside[first:])
    return lo + first + (int(out[0]) if len(out) else len(inside) - first)
