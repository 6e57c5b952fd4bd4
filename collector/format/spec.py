"""Task specs: one declarative TOML file per task (see collector/tasks/*.toml).

A spec names the task's actions (with key bindings and Cartesian steps), its stages in order, the rules that place
stage boundaries in an action sequence, its modalities, its parameters and the text that describes it to an LLM.
Nothing else in the toolkit knows a task by name: a new task is a new spec file.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SpecError

TASKS_DIR = Path(__file__).parent.parent / "tasks"
MODALITIES = ("rgb", "depth", "tactile", "audio")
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
    at: str               # "first" or "last" occurrence of one of `actions` after the previous boundary
    actions: tuple[str, ...]
    offset: int = 0       # steps added to the found index (the code's "after the last +phi" is offset 1)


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
    source: str = field(default="", repr=False)   # the TOML text, stored in every episode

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
        return next(a for a in self.actions if a.is_hold)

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
                 "actions", "parameters", "rules", "continuous_actions", "fixed_cameras", "frames"}
        for key in d:
            if key not in known:
                self.fail(key, f"unknown field (known: {', '.join(sorted(known))})")
        name = self.get(d, "name", str, "")
        hz = self.get(d, "control_hz", float, "")
        if hz <= 0:
            self.fail("control_hz", "must be positive")
        modalities = tuple(self.get(d, "modalities", list, ""))
        for i, m in enumerate(modalities):
            if m not in MODALITIES:
                self.fail(f"modalities[{i}]", f"{m!r} is not one of {', '.join(MODALITIES)}")
        if not modalities:
            self.fail("modalities", "must name at least one modality")
        stages = tuple(self.get(d, "stages", list, ""))
        if len(stages) < 2 or len(set(stages)) != len(stages) or not all(isinstance(s, str) for s in stages):
            self.fail("stages", "must be a list of at least two distinct stage names")
        actions = self.actions(self.get(d, "actions", list, ""))
        fixed = tuple(self.get(d, "fixed_cameras", list, "", []))
        for i, m in enumerate(fixed):
            if m not in modalities or m == "audio":
                self.fail(f"fixed_cameras[{i}]", f"{m!r} is not a camera modality of this task "
                                                 f"({', '.join(x for x in modalities if x != 'audio')})")
        frames = self.get(d, "frames", int, "", None)
        if frames is not None and not 1 <= frames <= MAX_FRAMES:
            self.fail("frames", f"must be between 1 and {MAX_FRAMES}, got {frames}")
        params = {k: self.parameter(k, v) for k, v in self.get(d, "parameters", dict, "", {}).items()}
        rules_doc = self.get(d, "rules", dict, "")
        if not rules_doc:
            self.fail("rules", "must define at least one rule set")
        rules = {k: self.rule_set(k, v, stages, actions) for k, v in rules_doc.items()}
        default_rules = self.get(d, "default_rules", str, "", next(iter(rules)))
        if default_rules not in rules:
            self.fail("default_rules", f"{default_rules!r} is not a rule set (have {', '.join(rules)})")
        return TaskSpec(name=name, path=self.path, control_hz=hz, modalities=modalities, stages=stages,
                        actions=actions, rules=rules, default_rules=default_rules, parameters=params,
                        description=self.get(d, "description", str, "").strip(),
                        sim=self.get(d, "sim", str, "", None), test_sim=self.get(d, "test_sim", dict, "", {}),
                        continuous_actions=self.continuous(d.get("continuous_actions")), fixed_cameras=fixed,
                        frames=frames, source=self.text)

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

    def rule_set(self, name: str, r, stages, actions) -> RuleSet:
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
            enters = self.get(b, "enters", str, bw)
            if enters != stages[i + 1]:
                self.fail(f"{bw}.enters", f"expected stage {stages[i + 1]!r} (stages are in order)")
            at = self.get(b, "at", str, bw, "first")
            if at not in ("first", "last"):
                self.fail(f"{bw}.at", "must be 'first' or 'last'")
            acts = tuple(self.get(b, "actions", list, bw))
            for a in acts:
                if a not in names:
                    self.fail(f"{bw}.actions", f"unknown action {a!r} (known: {', '.join(sorted(names))})")
            out.append(Boundary(enters, at, acts, self.get(b, "offset", int, bw, 0)))
        trim = self.get(r, "trim_leading_holds", int, where, 0)
        return RuleSet(name, tuple(out), trim)
