"""`msbot collect`: record demonstrations into a dataset.

This module holds the command and the simulated, scripted recording path: the simulator is stepped at the control
rate, the expert's move is mapped onto the task spec's action with the same sign pattern, and every sensor sample is
written with its capture time.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from ..format.dataset import Dataset
from ..errors import UserError
from ..format.spec import TaskSpec, load_task

from .recorder import MAX_EPISODE_S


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
    p.add_argument("--robot", choices=["sim", "xarm", "synthetic"], default="sim",
                   help="sim: the simulator; xarm: the real setup (pip install .[hardware]); synthetic: the paper's "
                        "sensor set from synthetic frames, a dry run of the recording pipeline")
    p.add_argument("--teleop", choices=["keyboard", "scripted"], default="scripted",
                   help="keyboard: drive it from this terminal (works over SSH); keys from the task spec, no key = "
                        "hold; Enter/n save + next, Backspace/r discard + redo, q/Esc save (if it has steps) + stop; "
                        "Ctrl-C keeps the current take marked 'interrupted'")
    p.add_argument("--episodes", type=int, default=1, help="episodes to record (keyboard: the session's goal)")
    p.add_argument("--max-seconds", type=float, default=MAX_EPISODE_S,
                   help=f"longest episode; a take that reaches it is saved (default {MAX_EPISODE_S:.0f})")
    p.add_argument("--operator", default=os.environ.get("USER", "unknown"))
    p.add_argument("--param", action="append", metavar="KEY=VALUE", help="task parameter (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="first episode's seed (simulator)")
    p.add_argument("--recover", action="store_true", help="recover unfinished episode files found at start")
    hw = p.add_argument_group("hardware (--robot xarm)")
    hw.add_argument("--xarm-ip", default=os.environ.get("MSBOT_XARM_IP"), help="the arm's address ($MSBOT_XARM_IP)")
    hw.add_argument("--camera", default=None, help="RealSense serial number (default: the only one connected)")
    hw.add_argument("--tactile-device", default="0", help="GelSight Mini: video device index or path (default 0)")
    hw.add_argument("--mic-device", default=None, help="microphone: sounddevice name or index (default: system)")
    p.set_defaults(func=cmd_collect)


def cmd_collect(args):
    spec = load_task(args.task)
    params = spec.resolve_params(parse_params(args.param))
    if args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    if args.max_seconds <= 0:
        raise UserError("--max-seconds must be positive")
    ds = Dataset(args.dataset, create=True)
    try:
        _handle_unfinished(ds, args.recover)
        if args.teleop == "scripted":
            if args.robot != "sim":
                raise UserError(f"--teleop scripted drives the simulator only; use --teleop keyboard with "
                                f"--robot {args.robot}")
            from ..progress import progress
            with progress() as bar:
                task = bar.add_task(f"recording {spec.name}", total=args.episodes, status="")
                for k in range(args.episodes):
                    row = record_scripted(ds, spec, params, seed=args.seed + k, operator=args.operator,
                                          max_seconds=args.max_seconds)
                    bar.update(task, advance=1, status=f"{row.id} {row.duration_s:.0f} s")
            print(f"{args.episodes} episode(s) in {ds.root}")
        else:
            from .teleop import record_keyboard
            record_keyboard(ds, spec, params, args)
        print(f"next: msbot info {ds.root}  |  msbot label rules {ds.root}  |  msbot view {ds.root}")
    finally:
        ds.close()
    return 0


def _handle_unfinished(ds: Dataset, auto: bool):
    from ..format.episode import recover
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


def record_scripted(ds: Dataset, spec: TaskSpec, params: dict, seed: int, operator: str = "scripted",
                    sim_params: dict | None = None, max_seconds: float = MAX_EPISODE_S):
    """Record one episode of the simulator driven by its scripted expert; register it and return its catalog row.

    The simulator runs at full speed through the same threaded recorder as live teleoperation (offline mode: the
    recorder blocks the simulator rather than drop a frame)."""
    from .devices.sim import SimRobot
    from .recorder import Session
    robot = SimRobot(spec, params, sim_params, realtime=False)
    with Session(ds, spec, params, robot, operator, "scripted", max_seconds=max_seconds,
                 meta={"sim_params": sim_params or {}}, check_space=False) as session:
        take = session.begin(seed)
        try:
            expert = robot.expert(seed)
            while not take.done:
                signs = expert.act(robot.obs, robot.info)
                if signs is None:
                    break
                take.step(spec.action_for_signs(np.sign(signs).astype(int)))
            result = {k: v for k, v in take.last_info.items()
                      if k != "truth" and isinstance(v, (int, float, bool, str))}
            return take.save(result=result)
        except BaseException:
            # Ctrl-C or a failure: finish the file properly and keep it, marked, rather than lose what was recorded.
            take.interrupted()
            raise
