"""`msbot import lerobot|msbot-code`: datasets of other tools as msbot episodes, to view, label and correct."""
from __future__ import annotations

from .parsing import parse_params, subgroup


def register(sub):
    g = subgroup(sub, "import", "import episodes from another format: lerobot, msbot-code")
    p = g.add_parser("lerobot", help="a LeRobot v3.0 dataset as episodes of a dataset (created if missing)")
    p.add_argument("source", help="the LeRobot dataset directory (meta/, data/, videos/)")
    p.add_argument("dataset", help="msbot dataset directory to add the episodes to")
    p.add_argument("--task", help="task spec (name or .toml) of the episodes (default: the one an msbot export "
                                  "names); for continuous actions it needs a [continuous_actions] table")
    p.add_argument("--operator", default="lerobot-import", help="operator recorded with the episodes")
    p.set_defaults(func=cmd_import_lerobot)

    p = g.add_parser("msbot-code", help="takes recorded by the official MS-Bot code (its data/pour or data/peg "
                                        "folders) as episodes of a dataset (created if missing)")
    p.add_argument("source", metavar="DIR", help="the code's data/pour or data/peg folder (one folder per take), "
                                                 "or one take's folder")
    p.add_argument("dataset", help="msbot dataset directory to add the episodes to")
    p.add_argument("--task", help="task spec (name or .toml) with a [sources.msbot_code] table (default: the "
                                  "shipped spec whose data folder, pour or peg, is in DIR's path, else whose files "
                                  "the takes hold)")
    p.add_argument("--encode", action="append", metavar="STREAM=ENCODING",
                   help="re-encode a picture stream, e.g. rgb=h264:crf=23 (default: the PNG files stored as they "
                        "are: lossless, six times the size of h264 or more); repeatable")
    p.add_argument("--operator", default="msbot-code-import", help="operator recorded with the episodes")
    p.set_defaults(func=cmd_import_msbot_code)


def cmd_import_lerobot(args):
    from ..interchange.lerobot_import import LeRobotImportConfig, import_lerobot
    r = import_lerobot(args.source, args.dataset, LeRobotImportConfig(task=args.task, operator=args.operator))
    print(f"imported {r.episodes} episodes ({r.frames} frames, {r.labelled} with stage labels) into {args.dataset}; "
          f"next: msbot view {args.dataset}  |  msbot label rules {args.dataset}")
    return 0


def cmd_import_msbot_code(args):
    from ..interchange.msbot_code import MsbotCodeImportConfig, import_msbot_code
    cfg = MsbotCodeImportConfig(task=args.task, operator=args.operator,
                                encode=parse_params(args.encode, "--encode"))
    r = import_msbot_code(args.source, args.dataset, cfg)
    for line in r.notes:
        print(line)
    print(f"{r.summary(args.dataset)}; next: msbot info {args.dataset}  |  msbot label rules {args.dataset}")
    return 0
