"""Curation options shared by every export and by `msbot trainset build`: which episodes, which labels, which split.
They all end in Dataset.select."""

# Simulator truth is a reference to score labels against, not a label source a policy should learn from by default.
CURATION_PREFERENCE = ("human", "llm", "rule", "changepoint")


def add_curation_args(p, split: bool = True):
    """--only-accepted, --labels, --split, --task, --seed: the same curation for every export and trainset."""
    p.add_argument("--only-accepted", action="store_true", help="only episodes reviewed as accepted "
                   "(rejected episodes are never used)")
    p.add_argument("--labels", default=",".join(CURATION_PREFERENCE), metavar="SOURCES",
                   help="label sources in order of preference; an episode's newest revision of the first source "
                        f"it has is used (default: {','.join(CURATION_PREFERENCE)}; add truth for simulator ground truth)")
    if split:
        p.add_argument("--split", default="20/10", metavar="TRAIN/VAL",
                       help="train/validation proportions per task-parameter setting, recorded in the output "
                            "(default: 20/10, the paper's; 1/0 puts everything in train)")
    p.add_argument("--task", help="only this task's episodes (needed when the dataset mixes tasks)")
    p.add_argument("--seed", type=int, default=0, help="seed of the train/validation split")


def curation(args) -> dict:
    """The Dataset.select keyword arguments the curation options ask for."""
    from .dataset import parse_labels, parse_split
    return {"only_accepted": args.only_accepted, "prefer": parse_labels(args.labels),
            "split": parse_split(args.split) if getattr(args, "split", None) else None,
            "task": args.task, "seed": args.seed}
