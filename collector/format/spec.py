"""Task specs: one declarative TOML file per task (see collector/tasks/*.toml).

A spec names the task's stages in order, its sensors, its parameters and the text that describes it to an LLM, and
what a control step's action is: named discrete actions (with key bindings and Cartesian steps, MS-Bot's keyboard
teleoperation), a continuous vector (`[action]`: joint positions, a gripper opening, end-effector moves; any robot),
or both. `[state]` names the robot's proprioception vector the same way. Rule sets place stage boundaries in the
sequence of motion primitives (collector.format.primitives: the named actions themselves, or for a vector what moves
and which way, the gripper closing or opening); a spec without rules is valid. Nothing else in the toolkit knows a
task by name: a new task is a new spec file, and every importer writes a starting one from its source's own
metadata (`spec_text`).
"""
from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import SpecError
from .primitives import STILL, Vocabulary, short_name, vocabulary

TASKS_DIR = Path(__file__).parent.parent / "tasks"
MODALITIES = ("rgb", "depth", "tactile", "audio")          # the paper's sensors: their kind goes without saying
CLASSIC_KINDS = {"rgb": "image", "tactile": "image", "depth": "depth", "audio": "audio"}
SENSOR_KINDS = ("image", "depth", "audio", "vector")        # what a [sensors.NAME] table may declare
RESERVED_STREAMS = ("action", "state", "pose", "truth", "stage", "log")   # streams the episode format itself names
STREAM_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
UNITS = ("rad", "deg", "m", "mm", "cm", "rad/s", "deg/s", "m/s", "mm/s", "N", "Nm", "A", "percent", "normalized",
         "unitless", "unknown")
VECTOR_MODES = ("position", "delta", "velocity", "effort")  # what an action vector's values command
STEP_FIELDS = ("dx_mm", "dy_mm", "dz_mm", "dphi_deg")
MAX_FRAMES = 30    # the brief history T a spec (`frames`) or `msbot trainset build --frames` may ask for
# Keys that control the recording session; no motion binding may reuse them.
EPISODE_KEYS = {"enter": "save and start the next episode", "n": "save and start the next episode",
                "backspace": "discard and re-record", "r": "discard and re-record",
                "q": "stop", "esc": "stop"}
KEY_NAMES = {"left", "right", "up", "down", "space", "tab", "pageup", "pagedown", "home", "end"}


@dataclass(frozen=True)
class Action:
    id: int
    name: str
    key: str | None
    step: tuple[float, float, float, float]  # dx_mm, dy_mm, dz_mm, dphi_deg
    description: str = ""

    @property
    def is_hold(self) -> bool:
        return not any(self.step)

    @property
    def signs(self) -> tuple[int, int, int, int]:
        return tuple(int((s > 0) - (s < 0)) for s in self.step)

    def move(self) -> "list[float]":
        """The step as [dx_m, dy_m, dz_m, dphi_rad], the simulator's and the robot's unit."""
        import math
        dx, dy, dz, dphi = self.step
        return [dx / 1000, dy / 1000, dz / 1000, math.radians(dphi)]


@dataclass(frozen=True)
class Boundary:
    enters: str           # the stage that starts at this boundary
    at: str               # "first" or "last" occurrence of one of `primitives` after the previous boundary
    actions: tuple[str, ...]      # the named actions it looks for, as written (a spec of named actions)
    offset: int = 0       # steps added to the found index (the code's "after the last +phi" is offset 1)
    primitives: tuple[str, ...] = ()   # the primitives it looks for: `actions`, or what `primitives` patterns match
    after: tuple[str, ...] = ()        # search only after the first run of these primitives (none: no such wait)
    patterns: tuple[str, ...] = ()     # the `primitives` patterns as written


@dataclass(frozen=True)
class RuleSet:
    name: str
    boundaries: tuple[Boundary, ...]
    trim_leading_holds: int = 0   # drop holds at t <= this many steps before applying the rules (0 = keep)


@dataclass(frozen=True)
class Parameter:
    name: str
    values: tuple
    default: object
    condition: bool = False   # given to the policy as an input ("prompt")
    description: str = ""


@dataclass(frozen=True)
class ContinuousActions:
    """How a dataset's continuous action vector (a LeRobot `action` column) maps onto the spec's named actions:
    element `axes[k]` of the vector, times `scale[k]`, is the move along the spec's axis k (dx_mm, dy_mm, dz_mm,
    dphi_deg; -1: not in the vector); with `delta`, the vector holds positions and a step's move is the difference
    to the next frame. A step is the action whose own step it covers most, by at least `min_fraction`; else hold."""
    feature: str = "action"
    axes: tuple[int, int, int, int] = (0, 1, 2, 3)
    scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    delta: bool = False
    min_fraction: float = 0.5


@dataclass(frozen=True)
class Vector:
    """A continuous vector of a control step or a sensor reading: each element's name and unit. `gripper` names
    the element that is the gripper's opening (closing, opening and holding are primitives a labeller reads);
    `mode` says what an action vector's values command (positions to go to, as LeRobot's joint-space arms record).
    `grippers` lists every gripper element where there are several (a dual arm; `gripper` is the first); `groups`
    (an action vector's) names the parts of the robot whose motion is one primitive, {name: elements}; `pose` the
    three elements that are the end effector's x, y, z where their names do not say so."""
    names: tuple[str, ...]
    units: tuple[str, ...]
    gripper: str | None = None
    mode: str = "position"
    grippers: tuple[str, ...] = ()
    groups: tuple[tuple[str, tuple[str, ...]], ...] = ()
    pose: tuple[str, ...] | None = None

    def __post_init__(self):   # `gripper` decides: none means none, another one replaces the list
        if not self.gripper:
            object.__setattr__(self, "grippers", ())
        elif self.gripper not in self.grippers:
            object.__setattr__(self, "grippers", (self.gripper,))

    @property
    def size(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)


@dataclass(frozen=True)
class Sensor:
    """One sensor stream of the task: its stream name, kind (image, depth, audio or vector), nominal rate and, for
    a vector sensor (a wrench, joint efforts), its elements."""
    name: str
    kind: str
    rate_hz: float | None = None
    vector: Vector | None = None
    description: str = ""


@dataclass(frozen=True)
class TaskSpec:
    name: str
    path: str
    control_hz: float
    modalities: tuple[str, ...]
    stages: tuple[str, ...]
    actions: tuple[Action, ...]
    rules: dict[str, RuleSet]
    default_rules: str
    parameters: dict[str, Parameter]
    description: str
    sim: str | None = None
    test_sim: dict = field(default_factory=dict)   # simulator parameters of the test distribution (`eval --test-range`)
    continuous_actions: ContinuousActions | None = None   # how imported continuous actions map onto `actions`
    # cameras that never move relative to the workspace (a tripod facing the base): the trainer gives their frames
    # no random crop, so where a thing sits in the image stays what it says (`msbot train --fixed-view` overrides)
    fixed_cameras: tuple[str, ...] = ()
    # the brief history T: frames of each modality in one observation (None: the paper's 6, over the last 3 s)
    frames: int | None = None
    sensors: dict[str, Sensor] = field(default_factory=dict)   # every modality's declaration, in modality order
    action_vector: Vector | None = None   # [action]: a control step's continuous action vector
    state: Vector | None = None           # [state]: the robot's proprioception vector
    sources: dict = field(default_factory=dict)   # [sources.NAME]: how an importer maps its source onto this spec
    source: str = field(default="", repr=False)   # the TOML text, stored in every episode

    @property
    def discrete(self) -> bool:
        """Whether a control step is one of named actions (what MS-Bot trains on)."""
        return bool(self.actions)

    @cached_property
    def vocabulary(self) -> Vocabulary:
        """The names (and descriptions) of the task's motion primitives: its named actions, or what its action
        vector's parts and gripper do (collector.format.primitives)."""
        return vocabulary(self.actions, self.action_vector, self.state)

    def kind(self, stream: str) -> str:
        return self.sensors[stream].kind

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(m for m in self.modalities if self.sensors[m].kind in ("image", "depth"))

    @property
    def num_actions(self) -> int:
        return len(self.actions)

    @property
    def num_stages(self) -> int:
        return len(self.stages)

    def action(self, name_or_id: str | int) -> Action:
        for a in self.actions:
            if a.name == name_or_id or a.id == name_or_id:
                return a
        raise KeyError(f"task {self.name!r} has no action {name_or_id!r}")

    @property
    def hold(self) -> Action:
        for a in self.actions:
            if a.is_hold:
                return a
        raise SpecError(f"task {self.name}: its actions are continuous vectors; it has no named hold action")

    def moves_from_vectors(self, vectors) -> np.ndarray:
        """Continuous action vectors (one row per step) as moves [dx_mm, dy_mm, dz_mm, dphi_deg], by the spec's
        [continuous_actions]."""
        c = self.continuous_actions
        v = np.asarray(vectors, dtype=np.float64).reshape(len(vectors), -1)
        moves = np.zeros((len(v), 4))
        for k, (i, scale) in enumerate(zip(c.axes, c.scale)):
            if i >= 0:
                moves[:, k] = v[:, i] * scale
        if c.delta:
            moves = np.vstack([np.diff(moves, axis=0), np.zeros((1, 4))]) if len(moves) else moves
        return moves

    def actions_from_vectors(self, vectors) -> np.ndarray:
        """Action ids for continuous action vectors (one row per step), by the spec's [continuous_actions]."""
        c = self.continuous_actions
        moves = self.moves_from_vectors(vectors)
        steps = np.array([a.step for a in self.actions], dtype=np.float64)            # (A, 4)
        with np.errstate(divide="ignore", invalid="ignore"):
            cover = np.where(steps != 0, moves[:, None, :] / steps[None], 0.0).sum(axis=2)   # (n, A)
        best = cover.argmax(axis=1)
        ids = np.array([a.id for a in self.actions])[best]
        return np.where(cover.max(axis=1) >= c.min_fraction, ids, self.hold.id)

    def action_for_signs(self, signs) -> Action:
        """The action whose step has this sign pattern (how scripted experts' moves map onto the spec)."""
        signs = tuple(int(s) for s in signs)
        for a in self.actions:
            if a.signs == signs:
                return a
        raise KeyError(f"task {self.name!r} has no action moving {signs}")

    def key_map(self) -> dict[str, Action]:
        return {a.key: a for a in self.actions if a.key}

    def resolve_params(self, given: dict[str, str] | None = None) -> dict[str, object]:
        """Defaults overlaid with user values (strings from the CLI are parsed to the declared values' type)."""
        out = {name: p.default for name, p in self.parameters.items()}
        for key, raw in (given or {}).items():
            if key not in self.parameters:
                raise SpecError(f"task {self.name}: unknown parameter {key!r} "
                                f"(known: {', '.join(self.parameters) or 'none'})")
            p = self.parameters[key]
            value = _coerce(raw, p.values)
            if value not in p.values:
                raise SpecError(f"task {self.name}: parameter {key}={raw} is not one of "
                                f"{', '.join(map(str, p.values))}")
            out[key] = value
        return out

    def rule_set(self, name: str | None = None) -> RuleSet:
        if not self.rules:
            raise SpecError(f"{self.path}: task {self.name} has no rule sets; label it by change points or an "
                            "LLM, or add a [rules.NAME] table to its spec")
        name = name or self.default_rules
        if name not in self.rules:
            raise SpecError(f"task {self.name}: no rule set {name!r} (has {', '.join(self.rules)})")
        return self.rules[name]


def _coerce(raw, values):
    if not isinstance(raw, str) or not values:
        return raw
    kind = type(values[0])
    try:
        return kind(float(raw)) if kind is int and float(raw).is_integer() else kind(raw)
    except ValueError:
        return raw


def available_tasks() -> list[str]:
    return sorted(p.stem for p in TASKS_DIR.glob("*.toml"))


def load_task(name_or_path: str | Path) -> TaskSpec:
    """Load a task by name (a file in collector/tasks/) or by the path of a spec file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = TASKS_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise SpecError(f"unknown task {name_or_path!r} (known: {', '.join(available_tasks())}; "
                            "or give the path of a .toml spec)")
    try:
        text = path.read_text()
    except OSError as e:
        raise SpecError(f"{path}: cannot read task spec ({e.strerror})") from None
    return parse_task(text, str(path))


def parse_task(text: str, path: str = "<spec>") -> TaskSpec:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: not valid TOML ({e})") from None
    return _Parser(path, doc, text).task()


class _Parser:
    """Validates a spec document, failing with one message that names the file and the field."""

    def __init__(self, path: str, doc: dict, text: str):
        self.path, self.doc, self.text = path, doc, text

    def fail(self, fld: str, msg: str):
        raise SpecError(f"{self.path}: field '{fld}': {msg}")

    def get(self, obj: dict, key: str, kind, where: str, default=...):
        fld = f"{where}.{key}" if where else key
        if key not in obj:
            if default is ...:
                self.fail(fld, "is missing")
            return default
        value = obj[key]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
            self.fail(fld, f"must be {getattr(kind, '__name__', kind)}, got {type(value).__name__}")
        return value

    def task(self) -> TaskSpec:
        d = self.doc
        known = {"name", "control_hz", "modalities", "stages", "default_rules", "sim", "test_sim", "description",
                 "actions", "parameters", "rules", "continuous_actions", "fixed_cameras", "frames", "sensors",
                 "action", "state", "sources"}
        for key in d:
            if key not in known:
                self.fail(key, f"unknown field (known: {', '.join(sorted(known))})")
        name = self.get(d, "name", str, "")
        hz = self.get(d, "control_hz", float, "")
        if hz <= 0:
            self.fail("control_hz", "must be positive")
        modalities = tuple(self.get(d, "modalities", list, "", []))
        sensors = self.sensors(modalities, self.get(d, "sensors", dict, "", {}))
        stages = tuple(self.get(d, "stages", list, ""))
        if not stages or len(set(stages)) != len(stages) or not all(isinstance(s, str) and s for s in stages):
            self.fail("stages", "must be a list of distinct stage names")
        action_vector = self.vector(d["action"], "action", action=True) if "action" in d else None
        state = self.vector(d["state"], "state") if "state" in d else None
        actions = self.actions(self.get(d, "actions", list, "", [])) if "actions" in d or action_vector is None \
            else ()
        fixed = tuple(self.get(d, "fixed_cameras", list, "", []))
        for i, m in enumerate(fixed):
            if m not in modalities or sensors[m].kind not in ("image", "depth"):
                self.fail(f"fixed_cameras[{i}]", f"{m!r} is not a camera modality of this task "
                                                 f"({', '.join(x for x in modalities if sensors[x].kind in ('image', 'depth'))})")
        frames = self.get(d, "frames", int, "", None)
        if frames is not None and not 1 <= frames <= MAX_FRAMES:
            self.fail("frames", f"must be between 1 and {MAX_FRAMES}, got {frames}")
        params = {k: self.parameter(k, v) for k, v in self.get(d, "parameters", dict, "", {}).items()}
        rules_doc = self.get(d, "rules", dict, "", {})
        voc = vocabulary(actions, action_vector, state)
        rules = {k: self.rule_set(k, v, stages, actions, voc) for k, v in rules_doc.items()}
        default_rules = self.get(d, "default_rules", str, "", next(iter(rules), ""))
        if rules and default_rules not in rules:
            self.fail("default_rules", f"{default_rules!r} is not a rule set (have {', '.join(rules)})")
        sources = self.get(d, "sources", dict, "", {})
        for key, table in sources.items():
            if not isinstance(table, dict):
                self.fail(f"sources.{key}", "must be a table")
        return TaskSpec(name=name, path=self.path, control_hz=hz, modalities=modalities, stages=stages,
                        actions=actions, rules=rules, default_rules=default_rules, parameters=params,
                        description=self.get(d, "description", str, "", "").strip(),
                        sim=self.get(d, "sim", str, "", None), test_sim=self.get(d, "test_sim", dict, "", {}),
                        continuous_actions=self.continuous(d.get("continuous_actions")), fixed_cameras=fixed,
                        frames=frames, sensors=sensors, action_vector=action_vector, state=state,
                        sources=sources, source=self.text)

    def sensors(self, modalities: tuple, tables: dict) -> dict[str, Sensor]:
        """Every modality's Sensor: the paper's four by their names, any other from its [sensors.NAME] table."""
        out = {}
        for i, m in enumerate(modalities):
            where = f"modalities[{i}]"
            if not isinstance(m, str) or not STREAM_NAME.match(m):
                self.fail(where, f"{m!r} is not a stream name (lower-case letters, digits and _, a letter first)")
            if m in RESERVED_STREAMS:
                self.fail(where, f"{m!r} is a stream the episode format names itself "
                                 f"({', '.join(RESERVED_STREAMS)})")
            if m in out:
                self.fail(where, f"{m!r} is listed twice")
            if m not in tables and m not in CLASSIC_KINDS:
                self.fail(where, f"{m!r} is not one of {', '.join(MODALITIES)}; declare its kind in a "
                                 f"[sensors.{m}] table ({', '.join(SENSOR_KINDS)})")
            out[m] = Sensor(m, CLASSIC_KINDS.get(m, ""))
        for name, t in tables.items():
            where = f"sensors.{name}"
            if name not in out:
                self.fail(where, f"{name!r} is not listed in modalities")
            if not isinstance(t, dict):
                self.fail(where, "must be a table")
            for key in t:
                if key not in ("kind", "rate_hz", "names", "units", "description"):
                    self.fail(f"{where}.{key}", "unknown field (known: description, kind, names, rate_hz, units)")
            kind = self.get(t, "kind", str, where, CLASSIC_KINDS.get(name, ...))
            if kind not in SENSOR_KINDS:
                self.fail(f"{where}.kind", f"{kind!r} is not one of {', '.join(SENSOR_KINDS)}")
            rate = self.get(t, "rate_hz", float, where, None)
            if rate is not None and rate <= 0:
                self.fail(f"{where}.rate_hz", "must be positive")
            vec = None
            if kind == "vector":
                vec = self.vector({k: t[k] for k in ("names", "units") if k in t}, where)
            elif "names" in t or "units" in t:
                self.fail(f"{where}.names", f"only a vector sensor names its elements, not a {kind} one")
            out[name] = Sensor(name, kind, rate, vec, self.get(t, "description", str, where, ""))
        return out

    def vector(self, t, where: str, action: bool = False) -> Vector:
        if not isinstance(t, dict):
            self.fail(where, "must be a table")
        allowed = ("names", "units", "gripper", "mode", "groups", "pose") if action else \
            ("names", "units", "gripper", "pose")
        for key in t:
            if key not in allowed:
                self.fail(f"{where}.{key}", f"unknown field (known: {', '.join(sorted(allowed))})")
        names = self.get(t, "names", list, where)
        if not names or not all(isinstance(n, str) and n for n in names):
            self.fail(f"{where}.names", "must list the vector's element names")
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            self.fail(f"{where}.names", f"{dup!r} is listed twice")
        units = t.get("units", "unknown")
        units = [units] * len(names) if isinstance(units, str) else units
        if not isinstance(units, list) or len(units) != len(names):
            self.fail(f"{where}.units", f"must be one unit, or a list of {len(names)} (one per element)")
        for i, u in enumerate(units):
            if u not in UNITS:
                self.fail(f"{where}.units[{i}]", f"{u!r} is not a unit ({', '.join(UNITS)})")
        grippers = t.get("gripper", [])
        grippers = [grippers] if isinstance(grippers, str) else grippers
        if not isinstance(grippers, list) or not all(isinstance(g, str) for g in grippers):
            self.fail(f"{where}.gripper", "must be an element name, or a list of them (one per gripper)")
        for g in grippers:
            if g not in names:
                self.fail(f"{where}.gripper", f"{g!r} is not one of its names")
        if len(set(grippers)) != len(grippers):
            self.fail(f"{where}.gripper", "names an element twice")
        mode = self.get(t, "mode", str, where, "position")
        if mode not in VECTOR_MODES:
            self.fail(f"{where}.mode", f"{mode!r} is not one of {', '.join(VECTOR_MODES)}")
        pose = self.get(t, "pose", list, where, None)
        if pose is not None:
            if len(pose) != 3 or not all(p in names for p in pose) or len(set(pose)) != 3:
                self.fail(f"{where}.pose", f"must name the end effector's x, y and z: three of {', '.join(names)}")
            if set(pose) & set(grippers):
                self.fail(f"{where}.pose", "a gripper element is not the end effector's position")
        groups = self.groups(t.get("groups"), f"{where}.groups", names, grippers) if "groups" in t else ()
        return Vector(tuple(names), tuple(units), grippers[0] if grippers else None, mode, tuple(grippers), groups,
                      tuple(pose) if pose else None)

    def groups(self, table, where: str, names: list, grippers: list) -> tuple:
        """{group: [elements]}: every element but the grippers in exactly one group (by its name, or by its name
        without a `.pos` suffix)."""
        if not isinstance(table, dict) or not table:
            self.fail(where, "must be a table of groups, e.g. { arm = [\"shoulder_pan\", ...], wrist = [...] }")
        by_short = {short_name(n): n for n in names}
        out, owner = [], {}
        for gname, elements in table.items():
            gw = f"{where}.{gname}"
            if not STREAM_NAME.match(gname) or gname in (STILL, "gripper"):
                self.fail(gw, f"{gname!r} is not a group name (lower-case letters, digits and _; not "
                              f"{STILL!r} or 'gripper')")
            if not isinstance(elements, list) or not elements or not all(isinstance(e, str) for e in elements):
                self.fail(gw, "must list the group's elements")
            full = []
            for e in elements:
                n = e if e in names else by_short.get(e)
                if n is None:
                    self.fail(gw, f"{e!r} is not one of the vector's names ({', '.join(names)})")
                if n in grippers:
                    self.fail(gw, f"{e!r} is the gripper; its closing and opening are primitives of their own")
                if n in owner:
                    self.fail(gw, f"{e!r} is already in group {owner[n]!r}")
                owner[n] = gname
                full.append(n)
            out.append((gname, tuple(full)))
        left = [n for n in names if n not in owner and n not in grippers]
        if left:
            self.fail(where, f"{left[0]!r} is in no group (every element but the gripper belongs to one)")
        return tuple(out)

    def continuous(self, c) -> ContinuousActions | None:
        if c is None:
            return None
        where = "continuous_actions"
        if not isinstance(c, dict):
            self.fail(where, "must be a table")
        for key in c:
            if key not in ("feature", "axes", "scale", "delta", "min_fraction"):
                self.fail(f"{where}.{key}", "unknown field (known: axes, delta, feature, min_fraction, scale)")
        axes = self.get(c, "axes", list, where, [0, 1, 2, 3])
        scale = self.get(c, "scale", list, where, [1.0, 1.0, 1.0, 1.0])
        if len(axes) != 4 or not all(isinstance(i, int) and i >= -1 for i in axes):
            self.fail(f"{where}.axes", "must be 4 element indices (dx_mm, dy_mm, dz_mm, dphi_deg), -1 for none")
        if len(scale) != 4 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in scale):
            self.fail(f"{where}.scale", "must be 4 numbers (to mm, mm, mm, deg)")
        frac = self.get(c, "min_fraction", float, where, 0.5)
        if not 0 < frac <= 1:
            self.fail(f"{where}.min_fraction", "must lie in (0, 1]")
        return ContinuousActions(self.get(c, "feature", str, where, "action"), tuple(axes),
                                 tuple(float(x) for x in scale), self.get(c, "delta", bool, where, False), frac)

    def actions(self, items: list) -> tuple[Action, ...]:
        out, keys = [], {}
        for i, a in enumerate(items):
            where = f"actions[{i}]"
            if not isinstance(a, dict):
                self.fail(where, "must be a table")
            for key in a:
                if key not in ("name", "key", "step", "description"):
                    self.fail(f"{where}.{key}", "unknown field (known: name, key, step, description)")
            name = self.get(a, "name", str, where)
            key = self.get(a, "key", str, where, None)
            step = self.get(a, "step", dict, where, {})
            for k, v in step.items():
                if k not in STEP_FIELDS:
                    self.fail(f"{where}.step.{k}", f"unknown step field (known: {', '.join(STEP_FIELDS)})")
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    self.fail(f"{where}.step.{k}", "must be a number")
            vec = tuple(float(step.get(k, 0.0)) for k in STEP_FIELDS)
            if key is not None:
                key = key.lower()
                if key in EPISODE_KEYS:
                    self.fail(f"{where}.key", f"{key!r} is reserved for episode control ({EPISODE_KEYS[key]})")
                if len(key) != 1 and key not in KEY_NAMES:
                    self.fail(f"{where}.key", f"{key!r} is not a key (a single character or one of "
                              f"{', '.join(sorted(KEY_NAMES))})")
                if key in keys:
                    self.fail(f"{where}.key", f"{key!r} is already bound to action {keys[key]!r}")
                keys[key] = name
            if any(o.name == name for o in out):
                self.fail(f"{where}.name", f"duplicate action name {name!r}")
            if sum(1 for s in vec if s) > 1:
                self.fail(f"{where}.step", "an action moves along one axis only")
            out.append(Action(i, name, key, vec, self.get(a, "description", str, where, "")))
        if not out:
            self.fail("actions", "must list at least one action")
        holds = [a for a in out if a.is_hold]
        if len(holds) != 1:
            self.fail("actions", f"must have exactly one hold action (no step), found {len(holds)}")
        if holds[0].key:
            self.fail(f"actions[{holds[0].id}].key", "the hold action has no key: no key pressed means hold")
        signs = [a.signs for a in out]
        if len(set(signs)) != len(signs):
            self.fail("actions", "two actions move in the same direction")
        return tuple(out)

    def parameter(self, name: str, p) -> Parameter:
        where = f"parameters.{name}"
        if not isinstance(p, dict):
            self.fail(where, "must be a table")
        values = tuple(self.get(p, "values", list, where))
        if not values:
            self.fail(f"{where}.values", "must list the allowed values")
        default = p.get("default", values[0])
        if default not in values:
            self.fail(f"{where}.default", f"{default!r} is not one of the allowed values")
        return Parameter(name, values, default, self.get(p, "condition", bool, where, False),
                         self.get(p, "description", str, where, ""))

    def rule_set(self, name: str, r, stages, actions, voc: Vocabulary) -> RuleSet:
        where = f"rules.{name}"
        if not isinstance(r, dict):
            self.fail(where, "must be a table")
        items = self.get(r, "boundaries", list, where)
        if len(items) != len(stages) - 1:
            self.fail(f"{where}.boundaries", f"needs {len(stages) - 1} boundaries for {len(stages)} stages, "
                      f"has {len(items)}")
        names = {a.name for a in actions}
        out = []
        for i, b in enumerate(items):
            bw = f"{where}.boundaries[{i}]"
            if not isinstance(b, dict):
                self.fail(bw, "must be a table")
            for key in b:
                if key not in ("enters", "at", "actions", "primitives", "after", "offset"):
                    self.fail(f"{bw}.{key}", "unknown field (known: actions, after, at, enters, offset, primitives)")
            enters = self.get(b, "enters", str, bw)
            if enters != stages[i + 1]:
                self.fail(f"{bw}.enters", f"expected stage {stages[i + 1]!r} (stages are in order)")
            at = self.get(b, "at", str, bw, "first")
            if at not in ("first", "last"):
                self.fail(f"{bw}.at", "must be 'first' or 'last'")
            if ("actions" in b) == ("primitives" in b):
                self.fail(bw, "needs one of 'actions' (named actions) or 'primitives' (motion primitives, "
                              "patterns like \"gripper close\" or \"arm *\")")
            acts, patterns = (), ()
            if "actions" in b:
                if not actions:
                    self.fail(f"{bw}.actions", "this task has no named actions (its actions are vectors); write "
                                               "'primitives' (see `msbot label primitives`)")
                acts = tuple(self.get(b, "actions", list, bw))
                for a in acts:
                    if a not in names:
                        self.fail(f"{bw}.actions", f"unknown action {a!r} (known: {', '.join(sorted(names))})")
                prims = acts
            else:
                patterns = tuple(self.get(b, "primitives", list, bw))
                prims = self.primitive_patterns(patterns, f"{bw}.primitives", voc)
            after = self.primitive_patterns(tuple(self.get(b, "after", list, bw)), f"{bw}.after", voc) \
                if "after" in b else ()
            out.append(Boundary(enters, at, acts, self.get(b, "offset", int, bw, 0), prims, after, patterns))
        trim = self.get(r, "trim_leading_holds", int, where, 0)
        return RuleSet(name, tuple(out), trim)

    def primitive_patterns(self, patterns: tuple, where: str, voc: Vocabulary) -> tuple[str, ...]:
        """The primitive names the patterns match, in vocabulary order; a pattern matching none fails."""
        if not patterns:
            self.fail(where, "must list at least one primitive")
        found = set()
        for p in patterns:
            if not isinstance(p, str):
                self.fail(where, f"{p!r} is not a primitive name or pattern")
            hit = voc.match(p)
            if not hit:
                self.fail(where, f"unknown primitive {p!r} (known: {', '.join(voc.names)}; a group's name or a "
                                 "glob like \"arm *\" matches several)")
            found.update(hit)
        return tuple(n for n in voc.names if n in found)


# ---------------------------------------------------------------- starting specs (what importers write)

def _toml(value) -> str:
    """A TOML value for strings, numbers, booleans and lists of them (JSON's escapes are TOML's)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return json.dumps(str(value), ensure_ascii=False)


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k, ensure_ascii=False)


def _inline(value) -> str:
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_key(k)} = {_inline(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)) and any(isinstance(v, dict) for v in value):
        return "[" + ", ".join(_inline(v) for v in value) + "]"
    return _toml(value)


def toml_document(doc: dict, prefix: str = "") -> str:
    """A parsed spec document (tomllib's dict) as TOML again: plain keys first, then tables and arrays of tables
    (comments are not kept). `parse_task` reads back what it writes."""
    plain = [f"{_key(k)} = {_inline(v)}" for k, v in doc.items()
             if not isinstance(v, dict) and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))]
    out = ["\n".join(plain)] if plain else []
    for k, v in doc.items():
        name = f"{prefix}{_key(k)}"
        if isinstance(v, dict):
            out.append(f"[{name}]\n" + toml_document(v, f"{name}.").rstrip("\n"))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            out += [f"[[{name}]]\n" + "\n".join(f"{_key(a)} = {_inline(b)}" for a, b in x.items()) for x in v]
    return "\n\n".join(o for o in out if o) + "\n"


def _vector_lines(v: Vector, action: bool = False, sensor: bool = False) -> list[str]:
    units = v.units[0] if len(set(v.units)) == 1 else list(v.units)
    lines = [f"names = {_toml(v.names)}", f"units = {_toml(units)}"]
    if v.gripper and not sensor:
        lines.append(f"gripper = {_toml(v.grippers[0] if len(v.grippers) == 1 else list(v.grippers))}")
    if action:
        lines.append(f"mode = {_toml(v.mode)}")
    if v.pose and not sensor:
        lines.append(f"pose = {_toml(list(v.pose))}")
    if v.groups and action:
        lines.append("groups = { " + ", ".join(f"{g} = {_toml(list(e))}" for g, e in v.groups) + " }")
    return lines


def spec_text(name: str, control_hz: float, stages, description: str = "", sensors=(), action: Vector | None = None,
              state: Vector | None = None, sources: dict | None = None, notes=()) -> str:
    """A starting spec, as TOML, for data an importer found: what it read from the source's own metadata, with
    `notes` (one comment line each) saying what the user should check. `parse_task` accepts what it returns."""
    out = [f"# Task spec written by an importer from its source's own metadata. Edit it: give the stages their "
           "names,", "# check the units, and describe the task for the LLM labeller."]
    out += [f"# {n}" for n in notes]
    out += [f"name = {_toml(name)}", f"control_hz = {_toml(float(control_hz))}",
            f"stages = {_toml(list(stages))}", f"modalities = {_toml([s.name for s in sensors])}",
            f'description = """\n{(description or "(no description in the source)").strip()}\n"""']
    for s in sensors:
        if s.name in CLASSIC_KINDS and s.rate_hz is None and not s.description:
            continue
        out += ["", f"[sensors.{s.name}]", f"kind = {_toml(s.kind)}"]
        if s.rate_hz:
            out.append(f"rate_hz = {_toml(float(s.rate_hz))}")
        if s.description:
            out.append(f"description = {_toml(s.description)}")
        if s.vector is not None:
            out += _vector_lines(s.vector, sensor=True)
    if action is not None:
        out += ["", "[action]"] + _vector_lines(action, action=True)
    if state is not None:
        out += ["", "[state]"] + _vector_lines(state)
    for key, table in (sources or {}).items():
        out += ["", f"[sources.{key}]"] + [f"{k} = {_toml(v)}" for k, v in table.items()]
    return "\n".join(out) + "\n"
