"""uPlot charts over control steps: actions, stage labels per source, vectors (a continuous action, the state, a
wrench), the model's attention and gate scores.

uPlot draws lines between every pair of points (NaN gaps are bridged) and takes no JavaScript callbacks from Python,
so categorical rows are drawn as filled series: for row r and category c the series is r+h where the row shows c
and r-h elsewhere, filled down to r-h. Every category of a row gets its own colour; the rows stack like a piano roll.

A vector chart draws each element scaled to its own range over the episode (0 at its minimum, 1 at its maximum; the
legend gives the range and unit): a joint-space arm mixes degrees, radians and a gripper's percent, and what an
annotator looks for is when each element moves, not its size next to the others. One chart holds up to 34 lines
(a humanoid) this way; colours repeat after 20, dashed. The gripper, where the spec names it, is drawn thicker.
"""
from __future__ import annotations

import numpy as np

STAGE_COLOURS = ("#4e79a7", "#f28e2b", "#59a14f", "#b07aa1", "#edc948", "#76b7b2", "#ff9da7", "#9c755f")
ACTION_COLOURS = ("#e15759", "#4e79a7", "#59a14f", "#f28e2b", "#b07aa1", "#76b7b2", "#9c755f", "#bab0ac",
                  "#edc948", "#ff9da7")
VECTOR_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                  "#bcbd22", "#17becf", "#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94",
                  "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5")
MODALITY_COLOURS = {"rgb": "#e15759", "depth": "#4e79a7", "tactile": "#59a14f", "audio": "#f28e2b"}
DISAGREE = "#d62728"
NOW = "rgba(0,0,0,0.55)"
HALF = 0.42
VECTOR_POINTS = 1000   # steps a vector chart draws at most
MARKER_SPAN = 0.005    # the "now" marker is at least this part of the chart wide (a 200-step episode: one step)


def colour(palette, i: int) -> str:
    return palette[i % len(palette)]


def _x(n: int) -> np.ndarray:
    return np.arange(n, dtype=np.float64)


def _band(on: np.ndarray, row: float) -> np.ndarray:
    return np.where(on, row + HALF, row - HALF).astype(np.float64)


def _band_series(label: str, row: float, fill: str) -> dict:
    return {"label": label, "stroke": fill, "width": 0, "fill": fill, "fillTo": row - HALF,
            "points": {"show": False}}


def marker(x: np.ndarray, step: int, lo: float, hi: float) -> np.ndarray:
    """The "now" series of a chart whose x holds these steps (every step, or a long vector chart's subsample): hi
    at the step, and around it over MARKER_SPAN of a long episode, so the marker stays visible at any length."""
    out = np.full(len(x), lo, np.float64)
    if len(x):
        out[np.abs(x - step) <= MARKER_SPAN * (x[-1] - x[0]) / 2] = hi
        out[int(np.argmin(np.abs(x - step)))] = hi
    return out


def _common(n: int, rows: tuple[float, float], height: int, title: str, legend: bool) -> dict:
    return {"scales": {"x": {"time": False, "range": (-0.5, max(n - 0.5, 0.5))}, "y": {"range": rows}},
            "legend": {"show": legend, "live": False}, "cursor": {"drag": {"x": False, "y": False}},
            "height": height, "title": title}


def stage_chart(rows: list[tuple[str, list[int]]], stages, step: int) -> dict:
    """Rows (top to bottom) of (name, per-step labels), then a row marking where they disagree."""
    n = len(rows[0][1]) if rows else 0
    x = _x(n)
    data, series = [x], [{"label": "step"}]
    R = len(rows)
    for r, (name, labels) in enumerate(rows):
        y = R - r                     # first row on top
        lab = np.asarray(labels)
        for s, stage in enumerate(stages):
            data.append(_band(lab == s, y))
            series.append(_band_series(f"{name}: {stage}", y, colour(STAGE_COLOURS, s)))
    from .labels import disagreements
    dis = disagreements([lab for _, lab in rows]) if rows else np.zeros(n, bool)
    data.append(_band(dis, 0))
    series.append(_band_series("disagree", 0, DISAGREE))
    data.append(marker(x, step, -HALF, R + HALF))
    series.append({"label": "now", "stroke": NOW, "width": 0, "fill": NOW, "fillTo": -HALF, "points": {"show": False}})
    return {"data": tuple(data), "series": tuple(series), **_common(n, (-0.6, R + 0.6), 40 + 28 * (R + 1),
                                                                     "stage labels", False)}


def action_chart(actions: np.ndarray, action_names, step: int) -> dict:
    """One row per action, filled where it was taken."""
    n = len(actions)
    x = _x(n)
    data, series = [x], [{"label": "step"}]
    A = len(action_names)
    for a, name in enumerate(action_names):
        y = A - 1 - a
        data.append(_band(actions == a, y))
        series.append(_band_series(name, y, colour(ACTION_COLOURS, a)))
    data.append(marker(x, step, -HALF, A - 1 + HALF))
    series.append({"label": "now", "stroke": NOW, "width": 0, "fill": NOW, "fillTo": -HALF, "points": {"show": False}})
    return {"data": tuple(data), "series": tuple(series), **_common(n, (-0.6, A - 0.4), 60 + 16 * A, "actions", True)}


def score_chart(n_steps: int, steps: np.ndarray, values: np.ndarray, names, palette, title: str,
                step: int) -> dict:
    """Lines of per-step scores in [0, 1] (attention per modality, gate per stage); steps without a row are 0."""
    x = _x(n_steps)
    data, series = [x], [{"label": "step"}]
    inside = (steps >= 0) & (steps < n_steps)
    for j, name in enumerate(names):
        y = np.zeros(n_steps)
        y[steps[inside]] = values[inside, j]
        data.append(y)
        series.append({"label": name, "stroke": palette(j, name), "width": 2, "points": {"show": False}})
    data.append(marker(x, step, 0, 1))
    series.append({"label": "now", "stroke": NOW, "width": 0, "fill": NOW, "points": {"show": False}})
    return {"data": tuple(data), "series": tuple(series), **_common(n_steps, (0, 1), 170, title, True)}


def _span(lo: float, hi: float, unit: str) -> str:
    unit = "" if unit in ("", "unknown") else f" {unit}"
    return f"{lo:.3g}{unit}" if hi - lo <= 1e-12 else f"{lo:.3g}..{hi:.3g}{unit}"


def vector_chart(values: np.ndarray, names, units, title: str, step: int, highlight: str | None = None,
                 max_points: int = VECTOR_POINTS) -> dict:
    """One line per element of a vector per step (n, D), each scaled to its own range over the whole episode (a
    constant one sits in the middle); the legend names each element with its range. A long episode is drawn at
    `max_points` evenly spaced steps: every chart is sent again each time the step marker moves."""
    values = np.asarray(values, np.float64).reshape(len(values), -1)
    n = len(values)
    steps = np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64)) if n > max_points else np.arange(n)
    data, series = [steps.astype(np.float64)], [{"label": "step"}]
    finite = np.where(np.isfinite(values), values, np.nan)
    for j, name in enumerate(names):
        col = finite[:, j]
        lo, hi = (float(np.nanmin(col)), float(np.nanmax(col))) if np.isfinite(col).any() else (0.0, 0.0)
        y = (col[steps] - lo) / (hi - lo) if hi - lo > 1e-12 else np.full(len(steps), 0.5)
        data.append(np.nan_to_num(y, nan=0.5))
        line = {"label": f"{name} ({_span(lo, hi, units[j] if j < len(units) else '')})",
                "stroke": colour(VECTOR_COLOURS, j), "width": 2.5 if name == highlight else 1.25,
                "points": {"show": False}}
        if j >= len(VECTOR_COLOURS):
            line["dash"] = (5, 3)
        series.append(line)
    data.append(marker(data[0], step, 0, 1))
    series.append({"label": "now", "stroke": NOW, "width": 0, "fill": NOW, "points": {"show": False}})
    return {"data": tuple(data), "series": tuple(series), **_common(n, (-0.04, 1.04), 160, title, True)}


def legend_html(stages, rows: list[str]) -> str:
    swatch = "display:inline-block;width:10px;height:10px;margin:0 4px 0 10px;border-radius:2px;background:"
    chips = "".join(f'<span style="{swatch}{colour(STAGE_COLOURS, s)}"></span>{name}' for s, name in enumerate(stages))
    chips += f'<span style="{swatch}{DISAGREE}"></span>disagreement'
    order = " · ".join(rows + ["disagree"])
    return (f'<div style="font-size:12px;padding:0 8px">{chips}'
            f'<div style="color:#666;margin:2px 10px">rows, top to bottom: {order}</div></div>')
