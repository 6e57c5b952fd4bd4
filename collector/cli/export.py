"""`msbot export mcap|lerobot`: curated copies of a dataset in the interchange formats.

The group is shared: the viewer adds `msbot export rrd` to it through parsing.subgroup.
"""
from __future__ import annotations

from ..errors import UserError
from ..format.curation import add_curation_args, curation
from ..format.dataset import Dataset
from .parsing import subgroup


def register(sub):
    g = subgroup(sub, "export", "export curated data: lerobot, mcap, rrd")
    p = g.add_parser("mcap", help="copy episodes with their current stage labels as a /stage topic "
                                  "(Foxglove, Rerun), into a new dataset")
    p.add_argument("dataset", help="source dataset directory")
    p.add_argument("out", help="new dataset directory to create (must not exist)")
    add_curation_args(p)
    p.set_defaults(func=cmd_export_mcap)

    p = g.add_parser("lerobot", help="write a LeRobotDataset v3.0 directory (videos, parquet, stage labels)")
    p.add_argument("dataset", help="source dataset directory")
    p.add_argument("out", help="directory to create (must not exist)")
    p.add_argument("--fps", type=int, help="frame rate: the task's control rate (default, e.g. 5: one frame per "
                                           "step) or the camera rate (e.g. 30: the action held for its step)")
    add_curation_args(p)
    p.add_argument("--vcodec", choices=["h264", "av1"], default="h264",
                   help="codec of the RGB and tactile videos (depth is always lossless HEVC, 12-bit mm)")
    p.add_argument("--audio-window", type=float, metavar="SECONDS",
                   help="seconds of audio per frame at 16 kHz (default: one control period)")
    p.add_argument("--no-language", action="store_true",
                   help="leave out the language_persistent column (subtask spans) for lerobot older than 0.6")
    p.add_argument("--data-file-mb", type=float, default=100.0, metavar="MB",
                   help="start a new data parquet file at the first episode boundary past this size (default 100)")
    p.add_argument("--video-file-mb", type=float, default=500.0, metavar="MB",
                   help="start a new mp4 per stream at the first episode boundary past this size (default 500)")
    p.set_defaults(func=cmd_export_lerobot)


def cmd_export_mcap(args):
    from ..interchange.mcap_copy import McapExportConfig, export_mcap
    cfg = McapExportConfig(**curation(args))
    with Dataset(args.dataset) as ds:
        r = export_mcap(ds, args.out, cfg)
    print(f"exported {r.episodes} episodes ({r.stage_messages} /stage messages) to {r.out}; "
          f"next: msbot info {r.out}")
    return 0


def cmd_export_lerobot(args):
    from ..interchange.lerobot import LeRobotExportConfig, export_lerobot
    if args.fps is not None and args.fps <= 0:
        raise UserError(f"--fps {args.fps}: must be a positive number of frames per second")
    if args.audio_window is not None and args.audio_window <= 0:
        raise UserError(f"--audio-window {args.audio_window}: must be positive")
    for flag, mb in (("--data-file-mb", args.data_file_mb), ("--video-file-mb", args.video_file_mb)):
        if mb <= 0:
            raise UserError(f"{flag} {mb}: must be positive")
    cfg = LeRobotExportConfig(fps=args.fps, vcodec=args.vcodec, audio_window_s=args.audio_window,
                              language=not args.no_language,
                              data_file_mb=args.data_file_mb, video_file_mb=args.video_file_mb, **curation(args))
    with Dataset(args.dataset) as ds:
        r = export_lerobot(ds, args.out, cfg)
    print(f"exported {r.episodes} episodes, {r.frames} frames at {r.fps} fps to {r.out} "
          f"(splits {', '.join(f'{k} {v}' for k, v in r.splits.items())})")
    return 0
