"""`msbot export mcap`.

The group itself is shared: the trainer adds `msbot export lerobot` to it through collector.cli.subgroup.
"""
from __future__ import annotations

from ..format.curation import add_curation_args, curation


def register_export(sub):
    from .app import subgroup
    g = subgroup(sub, "export", "export curated data: lerobot, mcap, rrd")
    p = g.add_parser("mcap", help="copy episodes with their current stage labels as a /stage topic "
                                  "(Foxglove, Rerun), into a new dataset")
    p.add_argument("dataset", help="source dataset directory")
    p.add_argument("out", help="new dataset directory to create (must not exist)")
    add_curation_args(p)
    p.set_defaults(func=cmd_export_mcap)


def cmd_export_mcap(args):
    from ..format.dataset import Dataset
    from ..interchange.mcap_copy import McapExportConfig, export_mcap
    cfg = McapExportConfig(**curation(args))
    with Dataset(args.dataset) as ds:
        r = export_mcap(ds, args.out, cfg)
    print(f"exported {r.episodes} episodes ({r.stage_messages} /stage messages) to {r.out}; "
          f"next: msbot info {r.out}")
    return 0
