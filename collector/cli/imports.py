"""`msbot import ...`: datasets of other tools as msbot episodes, to view, label, correct and export."""
from __future__ import annotations

import sys

from ..errors import UserError
from .parsing import subgroup


def register(sub):
    g = subgroup(sub, "import", "import episodes from another format: lerobot")
    p = g.add_parser("lerobot", help="a LeRobot dataset (v2.0, v2.1, v3.0; any robot) as episodes of a dataset "
                                     "(created if missing)")
    p.add_argument("source", help="the LeRobot dataset directory (meta/, data/, videos/)")
    p.add_argument("dataset", nargs="?", help="msbot dataset directory to add the episodes to")
    p.add_argument("--task", help="task spec (name or .toml) of the episodes; default: an msbot export's own task, "
                                  "else a starting spec written from the dataset's metadata (see --print-spec)")
    p.add_argument("--print-spec", action="store_true",
                   help="print the starting spec written from the dataset's metadata, to edit and give as --task")
    p.add_argument("--skip-missing-video", action="store_true",
                   help="import an episode whose video file is missing, elsewhere, of another codec or short, "
                        "without that stream (its metadata lists the streams it lacks)")
    p.add_argument("--video", choices=("remux", "transcode"), default="remux",
                   help="remux: keep the video as encoded where the episode format can (h264, HEVC, AV1, VP9); "
                        "transcode: decode and encode every stream as h264")
    p.add_argument("--operator", default="lerobot-import", help="operator recorded with the episodes")
    p.set_defaults(func=cmd_import_lerobot)


def report(r, dataset) -> int:
    for note in r.notes:
        print(f"note: {note}", file=sys.stderr)
    print(r.summary(dataset) + f"; next: msbot view {dataset}  |  msbot label changepoint {dataset}")
    return 0


def cmd_import_lerobot(args):
    from ..interchange.lerobot_import import LeRobotImportConfig, LeRobotSource, import_lerobot, starting_spec
    if args.print_spec:
        sys.stdout.write(starting_spec(LeRobotSource(args.source)).source)
        return 0
    if not args.dataset:
        raise UserError("give the msbot dataset directory to import into (or --print-spec)")
    cfg = LeRobotImportConfig(task=args.task, operator=args.operator, skip_missing_video=args.skip_missing_video,
                              video=args.video)
    return report(import_lerobot(args.source, args.dataset, cfg), args.dataset)
