"""What a training run is: its configuration (TrainConfig, RunConfig; the presets and files it is read from, the
`--set` texts that change it, each checked against the dataclasses' fields and types; the TOML that --print-config
writes) and, once trained, its directory read back (load_run). trainer/train.py trains; trainer/infer.py and trainer/evaluate.py read runs through this
module, so the training loop may call the closed loop (its rollouts) without an import cycle."""
from __future__ import annotations

import difflib
import json
import math
import tomllib
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch

from collector import UserError

from .model import ABLATIONS, METHODS, Augment, LossConfig, ModelConfig, build_model

@dataclass
class TrainConfig:
    epochs: int = 75
    batch_size: int = 32
    lr: float = 1e-4
    lr_step: int = 2              # epochs between learning-rate decays (paper; the code used 3)
    lr_gamma: float = 0.9
    warmup_epochs: int = 1        # then the stage tokens are set to the per-stage mean state token
    stage_samples: int | None = None  # that mean over at most this many training samples per stage, evenly spread
    #   (None: all). 512 is within ~1 % of the full mean and 6x quicker, but pouring MS-Bot seed 1 erred 13.34 g
    #   with it against 7.70 g with all (README, "stage tokens")
    seed: int = 0
    device: str = "cpu"
    threads: int = 0              # torch CPU threads; 0: all cores this process may use
    precision: str = "auto"       # autocast: auto (bf16 where native: CUDA, AVX512-BF16/AMX CPUs) | fp32 | bf16
    max_batches: int | None = None   # per epoch (dry runs, tests)
    eval_batch_size: int = 64
    val_episodes: int | None = None   # validate on this many validation episodes, evenly spread (None: all)
    select: str = "onset"         # best.pt by: onset (validation onset error, lower) | decisions (onset + stop
    #   error, lower) | acc (validation accuracy) | rollout (the closed-loop rollouts' score, needs rollouts)
    rollouts: int = 0             # closed-loop episodes per task setting in the simulator after every epoch past the
    #   warm-up (and after the last), with seeds of their own (ROLLOUT_SEED): the task done, not the next action
    #   guessed, as diffusion_policy scores its checkpoints; their scores go to metrics.jsonl as rollout_*
    rollout_seconds: float | None = None   # a rollout's time limit (None: msbot eval's, 1.5 x the longest demo)
    # how the rollouts act, as EvalConfig's fields of that name (temperature, prior_correction, prior_by,
    #   stage_temperature, stage_prior; empty: argmax, as the paper acts): a checkpoint is chosen by the decoding
    #   it will be evaluated with, since one that never tilts back by argmax may pour to the gram when drawn
    rollout_decoding: dict = field(default_factory=dict)
    balance: float = 0.0          # draw samples with probability ~ frequency(action)^-balance (0: uniform
    #   shuffling; 1: every action equally often); the rare stage-ending actions are otherwise a few per batch
    balance_by: str = "action"    # the classes balanced sampling evens out: action | stage_action
    ema: float = 0.0              # decay of an exponential moving average of the weights, updated every batch;
    #   validation, best.pt and inference use the average (0: off, the last weights)


@dataclass
class RunConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: Augment = field(default_factory=Augment)

    def to_dict(self) -> dict:
        return {"model": asdict(self.model), "train": asdict(self.train), "loss": asdict(self.loss),
                "augment": asdict(self.augment)}

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        def make(kind, values):
            names = {f.name for f in fields(kind)}
            return kind(**{k: tuple(v) if isinstance(v, list) and k != "jitter" else v
                           for k, v in values.items() if k in names})
        aug = d.get("augment", {})
        return cls(make(ModelConfig, d["model"]), make(TrainConfig, d["train"]), make(LossConfig, d["loss"]),
                   Augment({k: tuple(v) for k, v in aug.get("jitter", {}).items()},
                           tuple(aug.get("default", Augment().default)), tuple(aug.get("fixed") or ())))


CONFIGS = Path(__file__).with_name("configs")   # the presets, shipped with the package: NAME.toml
# keys of a run's config.json beside its configuration: what it was trained on, not how
RUN_RECORD = {"format", "trainset", "task", "info", "preprocess", "spec", "action_prior", "episodes", "machine"}
SECTIONS = ("model", "train", "loss", "augment")


def preset_names() -> list[str]:
    return sorted(p.stem for p in CONFIGS.glob("*.toml"))


def read_config(source: str | Path) -> tuple[dict, str]:
    """(its sections, its name in messages) of `--config`: a preset's name, a TOML file, or a run's config.json
    (or the run's directory), whose configuration repeats that run."""
    path = Path(source)
    if path.is_dir() and (path / "config.json").is_file():
        path = path / "config.json"
    else:
        path = preset_file(source, CONFIGS, "--config", preset_names(), "or a .toml file, or a run's config.json")
    where = path.name if path.parent == CONFIGS else str(path)
    try:
        if path.suffix == ".json":
            values = json.loads(path.read_text())
            values = {k: v for k, v in values.items() if k not in RUN_RECORD}
        else:
            values = tomllib.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:   # JSONDecodeError and TOMLDecodeError are ValueErrors
        raise UserError(f"{where}: not a configuration ({e})") from None
    return values, where


def make_config(method: str | None = "msbot", ablate: str | None = None, preset: str | Path = "small",
                sets=(), **overrides) -> RunConfig:
    """A configuration: the preset or file `preset` (trainer/configs/NAME.toml, a TOML file, a run's config.json)
    over the defaults (the paper's), then its [method.NAME] tables for the method and ablation, then `overrides`
    as section__field=value (e.g. train__epochs=3; None: left unset, as the CLI's options), then `sets`, the
    command line's "section.field=value" texts. method, ablate None: the file's."""
    values, where = read_config(preset)
    per_method = values.pop("method", {})
    cfg = RunConfig()
    apply(cfg, values, where)
    if method is not None:
        cfg.model.method = method
    if ablate is not None:
        cfg.model.ablate = ablate
    if not isinstance(per_method, dict):
        raise UserError(f"{where}: 'method' holds a table per method or ablation ([method.msbot.model])")
    for name, table in per_method.items():
        if name not in METHODS + ABLATIONS or not isinstance(table, dict):
            raise UserError(f"{where}: [method.{name}]: not a table of a method or an ablation "
                            f"({', '.join(METHODS + ABLATIONS)})")
    for name in (cfg.model.method, cfg.model.ablate):   # the method's, then its ablation's
        if name in per_method:
            apply(cfg, per_method[name], f"{where} [method.{name}]")
    for key, v in overrides.items():
        if v is not None:
            override(cfg, key.replace("__", "."), v)
    for text in sets:
        set_text(cfg, text)
    if cfg.augment.fixed is not None:   # a fixed camera is neither cropped nor jittered (train() fixes the
        cfg.augment.fix(cfg.augment.fixed)   # spec's fixed cameras where none are named)
    check(cfg)
    return cfg


def apply(cfg: RunConfig, values: dict, where: str):
    """A file's sections onto cfg, every name and type checked."""
    for section, part in values.items():
        if section not in SECTIONS or not isinstance(part, dict):
            raise UserError(f"{where}: {section!r} is not a section of the configuration (sections: "
                            f"{', '.join(SECTIONS)})")
        for name, v in part.items():
            override(cfg, f"{section}.{name}", v, where)


def override(cfg: RunConfig, key: str, value, where: str = "config"):
    """Set the field section.field, None included; key.k sets the key k of a table field (train.rollout_decoding,
    augment.jitter). A name that is not a field, or a value of another type, is an error naming it."""
    section, _, rest = key.partition(".")
    if section not in SECTIONS:
        raise UserError(f"{where}: no config field {key!r} (sections: {', '.join(SECTIONS)})")
    if not rest:
        raise UserError(f"{where}: no config field {key!r} (a field is section.field, e.g. {section}."
                        f"{fields(getattr(cfg, section))[0].name})")
    assign(getattr(cfg, section), rest, value, where, f"{section}.")


def assign(obj, key: str, value, where: str, prefix: str = "", allowed=None):
    """Set obj's field `key` (or `field.k`, a key of a table field) to value, checked against its annotation;
    `allowed`: the only field names taken (the others are errors, as unknown ones)."""
    name, _, item = key.partition(".")
    hints = typing.get_type_hints(type(obj))
    names = [n for n in hints if allowed is None or n in allowed]
    if name not in names:
        close = difflib.get_close_matches(name, names, 1)
        raise UserError(f"{where}: no config field {prefix + key!r} ("
                        + (f"did you mean {prefix + close[0]}?" if close else
                           f"{prefix.rstrip('.') or 'the'} fields: {', '.join(names)}") + ")")
    hint = hints[name]
    if item:
        inner, _ = _unwrap(hint)
        if (typing.get_origin(inner) or inner) is not dict:
            raise UserError(f"{where}: {prefix + name} is not a table, so {prefix + key!r} names nothing")
        args = typing.get_args(inner)   # dict[str, X]: (str, X); a plain dict: ()
        table = dict(getattr(obj, name) or {})
        table[item] = coerce(value, args[1] if len(args) == 2 else typing.Any, prefix + key, where)
        value = table
    else:
        value = coerce(value, hint, prefix + key, where)
    setattr(obj, name, value)


def _unwrap(hint) -> tuple[object, bool]:
    """(the annotation without its None, whether it may be None): `int | None` -> (int, True)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint):
        return next(a for a in typing.get_args(hint) if a is not type(None)), True
    return hint, False


def coerce(value, hint, key: str, where: str):
    """value as the field annotated `hint` holds it (a list as a tuple, an integer as a float), or a UserError."""
    if hint is typing.Any:
        return value
    inner, optional = _unwrap(hint)
    if optional and (value is None or (isinstance(value, str) and value.lower() in ("none", "null"))):
        return None
    base, args = typing.get_origin(inner) or inner, [a for a in typing.get_args(inner) if a is not Ellipsis]
    ok = {bool: lambda v: isinstance(v, bool),
          int: lambda v: isinstance(v, int) and not isinstance(v, bool),
          float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
          str: lambda v: isinstance(v, str),
          tuple: lambda v: isinstance(v, (list, tuple)),
          dict: lambda v: isinstance(v, dict)}[base]
    if not ok(value):
        raise UserError(f"{where}: {key} takes {describe(hint)}, not {toml_value(value)}")
    if base is float:
        return float(value)
    if base is tuple:
        return tuple(coerce(v, args[0], key, where) for v in value) if args else tuple(value)
    if base is dict and len(args) == 2:
        return {k: coerce(v, args[1], f"{key}.{k}", where) for k, v in value.items()}
    return value


def describe(hint) -> str:
    inner, optional = _unwrap(hint)
    base = typing.get_origin(inner) or inner
    words = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
             tuple: "a list, e.g. [\"tactile\"]", dict: "a table, e.g. {aligning = 0.0}"}[base]
    return words + (" or none" if optional else "")


def parse_value(text: str):
    """A --set value as TOML reads it (3, 5e-4, true, "x", [1, 2], {a = 1}); a bare word or a number TOML would
    not take (.5) as what it plainly is."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return float(text)
    except ValueError:
        return text


def split_set(text: str, form: str = "SECTION.FIELD=VALUE") -> tuple[str, object]:
    """`--set KEY=VALUE` -> (KEY, the value parsed)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise UserError(f"--set {text}: expected {form}")
    return key.strip(), parse_value(value.strip())


def set_text(cfg: RunConfig, text: str):
    """One `--set section.field=value` onto cfg."""
    key, value = split_set(text)
    override(cfg, key, value, f"--set {text}")


def check(cfg: RunConfig):
    """Every value in range: one line naming the field, before anything is read or trained."""
    cfg.model.check()
    tc, lc = cfg.train, cfg.loss
    for name in ("epochs", "batch_size", "eval_batch_size", "max_batches", "val_episodes", "lr_step"):
        v = getattr(tc, name)
        if v is not None and v < 1:
            raise UserError(f"train.{name} {v}: must be at least 1")
    for key, v in (("train.lr", tc.lr), ("train.lr_gamma", tc.lr_gamma), ("model.heads", cfg.model.heads)):
        if v <= 0:
            raise UserError(f"{key} {v}: must be positive")
    for key, v in (("train.balance", tc.balance), ("train.threads", tc.threads), ("train.warmup_epochs",
                   tc.warmup_epochs), ("loss.onset_weight", lc.onset_weight), ("loss.stop_weight", lc.stop_weight),
                   ("loss.logit_adjust", lc.logit_adjust), ("loss.progress_weight", lc.progress_weight),
                   ("loss.gate_lambda", lc.gate_lambda)):
        if v < 0:
            raise UserError(f"{key} {v}: must not be negative")
    if not 0 <= tc.ema < 1:
        raise UserError(f"train.ema {tc.ema}: must be at least 0 and below 1 (0: off)")
    if tc.precision not in ("auto", "fp32", "bf16"):
        raise UserError(f"train.precision {tc.precision!r}: choose auto, fp32 or bf16")
    if tc.select not in ("onset", "decisions", "acc", "rollout"):
        raise UserError(f"train.select {tc.select!r}: choose onset, decisions, acc or rollout")
    if tc.balance_by not in ("action", "stage_action"):
        raise UserError(f"train.balance_by {tc.balance_by!r}: choose action or stage_action")
    if tc.stage_samples is not None and tc.stage_samples < 1:
        raise UserError(f"train.stage_samples {tc.stage_samples}: must be at least 1")
    if tc.rollouts < 0:
        raise UserError(f"train.rollouts {tc.rollouts}: must not be negative")
    if tc.select == "rollout" and tc.rollouts < 1:
        raise UserError("train.select rollout: needs train.rollouts, at least 1 episode per setting")
    if tc.rollout_decoding and tc.rollouts < 1:
        raise UserError("train.rollout_decoding: how the rollouts act; needs train.rollouts")
    unknown = sorted(set(tc.rollout_decoding) - set(DECODING))
    if unknown:
        raise UserError(f"train.rollout_decoding: {unknown[0]!r} is not a decoding field; choose from "
                        + ", ".join(DECODING))
    hints = typing.get_type_hints(EvalConfig)
    tc.rollout_decoding = {k: coerce(v, hints[k], f"train.rollout_decoding.{k}", "config")
                           for k, v in tc.rollout_decoding.items()}


# ---------------------------------------------------------------- evaluation (msbot eval, training's rollouts)

@dataclass
class EvalConfig:
    episodes: int = 10                 # per setting
    seed: int = 10_000                 # episode k of every setting uses seed + k (demonstrations use small seeds)
    params: dict = field(default_factory=dict)      # task parameters to fix; the others take every allowed value
    distractor: str | None = None      # color | clutter
    test_range: bool = False           # initial conditions from the spec's [test_sim] (the paper's test distribution)
    sim_params: dict = field(default_factory=dict)  # overrides of the demonstrations' simulator configuration
    max_seconds: float | None = None   # time limit; None: 1.5 x the longest demonstration (at least 20 s)
    name: str | None = None            # RUN/eval/<name>; None: from the options
    checkpoint: str = "best"           # best | last
    device: str = "cpu"
    precision: str = "auto"            # encoders' arithmetic at inference: auto | fp32 | bf16 (trainer/infer.py)
    history_keep: int | None = None    # MS-Bot reads only its last K actions (0: none); None: all, as trained
    temperature: float = 0.0           # 0: act by argmax (the paper); T > 0: draw from softmax(logits / T)
    prior_correction: float = 0.0      # tau: act on logits - tau * log(trained / raw action frequency) (infer.py)
    prior_by: str = "all"              # those frequencies over every sample, or per stage the decision is taken in
    # per stage the decision is taken in (the stage the spec's rules give the actions so far), a temperature that
    # replaces `temperature` there: {"aligning": 0} aims by argmax and still draws the pour's nudges
    stage_temperature: dict[str, float] = field(default_factory=dict)
    # ... and a prior correction that replaces `prior_correction` there: {"aligning": 0} aims on the logits as
    # trained (the onset weight's bias toward stopping left in) and corrects the rest
    stage_prior: dict[str, float] = field(default_factory=dict)
    # where the five decoding fields above came from, written into the results: a preset (argmax, table), a file,
    # and any --set after it; None: set one by one (the API, training's rollouts)
    decoding: str | None = None

    def default_name(self) -> str:
        parts = ["last" if self.checkpoint == "last" else "", self.distractor or "",
                 "test-range" if self.test_range else "",
                 f"history{self.history_keep}" if self.history_keep is not None else "",
                 f"temperature{self.temperature:g}" if self.temperature else "",
                 f"prior{self.prior_correction:g}" if self.prior_correction else "",
                 "by-stage" if self.prior_correction and self.prior_by == "stage" else "",
                 "-".join(f"{s}T{v:g}" for s, v in sorted(self.stage_temperature.items())),
                 "-".join(f"{s}P{v:g}" for s, v in sorted(self.stage_prior.items())),
                 "-".join(f"{k}{v}" for k, v in sorted(self.params.items()))]
        return "-".join(p for p in parts if p) or "default"


# EvalConfig's fields that say how the policy picks its action from the logits (TrainConfig.rollout_decoding's keys)
DECODING = ("temperature", "prior_correction", "prior_by", "stage_temperature", "stage_prior")


def preset_file(source, folder: Path, option: str, names: list[str], otherwise: str) -> Path:
    """The file a preset name (folder/NAME.toml) or a path names; one line where there is none."""
    path = Path(source)
    if not path.suffix and not path.exists():
        path = folder / f"{source}.toml"
        if not path.is_file():
            raise UserError(f"{option} {source}: no such preset (presets: {', '.join(names)}; {otherwise})")
    if not path.is_file():
        raise UserError(f"{option} {source}: no such file")
    return path


def to_toml(cfg: RunConfig, header: str = "") -> str:
    """The configuration as a TOML file `--config` reads back, every field written (one that is None, unset, as a
    comment: TOML has no null). Written here, not with tomli-w, for the inline tables and the comments."""
    lines = [f"# {line}" for line in header.splitlines()]
    for section in SECTIONS:
        part = getattr(cfg, section)
        lines += ["", f"[{section}]"]
        for f in fields(part):
            v = getattr(part, f.name)
            if v is None:
                lines.append(f"# {f.name} = none")
            else:
                lines.append(f"{f.name} = {toml_value(v)}")
    return "\n".join(lines).lstrip("\n") + "\n"


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if not isinstance(v, float) or math.isfinite(v) else ("nan" if v != v else
                                                                             ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)   # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML for {type(v).__name__}")


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) and k.isascii() else json.dumps(k)


def check_device(device: str):
    if device == "cpu":
        return
    if not device.startswith("cuda"):
        raise UserError(f"--device {device!r}: choose cpu or cuda")
    if not torch.cuda.is_available():
        raise UserError(f"--device {device}: no CUDA device is available here")


def load_run(run: str | Path, which: str = "best", device: str = "cpu"):
    """(model in eval mode, RunConfig, config.json dict) of a run directory."""
    from .trainset import Preprocess, TaskInfo
    run = Path(run)
    cj = run / "config.json"
    if not cj.exists():
        raise UserError(f"{run}: not a training run (no config.json)")
    d = json.loads(cj.read_text())
    cfg = RunConfig.from_dict(d)
    cfg.model.pretrained = None   # the weights come from the checkpoint
    info = TaskInfo(**d["info"])
    pre = Preprocess(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["preprocess"].items()})
    path = run / ("best.pt" if which == "best" and (run / "best.pt").exists() else "checkpoint.pt")
    if not path.exists():
        raise UserError(f"{run}: has no checkpoint yet")
    model = build_model(info, cfg.model, pre.frames)
    try:
        saved = torch.load(path, map_location="cpu", weights_only=False)
        model.load_state_dict(saved["ema"]["model"] if "ema" in saved else saved["model"])   # the policy's weights
    except RuntimeError as e:   # a checkpoint from another version of the model (torch's last line: which parameter)
        raise UserError(f"{path}: does not fit this version's {cfg.model.method} model "
                        f"({str(e).strip().splitlines()[-1].strip()})") from None
    return model.to(device).eval(), cfg, d, info, pre
