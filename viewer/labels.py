"""Stage labels as an annotator edits them: per-step stage indices <-> boundaries, a draft with undo.

A task's stages come in order, so S stages are S-1 boundaries: boundary k is the first step of stage k+1
(n_steps when the episode never reaches it). Editing moves boundaries; saving writes per-step labels.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from collector.format.stages import boundaries_from_labels, labels_from_boundaries


def boundaries_of(labels, num_stages: int) -> tuple[int, ...]:
    """Boundary k = the first step whose stage is above k (labels that go back and forth are read as ordered)."""
    return tuple(np.maximum.accumulate(boundaries_from_labels(labels, num_stages)).tolist()) if num_stages > 1 else ()


def labels_of(boundaries, n_steps: int) -> list[int]:
    return labels_from_boundaries(boundaries, n_steps).tolist()


def disagreements(label_sets) -> np.ndarray:
    """True at every step where the given per-step label sequences do not all agree."""
    rows = [np.asarray(x) for x in label_sets]
    if len(rows) < 2:
        return np.zeros(len(rows[0]) if rows else 0, bool)
    stack = np.stack(rows)
    return np.any(stack != stack[0], axis=0)


@dataclass
class Draft:
    """The boundaries an annotator is editing, the revision they started from, and the undo history."""
    n_steps: int
    num_stages: int
    boundaries: tuple[int, ...]
    base_id: int | None            # newest revision of the episode when the draft was loaded
    seed_id: int | None            # the revision whose labels the draft started from
    history: list[tuple[int, ...]] = field(default_factory=list)
    saved: tuple[int, ...] | None = None
    _merging_until: float = 0.0

    @classmethod
    def start(cls, labels, n_steps: int, num_stages: int, base_id, seed_id) -> "Draft":
        b = boundaries_of(labels, num_stages) if labels is not None else \
            tuple(round(n_steps * (k + 1) / num_stages) for k in range(num_stages - 1))
        return cls(n_steps, num_stages, b, base_id, seed_id, saved=b)

    @property
    def labels(self) -> list[int]:
        return labels_of(self.boundaries, self.n_steps)

    @property
    def dirty(self) -> bool:
        return self.boundaries != self.saved

    def set(self, boundaries, now: float | None = None, merge_s: float = 0.0) -> bool:
        """Replace all boundaries (sorted, clipped to the episode); returns whether anything changed.

        Updates arriving within `merge_s` of each other (one drag of a slider sends many) are one undo step."""
        b = tuple(sorted(min(max(int(x), 0), self.n_steps) for x in boundaries))
        if len(b) != self.num_stages - 1 or b == self.boundaries:
            return False
        merging = now is not None and now < self._merging_until and self.history
        if not merging:
            self.history.append(self.boundaries)
        self._merging_until = now + merge_s if now is not None else 0.0
        self.boundaries = b
        return True

    def move(self, k: int, step: int) -> bool:
        """Move boundary k to `step`, pushing the neighbours along so the stage order is kept."""
        b = list(self.boundaries)
        step = min(max(int(step), 0), self.n_steps)
        b[k] = step
        for j in range(k + 1, len(b)):
            b[j] = max(b[j], step)
        for j in range(k):
            b[j] = min(b[j], step)
        return self.set(b)

    def nearest(self, step: int) -> int:
        """The boundary closest to `step` (what "move the boundary here" means when none is chosen)."""
        return int(np.argmin([abs(x - step) for x in self.boundaries]))

    def undo(self) -> bool:
        if not self.history:
            return False
        self._merging_until = 0.0
        self.boundaries = self.history.pop()
        return True

    def rebase(self, labels, base_id, seed_id):
        """Load newer labels (after a refused save) keeping the annotator's edits one undo away."""
        mine = self.boundaries
        self.base_id, self.seed_id = base_id, seed_id
        new = boundaries_of(labels, self.num_stages) if labels is not None else mine
        self.saved = new
        if new != mine:
            self.history.append(mine)
        self.boundaries = new


def describe_changes(before, after, stages, n_steps: int) -> list[str]:
    """The draft's differences from the revision it started from, one line per moved boundary, then the number of
    steps whose stage changes (what an annotator checks before saving)."""
    if before is None:
        return ["new labels (no revision to start from)"]
    lines = []
    for k, (a, b) in enumerate(zip(before, after)):
        if a != b:
            lines.append(f"boundary {k + 1} ({stages[k]} > {stages[k + 1]}): step {a} → {b} ({b - a:+d})")
    if lines:
        changed = int((np.asarray(labels_of(before, n_steps)) != np.asarray(labels_of(after, n_steps))).sum())
        lines.append(f"{changed} of {n_steps} steps change stage")
    return lines
