"""`msbot assign`: annotators' queues, with a share of episodes given to two annotators (for agreement)."""
from __future__ import annotations

from ..errors import UserError


def register(sub):
    p = sub.add_parser("assign", help="give annotators queues of episodes, a share to two of them; show progress")
    p.add_argument("dataset")
    p.add_argument("--annotators", help="comma-separated names (without it: print each annotator's progress)")
    p.add_argument("--overlap", type=float, default=0.2,
                   help="share of the episodes given to two annotators, whose agreement `msbot label agreement` "
                        "measures (default 0.2)")
    p.add_argument("--task", help="only this task's episodes")
    p.add_argument("--status", choices=["unreviewed", "accepted", "rejected"], help="only episodes with this status")
    p.add_argument("--reassign", action="store_true",
                   help="include episodes that already have annotators (a new round replaces their queue entries; "
                        "the old round stays in the catalog)")
    p.add_argument("--seed", type=int, default=0, help="which episodes are shared (default 0)")
    p.set_defaults(func=cmd_assign)


def cmd_assign(args):
    from ..format.assign import plan, progress
    from ..format.dataset import Dataset
    with Dataset(args.dataset) as ds:
        cat = ds.catalog
        if args.annotators is not None:
            have = cat.assignments()
            ids = [e.id for e in cat.episodes(task=args.task, status=args.status)
                   if args.reassign or e.id not in have]
            if not ids:
                raise UserError(f"{args.dataset}: no episode to assign (all have annotators: --reassign to redo)"
                                if have else f"{args.dataset}: no episode matches")
            pairs = plan(ids, args.annotators.split(","), args.overlap, args.seed)
            rnd = cat.assign(pairs)
            shared = len(pairs) - len(ids)
            print(f"round {rnd}: {len(ids)} episodes to {len(set(w for _, w in pairs))} annotators, "
                  f"{shared} of them to two")
        rows = progress(cat)
    if not rows:
        raise UserError(f"{args.dataset}: no annotator has a queue yet (msbot assign {args.dataset} "
                        "--annotators a,b,c)")
    from rich.markup import escape

    from ..tables import Col, FitTable, console
    t = FitTable(Col("annotator"), *(Col(h, "right") for h in ("assigned", "done", "left", "shared with another")),
                 title="annotators' queues")
    for r in rows:
        t.add_row(escape(r.annotator), str(r.assigned), str(r.done), str(r.left), str(r.shared))
    t.print(console())
    return 0
