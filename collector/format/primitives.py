"""Motion primitives: what the robot does at each control step, in a few words an LLM reads and a person writes rules
with, for any robot.

A spec of named actions (MS-Bot's keyboard moves) needs nothing new: its primitives are its actions (ids, names and
descriptions). A spec whose [action] is a continuous vector gets a small vocabulary from the spec alone, the same
for every episode of the task (so rules can name them and a parser can check them):

  still                   nothing moves
  gripper close / open    the gripper element's opening falls / rises (with several grippers: `<name> close`, ...)
  GROUP ELEMENT+ / -      the group moves, its fastest element increasing / decreasing (`arm shoulder_lift+`)

Groups are the spec's `[action] groups` (every element but the grippers in one of them); without groups, an
end-effector position (elements named x, y, z, or the three a vector's `pose` names, in the action or else the state)
makes one group `ee` whose elements read x, y, z (`ee z-`), and otherwise every element but the grippers is one group
`arm`. Element names lose a LeRobot `.pos` suffix in primitive names, and their group's name in front
(`left_elbow_flex` of group `left` is `left elbow_flex+`).

Per step, speeds are in units of each element's own noise (`velocity`), so one threshold (`still`) fits joints in
degrees, positions in metres and a gripper in percent. A gripper moving is the step's primitive before any group
(grasping and releasing are the events a task's stages turn on); else the fastest moving group, named by its fastest
element and that element's sign. Hysteresis keeps the primitive while it still holds at `release` times the
threshold (and reaches back to where its speed rose above that level), a group slowing to a `valley` between two
peaks pauses there (two moves, each from rest to rest, that follow without a stop), another element or group takes
over only when `switch` times faster, and runs shorter than `min_run_s` join their neighbour (a stop stays). So
noise and a move's rising and falling speed give one run per move.
"""
from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass

import numpy as np

from ..errors import EpisodeError

STILL = "still"
POSE_NAME = re.compile(r"^(?:(?:ee|eef|tcp|end_effector)[._])?([xyz])(?:[._](?:pos|position))?$", re.IGNORECASE)
SUFFIX = re.compile(r"[._](?:pos|position)$")


@dataclass(frozen=True, eq=False)
class Primitives:
    """One primitive id per control step, into `names` (and their `descriptions`): for a spec of named actions the
    action ids, names and descriptions themselves."""
    ids: np.ndarray
    names: tuple[str, ...]
    descriptions: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.ids)

    def runs(self) -> list[tuple[str, int, int]]:
        """Run-length compressed: (name, first step, steps) per run."""
        ids = np.asarray(self.ids, dtype=np.int64)
        if not len(ids):
            return []
        starts = np.r_[0, np.flatnonzero(np.diff(ids)) + 1]
        ends = np.r_[starts[1:], len(ids)]
        return [(self.names[ids[s]], int(s), int(e - s)) for s, e in zip(starts, ends)]

    def text(self) -> str:
        """`[still*12, arm shoulder_lift+*30, gripper close*8, ...]`."""
        return "[" + ", ".join(f"{name}*{k}" for name, _, k in self.runs()) + "]"


@dataclass(frozen=True)
class Group:
    """A part of the robot whose motion is one primitive: elements of the action (or state) vector and what the
    primitive names call them."""
    name: str
    elements: tuple[str, ...]
    labels: tuple[str, ...]
    source: str = "action"      # the vector the elements belong to: action or state


@dataclass(frozen=True)
class Vocabulary:
    """A spec's primitive names and descriptions, and where each continuous one comes from."""
    names: tuple[str, ...]
    descriptions: tuple[str, ...]
    groups: tuple[Group, ...] = ()
    grippers: tuple[tuple[str, str, str], ...] = ()   # (what the primitives call it, element, vector)

    def id(self, name: str) -> int:
        return self.names.index(name)

    def match(self, pattern: str) -> tuple[str, ...]:
        """The names a rule pattern stands for: a name, a group's name (all its primitives), or a glob (`arm *`)."""
        if pattern in self.names:
            return (pattern,)
        for g in self.groups:
            if pattern == g.name:
                return tuple(n for n in self.names if n.startswith(g.name + " "))
        return tuple(n for n in self.names if fnmatch.fnmatchcase(n, pattern))


@dataclass(frozen=True)
class PrimitiveConfig:
    smooth_s: float = 0.3      # moving average before the velocities, seconds
    still: float = 2.5         # speed (noise units per element, RMS over a group) above which it moves
    release: float = 0.6       # a move spans the steps above this fraction of `still` around its passing it
    switch: float = 1.5        # another element or group takes over only when this many times faster
    valley: float = 0.5        # a group slowing below this fraction of the peaks on both sides stops between moves
    min_run_s: float = 0.2     # shorter runs join a neighbour


def short_name(name: str) -> str:
    """An element's name as primitives write it: LeRobot's `shoulder_pan.pos` is `shoulder_pan`."""
    return SUFFIX.sub("", name) or name


def pose_elements(vec) -> tuple[str, str, str] | None:
    """The vector's end-effector position elements (x, y, z): the ones it declares, else the ones named so."""
    if vec is None:
        return None
    if getattr(vec, "pose", None):
        return tuple(vec.pose)
    found = {}
    for n in vec.names:
        m = POSE_NAME.match(n)
        if m:
            found.setdefault(m.group(1).lower(), n)
    return tuple(found[a] for a in "xyz") if len(found) == 3 else None


def _grippers(vec) -> tuple[str, ...]:
    if vec is None:
        return ()
    return tuple(getattr(vec, "grippers", ()) or ((vec.gripper,) if vec.gripper else ()))


def _labels(vec, elements, pose, group: str = "") -> tuple[str, ...]:
    """What a group's primitives call its elements: x, y, z for a pose, else the short names, less the group's own
    name in front (`left_elbow_flex` of group `left` is `elbow_flex`) where that keeps them apart."""
    axis = dict(zip(pose or (), "xyz"))
    shorts = [short_name(e) for e in vec.names]
    names = dict(zip(vec.names, shorts if len(set(shorts)) == len(shorts) else vec.names))
    out = [axis.get(e) or names[e] for e in elements]
    bare = [x[len(group) + 1:] if group and x.startswith(group) and x[len(group):len(group) + 1] in "_." and
            len(x) > len(group) + 1 else x for x in out]
    return tuple(bare if len(set(bare)) == len(bare) else out)


def vocabulary(actions=(), action_vector=None, state=None) -> Vocabulary:
    """The primitive vocabulary of a spec's parts: its named actions, or its [action] vector (and [state])."""
    if actions:
        return Vocabulary(tuple(a.name for a in actions), tuple(a.description for a in actions))
    names, descs = [STILL], ["nothing moves"]
    grippers = []
    source, grip_elems = ("action", _grippers(action_vector))
    if not grip_elems:   # a gripper only the state reports
        source, grip_elems = "state", _grippers(state)
    for g in grip_elems:
        word = "gripper" if len(grip_elems) == 1 else short_name(g)
        grippers.append((word, g, source))
        names += [f"{word} close", f"{word} open"]
        descs += [f"the {word.replace('_', ' ')} closes (grasping)", f"the {word.replace('_', ' ')} opens (releasing)"]
    groups = []
    vec = action_vector
    if vec is not None:
        free = tuple(e for e in vec.names if e not in grip_elems)
        pose = pose_elements(vec)
        declared = getattr(vec, "groups", ())
        if declared:
            groups = [Group(name, tuple(els), _labels(vec, els, pose, name)) for name, els in declared]
        elif pose:
            groups = [Group("ee", free, _labels(vec, free, pose))]
        elif pose_elements(state):
            pose = pose_elements(state)
            groups = [Group("ee", pose, ("x", "y", "z"), "state")]
        elif free:
            groups = [Group("arm", free, _labels(vec, free, None))]
    for g in groups:
        part = "the end effector" if g.name == "ee" else f"the {g.name.replace('_', ' ')}"
        for label in g.labels:
            for sign, way in (("+", "increasing"), ("-", "decreasing")):
                names.append(f"{g.name} {label}{sign}")
                descs.append(f"{part} moves, mostly towards {sign}{label}" if label in ("x", "y", "z") else
                             f"{part} moves, mostly {label} {way}")
    return Vocabulary(tuple(names), tuple(descs), tuple(groups), tuple(grippers))


# ---------------------------------------------------------------- velocities in units of each element's noise

def smooth(x: np.ndarray, w: int) -> np.ndarray:
    """A centred moving average over w steps of each column (the ends padded with their values)."""
    if w <= 1 or len(x) == 0:
        return x
    pad = np.pad(x, ((w // 2, w - 1 - w // 2), (0, 0)), mode="edge")
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(pad, axis=0)])
    return (c[w:] - c[:-w]) / w


def velocity(values: np.ndarray, mode: str, w: int) -> np.ndarray:
    """Each element's smoothed velocity per step in units of its own noise: the difference of the values (a delta or
    velocity vector: the values), averaged over w steps, divided by the robust spread of what the averaging takes
    off (scaled to the average's own noise). The spread is at least the element's resolution (its smallest change)
    over w: a quantised encoder that sits still has no spread, and one tick is not a move (a tick every step is)."""
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    raw = values if mode in ("delta", "velocity") else np.vstack([np.zeros((1, values.shape[1])),
                                                                   np.diff(values, axis=0)])
    v = smooth(raw, w)
    r = raw - v
    noise = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0) / np.sqrt(w) if len(r) else \
        np.zeros(values.shape[1])
    steps = np.abs(raw)
    quantum = np.array([np.min(c[c > 0]) if (c > 0).any() else 0.0 for c in steps.T]) / w
    return v / np.maximum(np.maximum(noise, quantum), 1e-9)


def direction(v: np.ndarray, still: float) -> tuple[np.ndarray, np.ndarray]:
    """v / sqrt(|v|^2 + c^2), c = still * sqrt(elements): a unit vector while moving, shrinking to 0 when still;
    and whether each step moves (|v| > c)."""
    c = still * np.sqrt(max(v.shape[1], 1))
    speed = np.linalg.norm(v, axis=1)
    return v / np.sqrt(speed ** 2 + c ** 2)[:, None], speed > c


# ---------------------------------------------------------------- an episode's primitives

def episode_primitives(spec, steps, cfg: PrimitiveConfig = PrimitiveConfig()) -> Primitives:
    """The primitives of an episode's control steps (collector.format.steps: Dataset.control_steps, or control_steps
    of an open episode) under a spec: its named actions, or those of its action vectors."""
    if spec.discrete:
        return Primitives(steps.actions(), spec.vocabulary.names, spec.vocabulary.descriptions)
    values = steps.action_values()
    if values.shape[1] != spec.action_vector.size:
        raise EpisodeError(f"{steps.path}: /action vectors of {values.shape[1]} values; task {spec.name}'s [action] "
                           f"names {spec.action_vector.size}")
    states = steps.state() if spec.state is not None else None   # the state in force at each step
    if states is not None and states.shape[1] != spec.state.size:
        raise EpisodeError(f"{steps.path}: /state vectors of {states.shape[1]} values; task {spec.name}'s [state] "
                           f"names {spec.state.size}")
    return vector_primitives(spec, values, states, cfg)


def vector_primitives(spec, actions: np.ndarray, states: np.ndarray | None = None,
                      cfg: PrimitiveConfig = PrimitiveConfig()) -> Primitives:
    """The primitives of continuous action vectors (n, D) and, where a group or gripper reads it, states (n, D')."""
    voc: Vocabulary = spec.vocabulary
    n = len(actions)
    w = max(1, int(round(cfg.smooth_s * spec.control_hz)))
    vectors = {"action": (spec.action_vector, np.asarray(actions, np.float64).reshape(n, -1))}
    if spec.state is not None and states is not None:
        vectors["state"] = (spec.state, np.asarray(states, np.float64).reshape(n, -1))

    def vel(source, elements):
        vec, values = vectors[source]
        cols = [vec.index(e) for e in elements]
        return velocity(values[:, cols], vec.mode if source == "action" else "position", w)

    # candidates per step: (primitive ids by sign, speed over the threshold, signed velocity per element)
    grip = [(voc.id(f"{word} close"), voc.id(f"{word} open"), vel(src, [e])[:, 0] / cfg.still)
            for word, e, src in voc.grippers if src in vectors]
    groups = []
    for g in voc.groups:
        if g.source not in vectors:
            continue
        v = vel(g.source, g.elements)
        plus = [voc.id(f"{g.name} {lab}+") for lab in g.labels]
        minus = [voc.id(f"{g.name} {lab}-") for lab in g.labels]
        groups.append((plus, minus, v, np.linalg.norm(v, axis=1) / (cfg.still * np.sqrt(len(g.elements)))))
    ids = _choose(n, grip, groups, voc.id(STILL), cfg)
    ids = _join_short_runs(ids, max(1, int(round(cfg.min_run_s * spec.control_hz))), voc.id(STILL))
    return Primitives(ids, voc.names, voc.descriptions)


def hysteresis(x: np.ndarray, high: float, low: float) -> np.ndarray:
    """Where x is above `low` in a stretch that rises above `high` somewhere: a move starts where its speed leaves the
    noise, not where it first passes the threshold, and ends where it falls back."""
    above = np.asarray(x) > low
    if not above.any():
        return above
    starts = np.flatnonzero(np.diff(np.r_[0, above.astype(np.int8)]) == 1)
    ends = np.flatnonzero(np.diff(np.r_[above.astype(np.int8), 0]) == -1) + 1
    out = np.zeros_like(above)
    for s, e in zip(starts, ends):
        if np.max(x[s:e]) > high:
            out[s:e] = True
    return out


def valleys(speed: np.ndarray, moving: np.ndarray, fraction: float) -> np.ndarray:
    """Where a moving stretch slows below `fraction` of the lower of its peaks before and after: two moves that follow
    each other without a stop (each starts and ends at rest) are two runs, with a pause between them."""
    out = np.zeros(len(speed), bool)
    m = moving.astype(np.int8)
    starts = np.flatnonzero(np.diff(np.r_[0, m]) == 1)
    ends = np.flatnonzero(np.diff(np.r_[m, 0]) == -1) + 1
    for s, e in zip(starts, ends):
        x = speed[s:e]
        before = np.maximum.accumulate(x)
        after = np.maximum.accumulate(x[::-1])[::-1]
        out[s:e] = x < fraction * np.minimum(before, after)
    return out


def _choose(n, grip, groups, still_id, cfg: PrimitiveConfig) -> np.ndarray:
    """Per step, the primitive: a moving gripper first, then the fastest moving group's fastest element (each kept
    until another is `switch` times faster)."""
    out = np.full(n, still_id, dtype=np.int64)
    lo = cfg.release
    closing = [hysteresis(-s, 1.0, lo).tolist() for *_, s in grip]
    opening = [hysteresis(s, 1.0, lo).tolist() for *_, s in grip]
    g_speed = [np.abs(s).tolist() for *_, s in grip]
    moving = []
    for *_, s in groups:
        m = hysteresis(s, 1.0, lo)
        moving.append((m & ~valleys(s, m, cfg.valley)).tolist())
    speeds = [s.tolist() for *_, s in groups]
    absv = [np.abs(v).tolist() for _, _, v, _ in groups]
    pos = [(v > 0).tolist() for _, _, v, _ in groups]
    cur_grip, cur_group, cur_elem = None, None, None
    for t in range(n):
        active = [k for k in range(len(grip)) if closing[k][t] or opening[k][t]]
        if active:
            if cur_grip not in active:
                cur_grip = max(active, key=lambda k: g_speed[k][t])
            out[t] = grip[cur_grip][1] if opening[cur_grip][t] else grip[cur_grip][0]
            cur_group = cur_elem = None
            continue
        cur_grip = None
        active = [k for k in range(len(groups)) if moving[k][t]]
        if not active:
            cur_group = cur_elem = None
            continue
        best = max(active, key=lambda k: speeds[k][t])
        if cur_group not in active or speeds[best][t] > cfg.switch * speeds[cur_group][t]:
            cur_group, cur_elem = best, None
        a = absv[cur_group][t]
        top = max(range(len(a)), key=a.__getitem__)
        if cur_elem is None or cur_elem[1] != pos[cur_group][t][cur_elem[0]] or \
                (top != cur_elem[0] and a[top] > cfg.switch * a[cur_elem[0]]):
            cur_elem = (top, pos[cur_group][t][top])
        plus, minus = groups[cur_group][0], groups[cur_group][1]
        out[t] = plus[cur_elem[0]] if cur_elem[1] else minus[cur_elem[0]]
    return out


def _join_short_runs(ids: np.ndarray, min_len: int, keep: int) -> np.ndarray:
    """Runs shorter than min_len steps join a neighbour (the one on both sides when they agree, else the longer),
    shortest first, so a flicker between two elements or a blip above the noise disappears. Runs of `keep` (still)
    stay however short: every speed fell back to the noise there, and a stop between two moves is what tells them
    apart."""
    if min_len <= 1 or len(ids) == 0:
        return ids
    starts = np.r_[0, np.flatnonzero(np.diff(ids)) + 1].tolist()
    runs = [[int(ids[s]), e - s] for s, e in zip(starts, starts[1:] + [len(ids)])]
    while len(runs) > 1:
        short = [i for i in range(len(runs)) if runs[i][0] != keep and runs[i][1] < min_len]
        if not short:
            break
        k = min(short, key=lambda i: runs[i][1])
        left = runs[k - 1] if k > 0 else None
        right = runs[k + 1] if k + 1 < len(runs) else None
        if left and right and left[0] == right[0]:
            left[1] += runs[k][1] + right[1]
            del runs[k:k + 2]
            continue
        into = left if right is None or (left is not None and left[1] >= right[1]) else right
        into[1] += runs[k][1]
        del runs[k]
    return np.repeat([r[0] for r in runs], [r[1] for r in runs]).astype(np.int64)
