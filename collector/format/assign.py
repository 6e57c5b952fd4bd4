"""Annotators' queues: who labels which episode, with a share given to two annotators so their agreement can be
measured, and how far each has got.

An assignment round is one append-only catalog write (op "assign"); a later round that names an episode replaces
that episode's annotators, so re-assigning never rewrites history. An annotator's work on an episode is done when
they saved a human revision of it or reviewed it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UserError


def plan(episode_ids: list[str], annotators: list[str], overlap: float, seed: int = 0) -> list[tuple[str, str]]:
    """(episode, annotator) pairs: every episode to one annotator, a share `overlap` of them to two, loads balanced
    (each episode goes to the least-loaded annotators; the overlap episodes are drawn at random with `seed`)."""
    names = [a.strip() for a in annotators]
    if not names or any(not a for a in names):
        raise UserError("--annotators: give comma-separated names, e.g. --annotators alice,bob")
    if len(set(names)) != len(names):
        raise UserError(f"--annotators: a name is given twice ({', '.join(names)})")
    if not 0 <= overlap <= 1:
        raise UserError(f"--overlap: {overlap} is not a share between 0 and 1")
    if overlap > 0 and len(names) < 2:
        raise UserError("--overlap needs at least two annotators")
    n_double = round(overlap * len(episode_ids))
    double = set(np.random.default_rng(seed).choice(len(episode_ids), n_double, replace=False).tolist()) \
        if n_double else set()
    load = {a: 0 for a in names}
    pairs = []
    for i, eid in enumerate(episode_ids):
        for who in sorted(names, key=lambda a: (load[a], names.index(a)))[:2 if i in double else 1]:
            load[who] += 1
            pairs.append((eid, who))
    return pairs


@dataclass(frozen=True)
class Progress:
    annotator: str
    assigned: int
    done: int
    shared: int          # of the assigned, how many another annotator also has (the agreement sample)

    @property
    def left(self) -> int:
        return self.assigned - self.done


def queue(catalog, annotator: str, order: list[str] | None = None) -> list[tuple[str, bool]]:
    """The annotator's episodes, (id, done), in `order` (default: recording order), the ones left to do first."""
    assigned = catalog.assignments()
    done = catalog.human_authors()
    ids = order if order is not None else [e.id for e in catalog.episodes()]
    mine = [(eid, annotator in done.get(eid, ())) for eid in ids if annotator in assigned.get(eid, ())]
    return [x for x in mine if not x[1]] + [x for x in mine if x[1]]


def progress(catalog) -> list[Progress]:
    """Per annotator with a queue: assigned, done and shared episodes."""
    return tally(catalog.assignments(), catalog.human_authors())


def tally(assigned: dict[str, list[str]], done: dict[str, set[str]]) -> list[Progress]:
    """`progress` from the catalog's assignments and human authors, already read."""
    out: dict[str, list[int]] = {}
    for eid, names in assigned.items():
        for who in names:
            row = out.setdefault(who, [0, 0, 0])
            row[0] += 1
            row[1] += who in done.get(eid, ())
            row[2] += len(names) > 1
    return [Progress(who, *row) for who, row in sorted(out.items())]
