"""Closed-loop evaluation in the simulator: `msbot eval RUN`.

For every setting of the task's parameters (their cartesian product, less those fixed with --params) the trained
policy drives the simulator at the control rate for N episodes: at each step it receives the samples captured since
the previous step, chooses an action, and the spec maps the action to the move (Action.move()) -- the same path the
scripted expert takes when demonstrations are recorded. An episode ends when the simulator says the task is over
(for pouring: the stream stopped and the beads settled; for the peg: it reached the bottom) or at the time limit.

Everything lands in RUN/eval/<name>/:
  results.json   per episode the simulator's final scores (pouring: error_g = |poured - target|, success; peg:
                 success), per setting mean ± std of every score and the success rate, overall figures, latency
  dataset/       a collector dataset: every evaluated episode recorded as an MCAP episode (the policy's actions,
                 every sensor stream, the simulator's truth) and dataset/analysis/<episode>.npz with the per-step,
                 per-modality attention and stage (gate) scores (collector/analysis.py), so `msbot view` shows both
The simulator is configured as the run's demonstrations were recorded (their sim_params: sensors, step scale),
unless overridden; --test-range widens the initial conditions to the paper's test distribution.
"""
from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from collector import Dataset, UserError
from collector.format.analysis import write_analysis
from collector.format.atomic import write_text
from collector.progress import progress

from .config import DECODING, EvalConfig  # noqa: F401  (EvalConfig is this module's API too)

FORMAT = "msbot-eval/1"
DISTRACTORS = ("color", "clutter")


def evaluate(run: str | Path, cfg: EvalConfig, quiet: bool = False, policy=None, out: Path | None = None) -> dict:
    """Evaluate a run in closed loop; returns (and writes) the results document. policy: a Policy to drive instead
    of the run's checkpoint (training's rollouts: the weights of the epoch that just ended); out: where the results
    and the episodes go instead of RUN/eval/<name>."""
    from collector.record.devices.sim import SimRobot
    from collector.record.recorder import Session

    from .infer import Policy
    from .model import arithmetic
    run = Path(run)
    if cfg.episodes < 1:
        raise UserError("--episodes must be at least 1")
    if cfg.max_seconds is not None and cfg.max_seconds <= 0:
        raise UserError(f"max_seconds {cfg.max_seconds}: must be positive")
    if cfg.precision not in ("auto", "fp32", "bf16"):
        raise UserError(f"precision {cfg.precision!r}: choose auto, fp32 or bf16")
    if cfg.distractor is not None and cfg.distractor not in DISTRACTORS:
        raise UserError(f"--distractor {cfg.distractor!r}: choose one of {', '.join(DISTRACTORS)}")
    from .config import check_device
    check_device(cfg.device)
    if cfg.history_keep is not None and cfg.history_keep < 0:
        raise UserError(f"history_keep {cfg.history_keep}: must not be negative")
    policy = policy or Policy.load(run, cfg.checkpoint, cfg.device, precision=cfg.precision)
    policy.stage_temperature, policy.stage_prior = check_decoding(cfg, policy.spec)
    policy.history_keep, policy.temperature = cfg.history_keep, cfg.temperature
    policy.prior_correction, policy.prior_by = cfg.prior_correction, cfg.prior_by
    policy.logit_shift()   # a run without the frequencies fails here, in one line
    spec = policy.spec
    run_cfg = json.loads((run / "config.json").read_text())
    demo_sim, longest_s = demonstrations(run_cfg)
    limit = cfg.max_seconds or (max(20.0, 1.5 * longest_s) if longest_s else 120.0)
    sim_params = simulator_config(spec, demo_sim, cfg, limit)
    settings = parameter_settings(spec, cfg.params)

    name = cfg.name or cfg.default_name()
    out = out or run / "eval" / name
    with writing(out):
        if (out / "results.json").exists():
            raise UserError(f"{out}: evaluated already (results.json); choose another --name")
        if out.exists():   # an evaluation that was interrupted: kept aside, never deleted
            out.rename(out.with_name(f"{out.name}.unfinished-{time.strftime('%Y%m%d-%H%M%S')}"))
        out.mkdir(parents=True)

        method = "-".join(x for x in (run_cfg["model"]["method"], run_cfg["model"].get("ablate")) if x)
        model_name = f"{run.name} ({method})"
        episodes = []
        started = time.perf_counter()
        with Dataset(out / "dataset", create=True) as ds, progress(enabled=not quiet) as bar:
            task = bar.add_task(f"evaluating {run.name}", total=len(settings) * cfg.episodes, status="")
            for params in settings:
                robot = SimRobot(spec, params, sim_params, realtime=False)
                rate = next((int(s.rate_hz) for s in robot.sensors() if s.kind == "audio"), 44100)
                with Session(ds, spec, params, robot, f"policy:{run.name}", "policy", max_seconds=limit,
                             meta={"sim_params": sim_params, "policy": {"run": str(run.resolve()),
                                                                         "checkpoint": cfg.checkpoint}},
                             check_space=False) as session:
                    for k in range(cfg.episodes):
                        ep = run_episode(session, robot, policy, spec, params, cfg.seed + k, rate, limit)
                        ep["analysis"] = save_analysis(ds.root, ep["episode_id"], policy, spec, model_name)
                        episodes.append(ep)
                        bar.update(task, advance=1, status=_status(ep))
        results = {"format": FORMAT, "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                   "run": str(run.resolve()), "name": name, "task": spec.name, "method": run_cfg["model"]["method"],
                   "ablate": run_cfg["model"].get("ablate"), "config": asdict(cfg), "precision": policy.precision,
                   "machine": arithmetic(policy.dtype, policy.device),
                   "decoding": {"source": cfg.decoding, **{k: getattr(cfg, k) for k in DECODING}},
                   "sim_params": sim_params,
                   "time_limit_s": limit, "dataset": str((out / "dataset").resolve()),
                   "wall_s": time.perf_counter() - started,
                   "settings": summarise_settings(settings, episodes), "overall": summarise(episodes),
                   "episodes": episodes}
        write_text(out / "results.json", json.dumps(results, indent=1, default=_json))
        return results


@contextlib.contextmanager
def writing(out: Path):
    """Hold OUT for one evaluator: a second one on the same name stops with a line instead of taking the live
    one's directory for an interrupted one (the lock goes with the process, so kill -9 frees it)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f".{out.name}.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"{out}: another evaluation is writing it now; wait for it or choose another "
                            "--name") from None
        yield


# ---------------------------------------------------------------- one episode

def run_episode(session, robot, policy, spec, params: dict, seed: int, audio_rate: int, limit: float) -> dict:
    take = session.begin(seed)
    policy.reset(params, audio_rate=audio_rate, seed=seed)
    try:
        ended_by_task = False
        while not take.done:
            obs = robot.obs   # the samples the last step captured (after reset: the first frames), times in s
            action = policy.act(obs["samples"], obs["t"])
            ended_by_task = take.step(spec.action(action)).done
        info = take.last_info
        scores = final_scores(info, params)
        row = take.save(result=scores)
    except BaseException:
        take.interrupted()   # keep what was recorded, marked
        raise
    lat = np.array([s.latency_ms for s in policy.analysis]) if policy.analysis else np.zeros(1)
    return {"episode_id": row.id, "setting": params, "seed": seed, "steps": take.steps,
            "duration_s": take.elapsed_s, "ended": "task" if ended_by_task and take.elapsed_s < limit else "time limit",
            "scores": scores, "latency_ms": {"mean": float(lat.mean()), "p95": float(np.percentile(lat, 95))}}


def final_scores(info: dict, params: dict) -> dict:
    """The simulator's scalar scores at the end (success, error_g, ...), less the echoed task parameters."""
    return {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v)) for k, v in info.items()
            if k != "truth" and k not in params and isinstance(v, (bool, int, float, np.bool_, np.floating))}


def save_analysis(root, episode_id: str, policy, spec, model: str) -> str | None:
    """The per-step attention per modality and gate scores, as the viewer reads them; None when the method has
    neither (Concat, Du et al.). A method with only one of them gets zero columns for the other."""
    steps = policy.analysis
    has_attn = any(s.modality_attention is not None for s in steps)
    has_gate = any(s.gate is not None for s in steps)
    if not steps or not (has_attn or has_gate):
        return None
    mods = list(policy.kinds) if has_attn else []
    stages = list(spec.stages) if has_gate else []
    attention = [[s.modality_attention[m] for m in mods] for s in steps]
    gate = [list(s.gate) if has_gate else [] for s in steps]
    path = write_analysis(root, episode_id, [s.step for s in steps], mods,
                          np.asarray(attention, np.float32).reshape(len(steps), len(mods)), stages,
                          np.asarray(gate, np.float32).reshape(len(steps), len(stages)), model)
    return str(path)


# ---------------------------------------------------------------- configuration

DECODINGS = Path(__file__).with_name("configs") / "decoding"   # the decoding presets: NAME.toml


def decoding_names() -> list[str]:
    return sorted(p.stem for p in DECODINGS.glob("*.toml"))


def read_decoding(source: str | Path, task: str, method: str) -> tuple[dict, str]:
    """(the decoding fields, where they came from) of `msbot eval --decoding`: a preset's name
    (trainer/configs/decoding/NAME.toml) or a TOML file, for a run of `task` trained with `method`. A file's top-level
    fields apply to every run, a table named after a task to that task's runs, and one named after a method within
    it to that method's (an ablation's run is MS-Bot's); each over the one before, all over argmax's defaults. A file
    that names tasks, but not this one, and has no fields of its own, is an error: it does not say how."""
    from .config import assign, preset_file
    from .model import METHODS
    path = preset_file(source, DECODINGS, "--decoding", decoding_names(), "or a .toml file")
    where = path.name if path.parent == DECODINGS else str(path)
    try:
        doc = tomllib.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise UserError(f"{where}: not a decoding file ({e})") from None

    def layer(values: dict, at: str, names) -> tuple[dict, dict]:
        """(its decoding fields, type-checked; its tables by name). names: the names a table here may take
        (None: any, the tasks; (): none, a method's table holds fields only)."""
        scratch, tables = EvalConfig(), {}
        for k, v in values.items():
            if isinstance(v, dict) and k not in DECODING:
                if names is not None and k not in names:
                    raise UserError(f"{where}{at}: {k!r} is not a decoding field ({', '.join(DECODING)})"
                                    + (f" nor a method ({', '.join(names)})" if names else ""))
                tables[k] = v
            else:
                assign(scratch, k, v, f"{where}{at}", allowed=DECODING)
        return {k: getattr(scratch, k) for k in DECODING if k in values}, tables

    fields, tasks = layer(doc, "", None)
    out = {k: getattr(EvalConfig(), k) for k in DECODING} | fields
    for name, table in tasks.items():   # every table checked, not only the run's: a typo is not a silent argmax
        own, methods = layer(table, f" [{name}]", METHODS)
        for m, values in methods.items():
            layer(values, f" [{name}.{m}]", ())
    if tasks and task not in tasks and not fields:
        raise UserError(f"--decoding {where}: says nothing for task {task} (tasks: {', '.join(tasks)})")
    if task in tasks:
        own, methods = layer(tasks[task], f" [{task}]", METHODS)
        out |= own
        if method in methods:
            out |= layer(methods[method], f" [{task}.{method}]", ())[0]
    return out, (path.stem if path.parent == DECODINGS else str(path))


def check_decoding(cfg: EvalConfig, spec) -> tuple[dict[int, float], dict[int, float]]:
    """How the policy acts, checked: a UserError naming the option; returns the per-stage temperatures and prior
    corrections by the stage's index."""
    for option, value in (("stage_temperature", cfg.stage_temperature), ("stage_prior", cfg.stage_prior)):
        if not isinstance(value, dict):   # a config file's value, not the command line's
            raise UserError(f"{option} {value!r}: expected a mapping stage -> number")
    if cfg.temperature < 0:
        raise UserError(f"temperature {cfg.temperature}: must not be negative")
    if cfg.prior_correction < 0:
        raise UserError(f"prior_correction {cfg.prior_correction}: must not be negative")
    if cfg.prior_by not in ("all", "stage"):
        raise UserError(f"prior_by {cfg.prior_by!r}: choose all or stage")
    return per_stage(spec, cfg.stage_temperature), per_stage(spec, cfg.stage_prior, "stage_prior")


def per_stage(spec, by_name: dict, option: str = "stage_temperature") -> dict[int, float]:
    """stage_temperature or stage_prior by stage name -> by the stage's index in the spec, each checked."""
    out = {}
    for name, value in by_name.items():
        if name not in spec.stages:
            raise UserError(f"{option} {name}: task {spec.name} has no such stage "
                            f"(stages: {', '.join(spec.stages)})")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise UserError(f"{option} {name}={value!r}: not a number") from None
        if number < 0:
            raise UserError(f"{option} {name}={value}: must not be negative")
        out[spec.stages.index(name)] = number
    return out


def parse_per_stage(text: str, option: str = "stage_temperature") -> dict:
    """'aligning=0,start_pouring=0.5' (or ':' for '=' and '+' for ',', as bench/variants.py's values
    must be) -> {stage: value}."""
    out = {}
    for item in filter(None, text.replace("+", ",").split(",")):
        name, sep, value = item.replace(":", "=").partition("=")
        if not sep:
            raise UserError(f"{option} {item!r}: expected STAGE=VALUE")
        out[name.strip()] = value.strip()
    return out


def demonstrations(run_cfg: dict) -> tuple[dict, float | None]:
    """(simulator configuration the run's demonstrations were recorded with, longest demonstration in s), read
    through the run's training set and its dataset; ({}, None) where they are no longer there."""
    manifest = Path(run_cfg.get("trainset", "")) / "manifest.json"
    if not manifest.is_file():
        return {}, None
    m = json.loads(manifest.read_text())
    eps = m.get("episodes") or []
    hz = float(m.get("info", {}).get("control_hz", 5.0))
    longest = max((e["n_steps"] for e in eps), default=0) / hz or None
    sim_params = {}
    try:
        with Dataset(m["dataset"]) as ds, ds.open(eps[0]["id"]) as ep:
            sim_params = dict(ep.meta.get("sim_params") or {})
    except (UserError, KeyError, IndexError, OSError):
        pass
    return sim_params, longest


def simulator_config(spec, demo: dict, cfg: EvalConfig, limit: float) -> dict:
    from collector.record.simenv import sim_parameters
    known = sim_parameters(spec)
    out = {k: v for k, v in demo.items() if k in known or k == "sensors"}
    if "max_seconds" in known:   # one time limit: the simulator's own must not end an episode earlier
        out["max_seconds"] = limit + 1.0
    if cfg.distractor:
        if "distractor" not in known:
            raise UserError(f"--distractor: the {spec.sim or spec.name} simulator has no distractors")
        out["distractor"] = cfg.distractor
    if cfg.test_range:   # a task without a test distribution is evaluated as it was demonstrated
        for k, v in spec.test_sim.items():
            if k not in known:
                raise UserError(f"{spec.path}: field 'test_sim.{k}': the {spec.sim or spec.name} simulator has no "
                                f"such parameter (known: {', '.join(known)})")
            out[k] = v
    for k, v in cfg.sim_params.items():
        if k not in known and k != "sensors":
            raise UserError(f"--sim {k}: the {spec.sim or spec.name} simulator has no such parameter "
                            f"(known: {', '.join(known)}, sensors)")
        out[k] = v
    return out


def parameter_settings(spec, fixed: dict) -> list[dict]:
    """Every combination of the task parameters' allowed values, with `fixed` ones held."""
    for k in fixed:
        if k not in spec.parameters:
            raise UserError(f"--params {k}: task {spec.name} has no such parameter "
                            f"(known: {', '.join(spec.parameters) or 'none'})")
    names = list(spec.parameters)
    choices = [[fixed[n]] if n in fixed else [str(v) for v in spec.parameters[n].values] for n in names]
    return [spec.resolve_params({n: str(v) for n, v in zip(names, combo)}) for combo in itertools.product(*choices)]


# ---------------------------------------------------------------- aggregation

def summarise(episodes: list[dict]) -> dict:
    """Mean ± std (population) of every score over the episodes, and the success rate."""
    out = {"episodes": len(episodes), "scores": {}}
    keys = sorted({k for e in episodes for k in e["scores"]})
    for k in keys:
        v = np.array([float(e["scores"][k]) for e in episodes if k in e["scores"]])
        out["scores"][k] = {"mean": float(v.mean()), "std": float(v.std())}
    if "success" in keys:
        out["success_rate"] = out["scores"]["success"]["mean"]
        out["successes"] = int(sum(bool(e["scores"].get("success")) for e in episodes))
    out["timed_out"] = sum(e["ended"] == "time limit" for e in episodes)
    return out


def summarise_settings(settings: list[dict], episodes: list[dict]) -> list[dict]:
    return [{"parameters": s, **summarise([e for e in episodes if e["setting"] == s])} for s in settings]


def _status(ep: dict) -> str:
    s = ep["scores"]
    parts = [f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in s.items()]
    return f"{ep['episode_id'][-10:]} {', '.join(parts)}"


def _json(v):
    if hasattr(v, "tolist"):
        return v.tolist()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")
