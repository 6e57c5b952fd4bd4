"""`msbot collect`: record demonstrations into a dataset.

This module holds the command and the simulated, scripted recording path: the simulator is stepped at the control
rate, the expert's move is mapped onto the task spec's action with the same sign pattern, and every sensor sample is
written with its capture time.
"""
from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .clock import Clock
from .dataset import Dataset
from .episode import EpisodeWriter, encode_audio, encode_depth, encode_image, encode_pose
from .errors import UserError
from .spec import TaskSpec, load_task

MAX_EPISODE_S = 600.0


def parse_params(items) -> dict[str, str]:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--param {item!r}: expected KEY=VALUE")
        out[key] = value
    return out


def register(sub):
    p = sub.add_parser("collect", help="record demonstrations (simulator by default) into a dataset")
    p.add_argument("dataset", help="dataset directory (created if missing)")
    p.add_argument("--task", default="pouring", help="task name or spec file (default: pouring)")
    p.add_argument("--robot", choices=["sim", "xarm"], default="sim")
    p.add_argument("--teleop", choices=["keyboard", "scripted"], default="scripted")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--operator", default=os.environ.get("USER", "unknown"))
    p.add_argument("--param", action="append", metavar="KEY=VALUE", help="task parameter (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="first episode's seed (simulator)")
    p.add_argument("--recover", action="store_true", help="recover unfinished episode files found at start")
    p.set_defaults(func=cmd_collect)


def cmd_collect(args):
    spec = load_task(args.task)
    params = spec.resolve_params(parse_params(args.param))
    if args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    ds = Dataset(args.dataset, create=True)
    try:
        _handle_unfinished(ds, args.recover)
        if args.teleop == "scripted":
            if args.robot != "sim":
                raise UserError("--teleop scripted drives the simulator only; use --teleop keyboard with --robot xarm")
            from .progress import progress
            with progress() as bar:
                task = bar.add_task(f"recording {spec.name}", total=args.episodes, status="")
                for k in range(args.episodes):
                    row = record_scripted(ds, spec, params, seed=args.seed + k, operator=args.operator)
                    bar.update(task, advance=1, status=f"{row.id} {row.duration_s:.0f} s")
            print(f"{args.episodes} episode(s) in {ds.root}; next: msbot info {ds.root}  |  "
                  f"msbot label rules {ds.root}  |  msbot view {ds.root}")
        else:
            from .teleop import record_keyboard
            record_keyboard(ds, spec, params, args)
    finally:
        ds.close()
    return 0


def _handle_unfinished(ds: Dataset, auto: bool):
    from .episode import recover
    files = ds.unfinished()
    if not files:
        return
    if not auto and sys.stdin.isatty():
        answer = input(f"{len(files)} unfinished episode file(s) in {ds.episodes_dir}; recover them now? [Y/n] ")
        auto = answer.strip().lower() in ("", "y", "yes")
    for f in files:
        if not auto:
            print(f"unfinished: {f} (run: msbot recover {f})", file=sys.stderr)
            continue
        r = recover(f)
        ds.register(r.output)
        f.rename(f.with_name(f.name + ".recovered-source"))   # keep the original bytes, out of the way
        print(f"recovered {r.messages} messages from {f.name} into {r.output.name}")


def episode_meta(spec: TaskSpec, params: dict, episode_id: str, operator: str, robot: str, sensors: dict,
                 **extra) -> dict:
    return {"episode_id": episode_id, "task": spec.name, "parameters": params, "operator": operator,
            "robot": robot, "sensors": sensors, "control_hz": spec.control_hz,
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "spec": spec.source, **extra}


class SampleEncoder:
    """Encodes sensor samples into episode messages, by stream kind."""

    def __init__(self, kinds: dict[str, str]):
        self.kinds = kinds

    def __call__(self, stream: str, value, stamp_ns: int, sample_rate: int = 44100) -> bytes:
        kind = self.kinds[stream]
        if kind == "image":
            return encode_image(value, stamp_ns, stream)
        if kind == "depth":
            return encode_depth(value, stamp_ns, stream)
        if kind == "audio":
            return encode_audio(value, stamp_ns, sample_rate)
        if kind == "pose":
            return encode_pose(value, stamp_ns)
        raise ValueError(f"no encoder for stream {stream!r} of kind {kind!r}")


def sim_streams(env) -> tuple[dict, dict]:
    """The simulator's streams as (episode stream kinds, sensor configuration for the metadata)."""
    kinds, sensors = {}, {}
    for name, info in env.streams.items():
        kinds[name] = {"rgb": "image", "tactile": "image"}.get(name, info.kind)
        sensors[name] = {"rate_hz": info.rate_hz, "shape": list(info.shape), "dtype": str(info.dtype)}
    return kinds, sensors


def record_scripted(ds: Dataset, spec: TaskSpec, params: dict, seed: int, operator: str = "scripted",
                    sim_params: dict | None = None, max_seconds: float = MAX_EPISODE_S):
    """Record one episode of the simulator driven by its scripted expert; register it and return its catalog row."""
    import sim
    env = sim.make(spec.sim or spec.name, **params, **(sim_params or {}))
    kinds, sensors = sim_streams(env)
    encode = SampleEncoder(kinds)
    clock = Clock()
    episode_id, path = ds.new_episode_path(spec.name)
    writer = EpisodeWriter(path, episode_meta(spec, params, episode_id, operator, "sim", sensors, seed=seed,
                                              teleop="scripted", sim_params=sim_params or {}))
    pool = ThreadPoolExecutor(2)

    def write_samples(obs):
        items = [(s, t, v) for s, samples in obs["samples"].items() for t, v in samples]
        items.sort(key=lambda x: x[1])
        payloads = pool.map(lambda x: encode(x[0], x[2], int(x[1] * 1e9)), items)
        for (s, t, _), payload in zip(items, payloads):
            writer.write(s, clock.at(t), payload, int(t * 1e9), kinds[s])

    step = 0
    try:
        obs = env.reset(seed)
        info: dict = {"truth": {}}
        expert = env.expert(seed)
        write_samples(obs)
        while obs["t"] < max_seconds:
            signs = expert.act(obs, info)
            if signs is None:
                break
            action = spec.action_for_signs(np.sign(signs).astype(int))
            t_action = obs["t"]
            obs, _, terminated, truncated, info = env.step(np.array(action.move()))
            log_ns = clock.at(t_action)
            writer.write_json("action", log_ns, {"step": step, "action": action.id, "name": action.name,
                                                 "key": action.key, "move": action.move()}, int(t_action * 1e9))
            truth = info.get("truth", {})
            writer.write_json("truth", log_ns, {"step": step, "stage": int(truth.get("stage", 0)),
                                                "events": [list(e) for e in truth.get("events", [])],
                                                "state": {k: v for k, v in truth.items()
                                                          if k not in ("stage", "events")}}, int(t_action * 1e9))
            write_samples(obs)
            step += 1
            if terminated or truncated:
                break
        result = {k: v for k, v in info.items() if k != "truth" and isinstance(v, (int, float, bool, str))}
        writer.close({"steps": step, "dropped": {}, "result": result})
    except BaseException as e:
        # Ctrl-C or a failure: finish the file properly and keep it, marked, rather than lose what was recorded.
        status = "interrupted" if isinstance(e, KeyboardInterrupt) else f"failed: {type(e).__name__}"
        try:
            writer.close({"status": status, "steps": step})
            ds.register(path)
        except Exception:
            pass
        raise
    finally:
        pool.shutdown()
        env.close()
    return ds.register(path)
