"""Agreement between labellers: every pair of annotators who labelled the same episodes, and each annotator against
each machine source, scored over the episodes both sides labelled (labeler.evaluate's metrics). An annotator's
labels of an episode are their newest human revision of it ("human:NAME"); a source's are its newest revision."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from collector.errors import UserError

from .evaluate import current_stages, score, summarise
from .store import select_rows

MACHINE = ("rule", "llm", "changepoint", "truth")
MATRIX_TAU = "25"   # the F1 drawn in the matrix picture


def labellings(ds, rows) -> dict[str, dict[str, list[int]]]:
    """Labeller -> episode id -> labels in the task's current stages, annotators (sorted) first, then the machine
    sources present (a revision written under stages a proposal replaced is left out)."""
    keep = {r.id: r for r in rows}
    tasks = {}

    def current(rev):
        row = keep[rev.episode_id]
        if row.task not in tasks:
            tasks[row.task] = current_stages(ds, row.task, row.num_stages)
        chain, lo, _ = tasks[row.task]
        return ds.catalog.labels_in(rev, chain=chain) if rev.vocabulary >= lo else None

    humans: dict[str, dict[str, list[int]]] = {}
    for rev in ds.catalog.revisions(source="human"):   # id order: an author's later revision replaces the earlier
        if rev.episode_id in keep and (labels := current(rev)) is not None:
            humans.setdefault(f"human:{rev.author}", {})[rev.episode_id] = labels
    out = {name: humans[name] for name in sorted(humans)}
    for source in MACHINE:
        got = {}
        for rev in ds.catalog.revisions(source=source):
            if rev.episode_id in keep and (labels := current(rev)) is not None:
                got[rev.episode_id] = labels
        if got:
            out[source] = got
    return out


def agreement(ds, episodes=None) -> dict:
    rows = select_rows(ds, episodes)
    order = {r.id: i for i, r in enumerate(rows)}
    sizes = {r.task: current_stages(ds, r.task, r.num_stages)[2] for r in rows}
    stages = {r.id: sizes[r.task] for r in rows}
    lab = labellings(ds, rows)
    annotators = [n for n in lab if n.startswith("human:")]
    if not annotators:
        raise UserError(f"{ds.root}: no human labels{' in these episodes' if episodes else ''}; agreement compares "
                        f"annotators' revisions (label episodes in msbot view)")
    sources = [n for n in lab if n not in annotators]
    cache: dict[tuple[str, str], dict] = {}

    def compare(a: str, b: str) -> dict:
        """a's labels scored against b's over the episodes both labelled, without the per-episode rows."""
        if (a, b) not in cache:
            shared = sorted(set(lab[a]) & set(lab[b]), key=order.get)
            r = summarise([score(lab[a][e], lab[b][e], stages[e], e) for e in shared], a, b)
            cache[a, b] = {k: v for k, v in r.items() if k not in ("rows", "skipped", "fallbacks")}
        return cache[a, b]

    pairs = [{"kind": "annotators", **compare(a, b)}
             for i, a in enumerate(annotators) for b in annotators[i + 1:] if compare(a, b)["episodes"]]
    # a source is scored against the annotator, as `msbot label eval --source S --against human:NAME` does
    pairs += [{"kind": "source", **compare(s, a)} for a in annotators for s in sources if compare(s, a)["episodes"]]
    if not pairs:
        raise UserError(f"{ds.root}: no episode was labelled by two annotators, or by an annotator and a label source")
    names = annotators + sources
    return {"annotators": [{"name": n, "episodes": len(lab[n])} for n in annotators], "sources": sources,
            "pairs": pairs,
            "matrix": {"labellers": names, "metric": f"f1@{MATRIX_TAU}",
                       "values": [[None if a == b or not compare(a, b)["episodes"] else compare(a, b)["f1"][MATRIX_TAU]
                                   for b in names] for a in names],
                       "shared": [[len(lab[a]) if a == b else compare(a, b)["episodes"] for b in names]
                                  for a in names]}}


def png_target(path: str) -> Path:
    """Checked before any scoring, so a bad name fails at once."""
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise UserError(f"--png {path}: the picture is written as PNG; give a name ending in .png")
    if not out.parent.is_dir():
        raise UserError(f"--png {path}: no such directory {out.parent}")
    return out


def draw_matrix(matrix: dict, path: Path):
    """A heatmap of the matrix (row scored against column) with the value and the shared episodes in each cell,
    a title, a colour bar and a legend, written as PNG with OpenCV."""
    import cv2
    names = [n if len(n) <= 24 else n[:23] + "~" for n in matrix["labellers"]]
    values, shared = matrix["values"], matrix["shared"]
    font, aa = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA

    def width(text, scale, thick=1):
        return cv2.getTextSize(text, font, scale, thick)[0][0]

    pad, n, cell_h = 16, len(names), 80
    cell = max(88, max(width(t, 0.5) for t in names) + 14)   # as wide as the longest name above it
    left = max(width(t, 0.5) for t in names) + 2 * pad
    title = f"Label agreement: F1@{MATRIX_TAU} (%)"
    lines = ["row labels scored against the column's as reference, pooled over the episodes both labelled",
             "n: episodes compared (diagonal: episodes labelled); grey: the diagonal, or no episode shared"]
    top, grid_w, grid_h = 96, n * cell, n * cell_h
    bar_x = left + grid_w + 24
    w = max(bar_x + 80, max(width(t, 0.45) for t in lines) + 2 * pad, width(title, 0.75, 2) + 2 * pad)
    h = top + grid_h + pad + 16 * len(lines) + pad
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, title, (pad, 30), font, 0.75, (0, 0, 0), 2, aa)
    for i, t in enumerate(names):   # column names above the grid, row names on the left
        cv2.putText(img, t, (left + i * cell + (cell - width(t, 0.5)) // 2, top - 12), font, 0.5, (0, 0, 0), 1, aa)
        cv2.putText(img, t, (pad, top + i * cell_h + cell_h // 2 + 5), font, 0.5, (0, 0, 0), 1, aa)
    colour = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0]
    for i in range(n):
        for j in range(n):
            x, y, v = left + j * cell, top + i * cell_h, values[i][j]
            bg = (200, 200, 200) if v is None else tuple(int(c) for c in colour[int(round(v * 2.55))])
            cv2.rectangle(img, (x, y), (x + cell, y + cell_h), bg, -1)
            cv2.rectangle(img, (x, y), (x + cell, y + cell_h), (255, 255, 255), 1)
            light = 0.114 * bg[0] + 0.587 * bg[1] + 0.299 * bg[2] > 128   # luma of the BGR colour
            ink = (0, 0, 0) if light else (255, 255, 255)
            big = "-" if v is None else f"{v:.1f}"
            cv2.putText(img, big, (x + (cell - width(big, 0.65, 2)) // 2, y + cell_h // 2 + 2), font, 0.65, ink, 2, aa)
            small = f"n={shared[i][j]}"
            cv2.putText(img, small, (x + (cell - width(small, 0.4)) // 2, y + cell_h // 2 + 22), font, 0.4, ink, 1, aa)
    bar_h = grid_h
    for k in range(bar_h):   # colour bar: 100 at the top, 0 at the bottom
        c = colour[int(round(255 * (1 - k / max(bar_h - 1, 1))))]
        cv2.line(img, (bar_x, top + k), (bar_x + 16, top + k), tuple(int(v) for v in c), 1)
    for v in (0, 25, 50, 75, 100):
        y = top + int(round((1 - v / 100) * (bar_h - 1)))
        cv2.line(img, (bar_x + 16, y), (bar_x + 20, y), (0, 0, 0), 1)
        cv2.putText(img, str(v), (bar_x + 24, y + 5), font, 0.45, (0, 0, 0), 1, aa)
    for i, t in enumerate(lines):
        cv2.putText(img, t, (pad, top + grid_h + pad + 12 + 16 * i), font, 0.45, (60, 60, 60), 1, aa)
    if not cv2.imwrite(str(path), img):
        raise UserError(f"--png {path}: cannot write the picture")
