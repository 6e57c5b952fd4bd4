"""`msbot collect`: record demonstrations into a dataset, by the simulator's expert or by keyboard."""
from __future__ import annotations

import os
import sys

from ..errors import UserError
from ..format.dataset import Dataset
from ..format.spec import load_task
from ..record.recorder import MAX_EPISODE_S
from .parsing import hardware_arguments, parse_params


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
    p.add_argument("--encode", action="append", metavar="STREAM=ENCODING",
                   help="how a camera or depth stream is stored (repeatable): h264[:crf=23] or jpeg[:quality=90] for "
                        "images, delta[:step_mm=1] (lossless; 3: within 1 mm, 5: within 2 mm) or raw for depth. "
                        "Default: rgb h264:crf=23, tactile h264:crf=12, depth delta:step_mm=5 (docs/formats.md)")
    p.add_argument("--display", choices=["foxglove", "none"], default=None,
                   help="live view of the take's streams: foxglove serves them on loopback for the Foxglove app "
                        "(Open connection, the URL on the status line; over SSH forward the port: ssh -L "
                        "8765:127.0.0.1:8765). Default: foxglove with --teleop keyboard, none with scripted")
    p.add_argument("--display-port", type=int, default=8765, help="the live view's port (default 8765; taken: any)")
    hardware_arguments(p, "hardware (--robot xarm)",
                       "the task's modalities to record beside the arm's pose, comma-separated, or none (default: "
                       "all of them; none: the arm alone, e.g. against msbot fake-xarm)")
    p.set_defaults(func=cmd_collect)


def cmd_collect(args):
    spec = load_task(args.task)
    params = spec.resolve_params(parse_params(args.param))
    if args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    if args.max_seconds <= 0:
        raise UserError("--max-seconds must be positive")
    encodings = parse_params(args.encode, "--encode")
    from ..format.codecs import parse_encoding
    for stream, text in encodings.items():
        parse_encoding(text, None, f"--encode {stream}")   # the stream's kind is checked once the sensors are known
    args.encodings = encodings
    ds = Dataset(args.dataset, create=True)
    try:
        _handle_unfinished(ds, args.recover)
        if args.teleop == "scripted":
            if args.robot != "sim":
                raise UserError(f"--teleop scripted drives the simulator only; use --teleop keyboard with "
                                f"--robot {args.robot}")
            from ..progress import progress
            from ..record.display import open_display
            from ..record.scripted import record_scripted
            display = open_display(args.display or "none", spec, port=args.display_port)
            if display is not None:
                print(display.describe())
            try:
                with progress() as bar:
                    task = bar.add_task(f"recording {spec.name}", total=args.episodes, status="")
                    for k in range(args.episodes):
                        row = record_scripted(ds, spec, params, seed=args.seed + k, operator=args.operator,
                                              max_seconds=args.max_seconds, encodings=encodings, display=display)
                        bar.update(task, advance=1, status=f"{row.id} {row.duration_s:.0f} s")
            finally:
                if display is not None:
                    display.close()
            print(f"{args.episodes} episode(s) in {ds.root}")
        else:
            from ..record.teleop import record_keyboard
            record_keyboard(ds, spec, params, args)
        print(f"next: msbot info {ds.root}  |  msbot label rules {ds.root}  |  msbot view {ds.root}")
    finally:
        ds.close()
    return 0


def _handle_unfinished(ds: Dataset, auto: bool):
    from ..format.episode import recover
    files = []
    for f in ds.unfinished():
        if f.stat().st_size == 0:   # a name reserved by a recorder that died before writing: nothing to keep
            f.unlink()
        else:
            files.append(f)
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
