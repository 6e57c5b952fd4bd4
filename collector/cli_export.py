"""`msbot export mcap`, and the curation options every export (and `msbot trainset build`) shares.

The group itself is shared: the trainer adds `msbot export lerobot` to it through collector.cli.subgroup.
"""
from __future__ import annotations

from .catalog import DEFAULT_PREFERENCE


def add_curation_args(p, split: bool = True):
    """--only-accepted, --labels, --split, --task, --seed: the same curation for every export."""
    p.add_argument("--only-accepted", action="store_true", help="export only episodes reviewed as accepted "
                   "(rejected episodes are never exported)")
    p.add_argument("--labels", default=",".join(DEFAULT_PREFERENCE), metavar="SOURCES",
                   help="label sources in order of preference; an episode's newest revision of the first source "
                        f"it has is exported (default: {','.join(DEFAULT_PREFERENCE)})")
    if split:
        p.add_argument("--split", default="20/10", metavar="TRAIN/VAL",
                       help="train/validation proportions per task-parameter setting, recorded in the output "
                            "(default: 20/10, the paper's; 1/0 puts everything in train)")
    p.add_argument("--task", help="export only this task's episodes (needed when the dataset mixes tasks)")
    p.add_argument("--seed", type=int, default=0, help="seed of the train/validation split")


def curation(args) -> dict:
    """The Dataset.select keyword arguments the curation options ask for."""
    from .dataset import parse_labels, parse_split
    return {"only_accepted": args.only_accepted, "prefer": parse_labels(args.labels),
            "split": parse_split(args.split) if getattr(args, "split", None) else None,
            "task": args.task, "seed": args.seed}


def register_export(sub):
    from .cli import subgroup
    g = subgroup(sub, "export", "export curated data: lerobot, mcap, rrd")
    p = g.add_parser("mcap", help="copy episodes with their current stage labels as a /stage topic "
                                  "(Foxglove, Rerun), into a new dataset")
    p.add_argument("dataset", help="source dataset directory")
    p.add_argument("out", help="new dataset directory to create (must not exist)")
    add_curation_args(p)
    p.set_defaults(func=cmd_export_mcap)


def cmd_export_mcap(args):
    from .dataset import Dataset
    from .export_mcap import McapExportConfig, export_mcap
    cfg = McapExportConfig(**curation(args))
    with Dataset(args.dataset) as ds:
        r = export_mcap(ds, args.out, cfg)
    print(f"exported {r.episodes} episodes ({r.stage_messages} /stage messages) to {r.out}; "
          f"next: msbot info {r.out}")
    return 0
