"""Run-length encoding of per-step symbol sequences as the paper's `[name*num, ...]` text.

A sequence is any per-step symbol: a task's named actions, or the motion primitives of a task whose actions are
continuous vectors (collector.format.primitives.Primitives): one id per step, and the name of each id. A run is a
maximal stretch of one repeated symbol. The compressed sequence lets a language model point at stage boundaries by
run index instead of counting hundreds of steps (the paper's 95.68% -> 99.65%).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from collector.errors import UserError


@dataclass(frozen=True)
class Run:
    symbol: int   # symbol id
    count: int    # how many steps in a row
    start: int    # index of the run's first step


def encode(ids, cuts=()) -> list[Run]:
    """The runs of a symbol-id sequence. Steps in `cuts` always start a new run (used to keep an example's stage
    boundaries on run starts)."""
    a = np.asarray(ids, dtype=np.int64)
    if len(a) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, a[1:] != a[:-1]])
    cuts = [c for c in cuts if 0 < c < len(a)]
    starts = np.union1d(starts, np.asarray(cuts, dtype=np.int64))
    counts = np.diff(np.r_[starts, len(a)])
    return [Run(int(a[s]), int(c), int(s)) for s, c in zip(starts, counts)]


def decode(runs) -> np.ndarray:
    """The symbol ids the runs stand for."""
    if not runs:
        return np.zeros(0, np.int64)
    return np.repeat([r.symbol for r in runs], [r.count for r in runs]).astype(np.int64)


def run_starts(runs, n_steps: int) -> np.ndarray:
    """Step index of each run's start, plus n_steps for "after the last run"."""
    return np.array([r.start for r in runs] + [n_steps], dtype=np.int64)


def run_text(run: Run, names) -> str:
    return f"{names[run.symbol]}*{run.count}"


def format_runs(runs, names, numbered: bool = False) -> str:
    """`[x-*12, hold*3, ...]` with the symbols' names (`[0:x-*12, 1:hold*3, ...]` when numbered)."""
    return _bracket([run_text(r, names) for r in runs], numbered)


def format_steps(ids, names, numbered: bool = False) -> str:
    """The uncompressed sequence: one name per step."""
    return _bracket([names[int(a)] for a in ids], numbered)


def _bracket(items, numbered: bool) -> str:
    if numbered:
        items = [f"{i}:{x}" for i, x in enumerate(items)]
    return "[" + ", ".join(items) + "]"


_ITEM = re.compile(r"^(?:(\d+):)?(.+?)(?:\*(\d+))?$")


def parse_runs(text: str, names) -> list[Run]:
    """Read `[name*num, ...]` (or plain names, numbered or not) back into runs; adjacent equal items merge."""
    body = text.strip()
    if not (body.startswith("[") and body.endswith("]")):
        raise UserError(f"action sequence {text[:40]!r}: expected [action*num, ...]")
    body = body[1:-1].strip()
    ids = {name: i for i, name in enumerate(names)}
    out: list[Run] = []
    step = 0
    for item in ([x.strip() for x in body.split(",")] if body else []):
        m = _ITEM.match(item)
        name, count = (m.group(2), int(m.group(3) or 1)) if m else (item, 1)
        if name not in ids:
            raise UserError(f"action sequence: unknown action {name!r} (known: {', '.join(names)})")
        if count < 1:
            raise UserError(f"action sequence: {item!r} repeats an action {count} times")
        if out and out[-1].symbol == ids[name]:
            last = out.pop()
            out.append(Run(last.symbol, last.count + count, last.start))
        else:
            out.append(Run(ids[name], count, step))
        step += count
    return out
