"""`msbot import lerobot`: datasets of other tools as msbot episodes, to view, label and correct."""
from __future__ import annotations

from .parsing import subgroup


def register(sub):
    g = subgroup(sub, "import", "import episodes from another format: lerobot")
    p = g.add_parser("lerobot", help="a LeRobot v3.0 dataset as episodes of a dataset (created if missing)")
    p.add_argument("source", help="the LeRobot dataset directory (meta/, data/, videos/)")
    p.add_argument("dataset", help="msbot dataset directory to add the episodes to")
    p.add_argument("--task", help="task spec (name or .toml) of the episodes (default: the one an msbot export "
                                  "names); for continuous actions it needs a [continuous_actions] table")
    p.add_argument("--operator", default="lerobot-import", help="operator recorded with the episodes")
    p.set_defaults(func=cmd_import_lerobot)


def cmd_import_lerobot(args):
    from ..interchange.lerobot_import import LeRobotImportConfig, import_lerobot
    r = import_lerobot(args.source, args.dataset, LeRobotImportConfig(task=args.task, operator=args.operator))
    print(f"imported {r.episodes} episodes ({r.frames} frames, {r.labelled} with stage labels) into {args.dataset}; "
          f"next: msbot view {args.dataset}  |  msbot label rules {args.dataset}")
    return 0
