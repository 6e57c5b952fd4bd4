"""Tables that fit the terminal (rich): every cell keeps its words whole (a long cell wraps between words, never
ends in "…"), and where the columns do not all fit, the least important are left out and a line under the table
names them. Every command that prints a table prints it through here; `--json` carries everything."""
from __future__ import annotations

import os
from dataclasses import dataclass

from rich.console import Console
from rich.measure import Measurement
from rich.table import Table

PIPED_WIDTH = 160   # into a file or a pipe, with no COLUMNS to say a width: wide, so nothing is left out


def console(stderr: bool = False) -> Console:
    """A console as wide as the terminal (or COLUMNS, where set); into a file or a pipe, PIPED_WIDTH."""
    c = Console(stderr=stderr)
    if not c.is_terminal and not os.environ.get("COLUMNS", "").isdigit():
        return Console(stderr=stderr, width=PIPED_WIDTH)
    return c


@dataclass(frozen=True)
class Col:
    """A column: its header, alignment, and when it goes: `drop` 0 is always shown; where the terminal is too
    narrow, the column with the highest `drop` goes first."""
    header: str
    justify: str = "left"
    drop: int = 0


class FitTable:
    """Rows of text (rich markup allowed) under columns chosen, at print time, by the width they get."""

    def __init__(self, *columns: Col, **table_options):
        self.columns, self.options = list(columns), table_options
        self.rows: list[tuple[str, ...] | None] = []   # None: a section line

    def add_row(self, *cells: str):
        if len(cells) != len(self.columns):
            raise ValueError(f"{len(cells)} cells for {len(self.columns)} columns")
        self.rows.append(tuple(cells))

    def add_section(self):
        self.rows.append(None)

    def print(self, c: Console):
        table, left_out = self.fitted(c)
        c.print(table)
        if left_out:
            c.print(f"(left out at {c.width} columns: {', '.join(left_out)}; a wider terminal or --json shows them)",
                    highlight=False, markup=False, style="dim")

    def fitted(self, c: Console) -> tuple[Table, list[str]]:
        """The table for c's width and the headers of the columns left out."""
        shown = list(range(len(self.columns)))
        going = sorted((k for k, col in enumerate(self.columns) if col.drop), key=lambda k: -self.columns[k].drop)
        while True:
            table, lo, hi = self._build(c, shown)
            wide = Measurement.get(c, c.options.update_width(10 ** 6), table)
            if wide.minimum <= c.width or not going:
                break
            shown.remove(going.pop(0))
        extra = wide.minimum - sum(lo)   # borders and padding
        if wide.maximum > c.width:       # wrap the long cells, each column as wide as its longest word if it can be
            table, _, _ = self._build(c, shown, _share(lo, hi, c.width - extra))
        return table, [self.columns[k].header for k in range(len(self.columns)) if k not in shown]

    def _build(self, c: Console, shown: list[int], widths: list[int] | None = None):
        table = Table(**self.options)
        for i, k in enumerate(shown):
            col = self.columns[k]
            table.add_column(col.header, justify=col.justify, overflow="fold",
                             width=None if widths is None else widths[i])
        for row in self.rows:
            if row is None:
                table.add_section()
            else:
                table.add_row(*(row[k] for k in shown))
        lo, hi = [], []
        wide = c.options.update_width(10 ** 6)
        for k in shown:
            cells = [self.columns[k].header, *(row[k] for row in self.rows if row is not None)]
            sizes = [Measurement.get(c, wide, cell) for cell in cells]
            lo.append(max(s.minimum for s in sizes))
            hi.append(max(s.maximum for s in sizes))
        return table, lo, hi


def _share(lo: list[int], hi: list[int], room: int) -> list[int]:
    """Column widths within `room`: each its longest word, the rest shared in proportion to what each would take
    more (never more than its longest line). Where even the longest words do not fit, the widest columns give up
    width (their long words fold onto the next line), so short values such as numbers stay whole."""
    spare, want = room - sum(lo), [h - m for m, h in zip(lo, hi)]
    if spare < 0:
        widths = list(lo)
        for _ in range(-spare):
            widest = max(range(len(widths)), key=lambda k: widths[k])
            if widths[widest] <= 8:
                break
            widths[widest] -= 1
        return widths
    if not sum(want):
        return list(lo)
    widths = [m + spare * w // sum(want) for m, w in zip(lo, want)]
    for k in sorted(range(len(widths)), key=lambda k: widths[k] - hi[k]):   # the rounding's leftover
        if sum(widths) < room and widths[k] < hi[k]:
            widths[k] += 1
    return widths
