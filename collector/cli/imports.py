"""`msbot import lerobot|rosbag`: datasets and recordings of other tools as msbot episodes, to view, label and
correct."""
from __future__ import annotations

from .parsing import subgroup


def register(sub):
    g = subgroup(sub, "import", "import episodes from another format: lerobot, rosbag")
    p = g.add_parser("lerobot", help="a LeRobot v3.0 dataset as episodes of a dataset (created if missing)")
    p.add_argument("source", help="the LeRobot dataset directory (meta/, data/, videos/)")
    p.add_argument("dataset", help="msbot dataset directory to add the episodes to")
    p.add_argument("--task", help="task spec (name or .toml) of the episodes (default: the one an msbot export "
                                  "names); for continuous actions it needs a [continuous_actions] table")
    p.add_argument("--operator", default="lerobot-import", help="operator recorded with the episodes")
    p.set_defaults(func=cmd_import_lerobot)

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


def cmd_import_lerobot(args):
    from ..interchange.lerobot_import import LeRobotImportConfig, import_lerobot
    r = import_lerobot(args.source, args.dataset, LeRobotImportConfig(task=args.task, operator=args.operator))
    print(f"imported {r.episodes} episodes ({r.frames} frames, {r.labelled} with stage labels) into {args.dataset}; "
          f"next: msbot view {args.dataset}  |  msbot label rules {args.dataset}")
    return 0


def cmd_import_rosbag(args):
    from ..errors import UserError
    from ..interchange.rosbag_import import RosbagImportConfig, import_rosbag, print_map, print_spec
    if args.print_map or args.print_spec:
        if len(args.paths) != 1:
            raise UserError(f"--print-{'map' if args.print_map else 'spec'} describes one bag; give one BAG and no "
                            "DATASET")
        if args.print_map and (args.map or args.print_spec):
            raise UserError("--print-map writes a map from the bag alone; use --print-spec with --map")
        print(print_map(args.paths[0]) if args.print_map else print_spec(args.paths[0], args.map), end="")
        return 0
    if len(args.paths) < 2:
        raise UserError(f"give the bags and then the dataset to import into (or --print-map to see the map for "
                        f"{args.paths[0]})")
    *bags, dataset = args.paths
    r = import_rosbag(bags, dataset, RosbagImportConfig(map=args.map, task=args.task, operator=args.operator))
    for note in r.notes:
        print(f"note: {note}")
    print(r.summary(dataset))
    if not args.task:
        print(f"task spec: the starting one ({r.spec.name}: stages {', '.join(r.spec.stages)}); to edit it: "
              f"msbot import rosbag {bags[0]} {'--map ' + args.map + ' ' if args.map else ''}--print-spec > "
              f"{r.spec.name}.toml, then import into a new dataset with --task {r.spec.name}.toml")
    print(f"next: msbot info {dataset}  |  msbot view {dataset}  |  msbot label changepoint {dataset}")
    return 0
