"""`msbot import ...`: datasets of other tools as msbot episodes, to view, label, correct and export."""
from __future__ import annotations

import sys

from ..errors import UserError
from .parsing import parse_params, subgroup


def register(sub):
    g = subgroup(sub, "import", "import episodes from another format: lerobot, msbot-code")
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


def cmd_import_msbot_code(args):
    from ..interchange.msbot_code import MsbotCodeImportConfig, import_msbot_code
    cfg = MsbotCodeImportConfig(task=args.task, operator=args.operator, encode=parse_params(args.encode, "--encode"))
    return report(import_msbot_code(args.source, args.dataset, cfg), args.dataset)
