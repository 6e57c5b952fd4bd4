"""The change-point labeler, for tasks without rules: cut each episode into its known number of stages, in order,
where the kind of motion changes.

Method: optimal partition of the action sequence into exactly S contiguous segments (dynamic programming, exact),
each segment scored by the negative log-likelihood of its actions under its own categorical distribution (the
segment's empirical frequencies, smoothed by a symmetric Dirichlet prior). That is a left-to-right HMM whose every
stage has its own action distribution, fitted per episode, so it needs no labelled episodes and no transition
probabilities to tune.

Why the likelihood is factorised by the kind of motion: a stage is one kind of motion -- hold, translate, or rotate
one way about the tool axis (read from each action's step in the spec) -- while inside a stage an operator corrects
the direction of a translation freely (peg insertion's alignment mixes x, y, overshoots back and descends in -z).
Rotation is one degree of freedom, and reversing it is a new stage (pouring: tilt, then tilt back). The categorical
NLL splits exactly into NLL(kind) + NLL(action | kind); down-weighting the second term makes a change of kind
(translate -> rotate) cost more than a change of direction (x -> -z), which then only breaks ties. Unweighted, or
with l2 on one-hot actions, peg's four action regimes (x/y, -z, +phi, -z) over three stages are ambiguous and the
cut fell on the wrong change (35% against the physics truth; now ~97.6%, pouring ~99.2%, 12 sim demos each).

Continuous actions (--moves): the measured move of each step (an imported dataset's action vector, kept in the
/action message) in units of the spec's step per axis, cut by the within-segment squared error of features
factorised the same way: translation length and signed rotation at full weight, the translation's direction
down-weighted by --within-weight.

Continuous action vectors (any robot: a spec whose [action] is a vector, the default there, no flag needed): the
vector of each step, and the /state vector where the episode has one, cut by a Gaussian within-segment cost (the
squared error about each segment's mean) on per-step features, for any number of joints, arms and grippers:
  direction  the direction of motion of each part of the robot (the spec's [action] groups, else every element but
             the grippers as one): each element's velocity (collector.format.primitives.velocity: the step's
             difference of the values smoothed over `smooth_s`, a delta or velocity vector's values themselves, in
             units of its own noise), as a vector v, taken as v / sqrt(|v|^2 + c^2) with c = `still` per element: a
             unit vector while the part moves, 0 while it is still. Its length does not count, so one move is one
             segment however its speed rises and falls (a velocity itself splits a bell-shaped move into its
             acceleration and its deceleration). One direction per group keeps one arm's move from blurring into the
             other's: two arms side by side are two parts.
  gripper    each gripper's closing and opening, two features of their own (the negative and the positive part of
             its velocity, z-scored within the episode): grasping and releasing are events, not a level.
  state      the state's direction of motion (per group where the state has the groups' elements), at
             `state_weight` (what the robot did, beside what it was told).
A boundary also costs `stop_weight` times the robot's speed at it (0 where everything is still, 1 from the `still`
threshold up): demonstrations change stage where the arm stops between moves, and where it never stops every cut
costs the same. As with named actions, the still steps before the first movement and after the last belong to the
first and the last stage and are not cut. Measured on synthetic pick-and-place demonstrations
(collector.record.synthetic.pick_and_place: reach, grasp, transport, release, with minimum-jerk moves, tremor and
noise; bench/label_arm.py, 20 episodes from seed 0 / from seed 20): a 6-element SO-101 arm 94.7 / 93.5 % of the
frames against the truth (92.2 / 90.2 before the stop cost and the split gripper), 8 elements (7 joints) 94.4 / 93.6
(92.8 / 92.1), two arms of 14 elements 95.0 / 93.8 (88.1 / 88.6 with one direction for both arms and one gripper);
F1@25 100. Most of the error is the reach's end, whose last approach continues the reach's direction. Tried and
worse: z-scored velocities (55-76 %: they split each move at its peak speed), the gripper's opening as a level (it
opens during the reach as well as at the release), each segment's own variance in the Gaussian (82-87 %), the
primitives (collector.format.primitives) one-hot as features (90-92 %), a stop cost of 300 or more (cuts forced into
the wrong stop).

Optional sensor features (--sensors): per-step audio RMS and mean frame-to-frame change of each image/depth
stream, z-scored per episode, added as a Gaussian cost (within-segment squared error) with a small weight. On
simulated demonstrations they add nothing (same accuracy at weight 0.1), so they are off by default.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import cv2
import numpy as np

from collector import ControlSteps, Episode, EpisodeError
from collector.format.primitives import direction, short_name, velocity
from collector.format.stages import labels_from_boundaries

from .store import label_each, load_target, select_rows

SENSOR_KINDS = ("audio", "image", "depth")
MOTION_KINDS = ("hold", "translate", "rotate+", "rotate-")


@dataclass(frozen=True)
class ChangepointConfig:
    within_weight: float = 0.1     # weight of NLL(action | kind of motion) next to NLL(kind); 1 = plain categorical
    prior: float = 0.5             # symmetric Dirichlet pseudo-count per action
    sensors: bool = False          # add the sensor features
    sensor_weight: float = 0.1     # weight of the sensors' Gaussian cost (per z-scored feature and step)
    min_size: int = 2              # shortest stage, in steps
    max_points: int = 400          # longer episodes are cut on a coarser grid (the search is quadratic)
    moves: bool = False            # segment the measured moves (continuous actions) instead of the named actions
    smooth_s: float = 0.5          # continuous vectors: moving average before the velocities, seconds
    direction_weight: float = 9.0  # continuous vectors: the joints' direction of motion
    gripper_weight: float = 1.0    # continuous vectors: each gripper's closing and opening (z-scored velocity)
    state_weight: float = 1.0      # continuous vectors: the state's direction of motion, where there is a state
    still: float = 4.0             # continuous vectors: speed (noise units per element) below which nothing moves
    stop_weight: float = 100.0     # continuous vectors: what a boundary costs while everything moves (0 at a stop)

    @property
    def vector_author(self) -> str:
        return "changepoint:dp-vectors" + ("+sensors" if self.sensors else "")

    @property
    def author(self) -> str:
        if self.moves:
            return "changepoint:dp-moves" + ("+sensors" if self.sensors else "")
        return "changepoint:dp-categorical" + ("+sensors" if self.sensors else "")


def motion_kind(step) -> int:
    """Index into MOTION_KINDS of an action's step (dx, dy, dz, dphi)."""
    if step[3]:
        return 2 if step[3] > 0 else 3
    return 1 if any(step[:3]) else 0


def motion_kinds(spec) -> np.ndarray:
    """The kind of motion of each action id."""
    kinds = np.zeros(spec.num_actions, dtype=np.int64)
    for act in spec.actions:
        kinds[act.id] = motion_kind(act.step)
    return kinds


def _nll(counts: np.ndarray, prior: float) -> np.ndarray:
    """Negative log-likelihood of counts (..., K) under their own Dirichlet-smoothed frequencies."""
    total = counts.sum(-1, keepdims=True)
    return -(counts * np.log((counts + prior) / (total + prior * counts.shape[-1]))).sum(-1)


TABLE_MAX = 1024   # whole counts up to this are looked up (a table of 8 MB at most)


@functools.lru_cache(maxsize=8)
def _terms(k: int, prior: float, size: int) -> np.ndarray:
    """terms[c, t] = c * log((c + prior) / (t + prior * k)) for every count c and total t up to size: _nll's
    summands, by the very same operations, so that a lookup gives the same bits."""
    c = np.arange(size + 1, dtype=np.float64)
    return c[:, None] * np.log((c[:, None] + prior) / (c[None, :] + prior * k))


def _nll_of_counts(counts: list[np.ndarray], prior: float) -> np.ndarray:
    """_nll of whole counts given as one array per category: each summand looked up instead of computed (a log per
    count and segment was most of the labeller's time) and summed in _nll's order, left to right: the same values."""
    total = counts[0].copy()
    for row in counts[1:]:
        total += row   # whole numbers: exact in any order
    size = int(total.max(initial=0))
    if size > TABLE_MAX:
        return _nll(np.stack(counts, 1), prior)
    width = 1 << max(size, 1).bit_length()   # a size shared by the episodes of a dataset
    flat = _terms(len(counts), float(prior), width).ravel()
    at = total.astype(np.intp)
    out = flat[counts[0].astype(np.intp) * (width + 1) + at]
    for row in counts[1:]:
        out += flat[row.astype(np.intp) * (width + 1) + at]
    return -out


@functools.lru_cache(maxsize=64)
def _segments(grid: bytes, min_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(start, end) grid indices of every segment at least min_size steps long (the grid as int64 bytes)."""
    g = np.frombuffer(grid, np.int64)
    return np.nonzero(g[None, :] - g[:, None] >= min_size)


def _per_step(t_ns: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of the values whose time falls in each step [edges[k], edges[k+1]); empty steps carry the last value."""
    n = len(edges) - 1
    k = np.searchsorted(edges, t_ns, side="right") - 1
    ok = (k >= 0) & (k < n)
    sums = np.bincount(k[ok], values[ok], minlength=n)
    counts = np.bincount(k[ok], minlength=n)
    out = np.full(n, np.nan)
    out[counts > 0] = sums[counts > 0] / counts[counts > 0]
    for i in range(n):   # forward then backward fill (n is small)
        if np.isnan(out[i]) and i > 0:
            out[i] = out[i - 1]
    first = np.flatnonzero(~np.isnan(out))
    return np.nan_to_num(np.where(np.isnan(out), out[first[0]] if len(first) else 0.0, out))


def _frame_change(samples, kind: str) -> np.ndarray:
    """Mean absolute change from the previous frame, on a reduced image (cheap decode)."""
    prev, out = None, []
    for s in samples:
        if s.codec == "jpeg":   # JPEG decodes straight to an eighth of its size
            f = cv2.imdecode(np.frombuffer(s.message.data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
            f = f.astype(np.float32) if f is not None else prev
        elif kind == "image":   # video: every frame decodes anyway (from the one before); averaged like JPEG's
            g = cv2.cvtColor(s.decode(), cv2.COLOR_RGB2GRAY)
            f = cv2.resize(g, (max(1, g.shape[1] // 8), max(1, g.shape[0] // 8)),
                           interpolation=cv2.INTER_AREA).astype(np.float32)
        else:
            f = np.asarray(s.decode())[::8, ::8].astype(np.float32)
        out.append(0.0 if prev is None or f is None or f.shape != prev.shape else float(np.abs(f - prev).mean()))
        prev = f
    return np.asarray(out)


def sensor_features(ep: Episode, spec) -> tuple[np.ndarray, list[str]]:
    """Per-step audio RMS and frame change of each sensor stream of the task's modalities present in the file."""
    edges = np.r_[ep.times("action").astype(np.int64), np.int64(ep.end_ns) + 1]
    cols, names = [], []
    for name in spec.modalities:
        if name not in ep.streams or ep.streams[name].kind not in SENSOR_KINDS:
            continue
        kind = ep.streams[name].kind
        samples = ep.read(name)
        if not samples:
            continue
        if kind == "audio":
            vals = np.array([np.sqrt(np.mean(np.square(s.value.astype(np.float64)))) if len(s.value) else 0.0
                             for s in samples])
        else:
            vals = _frame_change(samples, kind)
        t = np.array([s.t_ns for s in samples], dtype=np.int64)
        cols.append(_per_step(t, vals, edges))
        names.append(f"{name}_{'rms' if kind == 'audio' else 'change'}")
    return (np.stack(cols, 1) if cols else np.zeros((len(edges) - 1, 0))), names


def zscore(x: np.ndarray) -> np.ndarray:
    sd = x.std(axis=0)
    return np.where(sd > 0, (x - x.mean(axis=0)) / np.where(sd > 0, sd, 1), 0.0)


def segment_costs(actions, spec, cfg: ChangepointConfig, grid: np.ndarray, sensors: np.ndarray | None = None):
    """cost[a, b]: the cost of one stage spanning steps grid[a]..grid[b]-1 (inf where it is shorter than min_size).
    The categorical cost is computed for those segments only, and not for a kind of motion of one action (its
    NLL(action | kind) is exactly 0): the same values in under half the work."""
    a = np.asarray(actions, dtype=np.int64)
    length = grid[None, :] - grid[:, None]
    cost = np.zeros(length.shape)
    if not cfg.moves:
        start, end = _segments(grid.astype(np.int64).tobytes(), cfg.min_size)
        prefix = np.vstack([np.zeros((1, spec.num_actions)), np.cumsum(np.eye(spec.num_actions)[a], 0)])[grid]
        kind = motion_kinds(spec)

        def counts(cumulative):   # one array of counts per category, each over the segments
            return [np.maximum(c[end] - c[start], 0) for c in np.ascontiguousarray(cumulative.T)]
        nll = _nll_of_counts(counts(prefix @ np.eye(len(MOTION_KINDS))[kind]), cfg.prior)
        for g in np.unique(kind):                                              # NLL(action | kind)
            if np.count_nonzero(kind == g) > 1:   # a kind of one action: exactly 0
                nll += cfg.within_weight * _nll_of_counts(counts(prefix[:, kind == g]), cfg.prior)
        cost[start, end] = nll
    if sensors is not None and sensors.shape[1]:
        cost += cfg.sensor_weight * gaussian_costs(sensors, grid)
    return np.where(length >= cfg.min_size, cost, np.inf)


def gaussian_costs(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """cost[a, b]: half the squared error of features x (n, F) about their mean over steps grid[a]..grid[b]-1 (the
    negative log-likelihood of a Gaussian of unit variance around the segment's mean, less a constant)."""
    s1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, 0)])[grid]
    s2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x ** 2, 0)])[grid]
    n = (grid[None, :] - grid[:, None]).astype(float)
    d1, d2 = s1[None] - s1[:, None], s2[None] - s2[:, None]
    return 0.5 * (d2 - d1 ** 2 / np.maximum(n, 1)[..., None]).sum(-1)


def optimal_partition(cost: np.ndarray, num_segments: int) -> list[int]:
    """Grid indices of the num_segments-1 cuts minimising the summed segment costs (exact DP)."""
    m = cost.shape[0] - 1
    best = cost[0].copy()                          # best[j]: one segment covering 0..j
    back = []
    for _ in range(num_segments - 1):
        total = best[:, None] + cost               # [last cut, end]
        back.append(np.argmin(total, 0))
        best = total[back[-1], np.arange(m + 1)]
    cuts, j = [], m
    for arg in reversed(back):
        j = int(arg[j])
        cuts.append(j)
    return cuts[::-1]


def segment(actions, spec, cfg: ChangepointConfig = ChangepointConfig(), sensors: np.ndarray | None = None) -> list[int]:
    """S-1 boundaries (first step of each later stage). Holds before the first move and after the last belong to the
    first and the last stage by definition (the task has not started / is over) and carry no evidence, so only the
    span between the first and the last move is cut: idle steps at the start would otherwise pass for a stage."""
    a = np.asarray(actions, dtype=np.int64)
    n, s = len(a), spec.num_stages
    moving = np.flatnonzero(motion_kinds(spec)[a] != 0)
    lo, hi = (int(moving[0]), int(moving[-1]) + 1) if len(moving) >= s else (0, n)
    return cut(n, s, lo, hi, lambda grid, c: segment_costs(a[lo:hi], spec, c, grid,
                                                           None if sensors is None else sensors[lo:hi]), cfg)


# ---------------------------------------------------------------- continuous action vectors

def vector_features(steps: ControlSteps, spec, cfg: ChangepointConfig = ChangepointConfig()
                    ) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """Per control step: the features (n, F) of a continuous action vector (and the state, where recorded), whether
    anything moves, the features' names and the speed (0 still .. 1 moving; see the module's docstring)."""
    vec = spec.action_vector
    values = steps.action_values()
    if values.shape[1] != vec.size:
        raise EpisodeError(f"{steps.path}: /action vectors of {values.shape[1]} values; task {spec.name}'s [action] "
                           f"names {vec.size}")
    states = steps.state() if spec.state is not None and cfg.state_weight > 0 else None   # at each step
    return features_of_vectors(spec, values, states, cfg)


def features_of_vectors(spec, values: np.ndarray, states: np.ndarray | None = None,
                        cfg: ChangepointConfig = ChangepointConfig()
                        ) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """vector_features of action vectors (n, D) and the state at each step (n, D') or None."""
    vec = spec.action_vector
    w = max(1, int(round(cfg.smooth_s * spec.control_hz)))
    grips = [vec.index(g) for g in vec.grippers]
    joints = tuple(n for n in vec.names if n not in vec.grippers)
    groups = vec.groups or ((("", joints),) if joints else ())
    v = velocity(values, vec.mode, w)
    cols, names = [], []
    moving = np.zeros(len(values), bool)
    for g, elements in groups:   # each part of the robot its own direction: one arm's move is not the other's
        u, m = direction(v[:, [vec.index(e) for e in elements]], cfg.still)
        cols.append(cfg.direction_weight ** 0.5 * u)
        moving |= m
        names.append(f"{g} direction" if vec.groups else "direction")
    for g, k in zip(vec.grippers, grips):   # closing and opening: two events, each a feature of its own
        z = zscore(v[:, [k]])[:, 0]
        cols.append(cfg.gripper_weight ** 0.5 * np.column_stack([np.maximum(-z, 0), np.maximum(z, 0)]))
        moving = moving | (np.abs(v[:, k]) > cfg.still)
        word = "gripper" if len(grips) == 1 else short_name(g)
        names += [f"{word} close", f"{word} open"]
    if states is not None and cfg.state_weight > 0:
        st = spec.state
        parts = [(g, e) for g, e in groups if all(x in st.names for x in e)] if vec.groups else []
        if len(parts) != len(groups) or not parts:   # the state's own elements, as one part
            parts = [("", tuple(n for n in st.names if n not in st.grippers))] if len(st.names) > len(st.grippers) \
                else []
        for g, elements in parts:
            u, _ = direction(velocity(states[:, [st.index(e) for e in elements]], "position", w), cfg.still)
            cols.append(cfg.state_weight ** 0.5 * u)
            names.append(f"{g} state direction" if g else "state direction")
    feats = np.hstack(cols) if cols else np.zeros((len(values), 0))
    speed = np.minimum(np.linalg.norm(v, axis=1) / (cfg.still * np.sqrt(max(vec.size, 1))), 1.0)
    return feats, moving, names, speed


def segment_vectors(features: np.ndarray, moving: np.ndarray, num_stages: int,
                    cfg: ChangepointConfig = ChangepointConfig(), speed: np.ndarray | None = None) -> list[int]:
    """S-1 boundaries cutting the span from the first moving step to the last by the Gaussian cost, each boundary
    costing `stop_weight` times the speed (0..1) at its step where `speed` is given."""
    n = len(features)
    idx = np.flatnonzero(moving)
    lo, hi = (int(idx[0]), int(idx[-1]) + 1) if len(idx) >= num_stages else (0, n)
    x = features[lo:hi]
    at = np.r_[speed[lo:hi], 0.0] * cfg.stop_weight if speed is not None else np.zeros(hi - lo + 1)

    def costs(grid, c):
        length = grid[None, :] - grid[:, None]
        boundary = at[grid]
        boundary[-1] = 0.0          # the last stage ends with the span, not at a boundary
        return np.where(length >= c.min_size, gaussian_costs(x, grid) + boundary[None, :], np.inf)
    return cut(n, num_stages, lo, hi, costs, cfg)


def cut(n: int, num_stages: int, lo: int, hi: int, cost_of, cfg: ChangepointConfig) -> list[int]:
    """S-1 boundaries of n steps, cutting only the span lo..hi (the first stage takes the steps before it, the last
    the steps after it); cost_of(grid, cfg) gives the segment costs of the span on a grid of step offsets."""
    s = num_stages
    if hi - lo < s:   # fewer steps than stages: one step each, the rest empty at the end
        return [min(i + 1, n) for i in range(s - 1)]
    if hi - lo < s * cfg.min_size:
        cfg = replace(cfg, min_size=1)
    jump = max(1, -(-(hi - lo) // cfg.max_points))
    grid = np.unique(np.r_[np.arange(0, hi - lo, jump), hi - lo])
    return [lo + int(grid[c]) for c in optimal_partition(cost_of(grid, cfg), s)]


def step_moves(steps: ControlSteps, spec, within_weight: float = 0.1) -> np.ndarray:
    """Each step's measured move (the /action message's `move`: continuous actions keep theirs) in units of the
    spec's own step per axis, as features factorised like the categorical cost: the kind of motion (how far it
    translates, how far and which way it rotates) at full weight, the direction of a translation down-weighted."""
    moves = steps.moves()
    unit = np.array([max((abs(m[k]) for m in (a.move() for a in spec.actions)), default=0.0) for k in range(4)])
    m = moves / np.where(unit > 0, unit, 1.0)
    return np.column_stack([np.linalg.norm(m[:, :3], axis=1), m[:, 3], within_weight ** 0.5 * m[:, :3]])


def vector_labels(steps: ControlSteps, spec, cfg: ChangepointConfig = ChangepointConfig()):
    """Labels of an episode whose actions are continuous vectors, and the revision's info."""
    feats, moving, names, speed = vector_features(steps, spec, cfg)
    if cfg.sensors:
        extra, sens_names = episode_sensor_features(steps, spec)
        if extra.shape[1] and len(extra) == len(feats):
            feats, names = np.hstack([feats, cfg.sensor_weight ** 0.5 * zscore(extra)]), names + sens_names
    bounds = segment_vectors(feats, moving, spec.num_stages, cfg, speed)
    info = {"method": "optimal partition, Gaussian cost on the action vector's direction of motion"
                      + (" and the gripper's closing and opening" if spec.action_vector.grippers else "")
                      + ", boundaries costing the speed at them",
            "features": names, "boundaries": bounds, "smooth_s": cfg.smooth_s, "still": cfg.still,
            "direction_weight": cfg.direction_weight, "gripper_weight": cfg.gripper_weight,
            "stop_weight": cfg.stop_weight,
            "state_weight": cfg.state_weight if "state direction" in names else 0.0,
            "sensor_weight": cfg.sensor_weight if cfg.sensors else 0.0, "min_size": cfg.min_size}
    return labels_from_boundaries(bounds, len(feats)), info


def episode_sensor_features(steps: ControlSteps, spec) -> tuple[np.ndarray, list[str]]:
    """sensor_features of the episode file the steps come from (the one labelling path that reads media)."""
    with Episode(steps.path) as ep:
        return sensor_features(ep, spec)


def changepoint_labels(steps: ControlSteps, spec, actions, cfg: ChangepointConfig = ChangepointConfig()):
    """Labels of an episode from its control steps (Dataset.control_steps, or collector.format.steps.control_steps
    of an open episode), and the revision's info."""
    if not spec.discrete:
        return vector_labels(steps, spec, cfg)
    names, sens = (["moves"], step_moves(steps, spec, cfg.within_weight)) if cfg.moves else (["actions"], None)
    if cfg.sensors:
        feats, sens_names = episode_sensor_features(steps, spec)
        if feats.shape[1] and len(feats) == len(actions):
            feats = zscore(feats) * (cfg.sensor_weight ** 0.5 if cfg.moves else 1.0)
            sens, names = (feats if sens is None else np.hstack([sens, feats])), names + sens_names
    if cfg.moves:   # the Gaussian cost alone, at full weight on the moves
        cfg = replace(cfg, sensor_weight=1.0)
    bounds = segment(actions, spec, cfg, sens)
    method = "optimal partition, Gaussian cost on the measured moves" if cfg.moves else \
        "optimal partition, categorical cost factorised by kind of motion"
    info = {"method": method, "features": names,
            "boundaries": bounds, "within_weight": cfg.within_weight, "prior": cfg.prior,
            "sensor_weight": cfg.sensor_weight if sens is not None else 0.0, "min_size": cfg.min_size}
    return labels_from_boundaries(bounds, len(actions)), info


def label_dataset(ds, cfg: ChangepointConfig = ChangepointConfig(), episodes=None, spec_override=None,
                  on_progress=None) -> dict:
    rows = select_rows(ds, episodes)

    def label_one(row):
        target = load_target(ds, row, spec_override)
        labels, info = changepoint_labels(target.steps, target.spec, target.actions, cfg)
        return labels, cfg.author if target.spec.discrete else cfg.vector_author, info
    return label_each(ds, rows, label_one, "changepoint", {"episodes": len(rows)}, on_progress)
