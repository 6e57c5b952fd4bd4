"""`msbot import ...`: datasets of other tools as msbot episodes, to view, label, correct and export."""
from __future__ import annotations

import sys

from ..errors import UserError
from .parsing import parse_params, subgroup


def register(sub):
    g = subgroup(sub, "import", "import episodes from another format: lerobot, msbot-code, rosbag")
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

    p = g.add_parser("rosbag", help="ROS 1 and ROS 2 bags as episodes of a dataset (created if missing)",
                     usage="msbot import rosbag BAG... DATASET [--map MAP] [--task SPEC] [--operator NAME]\n"
                           "       msbot import rosbag BAG --print-map\n"
                           "       msbot import rosbag BAG --print-spec [--map MAP]",
                     description="Import ROS bags (ROS 1 .bag files, ROS 2 bag folders with sqlite3 or MCAP "
                                 "storage, .mcap files) as episodes: one bag is one episode unless the map splits it. "
                                 "Without --map, the starting map that --print-map shows is used.")
    p.add_argument("paths", nargs="+", metavar="BAG",
                   help="the bags, then the msbot dataset directory to add the episodes to (with --print-map or "
                        "--print-spec: one bag and no dataset)")
    p.add_argument("--map", help="TOML map: which topic becomes which stream, which gives the control steps, "
                                 "how a bag splits into episodes (start from --print-map)")
    p.add_argument("--print-map", action="store_true",
                   help="print a starting map for the bag (its topics, types, counts and rates) and exit")
    p.add_argument("--print-spec", action="store_true",
                   help="print the starting task spec for the bag (and --map) and exit")
    p.add_argument("--task", help="task spec (name or .toml) of the episodes (default: the starting spec; "
                                  "see --print-spec)")
    p.add_argument("--operator", default="rosbag-import", help="operator recorded with the episodes")
    p.set_defaults(func=cmd_import_rosbag)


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


def cmd_import_rosbag(args):
    from ..interchange.rosbag_import import RosbagImportConfig, import_rosbag, print_map, print_spec
    if args.print_map or args.print_spec:
        if len(args.paths) != 1:
            raise UserError(f"--print-{'map' if args.print_map else 'spec'} describes one bag; give one BAG and no "
                            "DATASET")
        if args.print_map and (args.map or args.print_spec):
            raise UserError("--print-map writes a map from the bag alone; use --print-spec with --map")
        sys.stdout.write(print_map(args.paths[0]) if args.print_map else print_spec(args.paths[0], args.map))
        return 0
    if len(args.paths) < 2:
        raise UserError(f"give the bags and then the dataset to import into (or --print-map to see the map for "
                        f"{args.paths[0]})")
    *bags, dataset = args.paths
    r = import_rosbag(bags, dataset, RosbagImportConfig(map=args.map, task=args.task, operator=args.operator))
    if not args.task:
        print(f"task spec: the starting one ({r.spec.name}: stages {', '.join(r.spec.stages)}); to edit it: "
              f"msbot import rosbag {bags[0]} {'--map ' + args.map + ' ' if args.map else ''}--print-spec > "
              f"{r.spec.name}.toml, then import into a new dataset with --task {r.spec.name}.toml")
    return report(r, dataset)
