"""`msbot stages show|rename|merge`: a task's stage names for the whole dataset, versioned (collector/format/
stage_vocabulary.py). The labeler adds `msbot stages propose` (names and boundaries from an LLM) to the group."""
from __future__ import annotations

import json
import os

from ..errors import UserError
from .parsing import subgroup


def register(sub):
    g = subgroup(sub, "stages", "a task's stage names for the whole dataset: show, rename, merge, propose")
    p = g.add_parser("show", help="each task's current stage names and the versions before them")
    p.add_argument("dataset")
    p.add_argument("--task", help="only this task")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_show)

    p = g.add_parser("rename", help="rename a stage in every episode of its task (the old names stay with the "
                                    "revisions written under them)")
    p.add_argument("dataset")
    p.add_argument("old", help="the stage's current name")
    p.add_argument("new", help="its new name")
    _common(p)
    p.set_defaults(func=cmd_rename)

    p = g.add_parser("merge", help="merge adjacent stages into one in every episode of their task; every label "
                                   "revision reads in the merged stage, and keeps its own stages")
    p.add_argument("dataset")
    p.add_argument("names", nargs="+", metavar="STAGE", help="two or more adjacent stages")
    p.add_argument("--into", required=True, metavar="NAME", help="the merged stage's name (may be one of theirs)")
    _common(p)
    p.set_defaults(func=cmd_merge)


def _common(p):
    p.add_argument("--task", help="the task whose stages these are (needed only when several tasks have them)")
    p.add_argument("--author", default=os.environ.get("USER", "unknown"), help="who made the change (default $USER)")


def task_for(ds, task: str | None, names=()) -> str:
    """The task a command means: --task, else the one whose current stages hold every name, else the only one."""
    tasks = ds.tasks()
    if not tasks:
        raise UserError(f"{ds.root}: no episodes")
    if task is not None:
        if task not in tasks:
            raise UserError(f"--task {task!r}: no episode of that task in {ds.root} (tasks: {', '.join(tasks)})")
        return task
    if len(tasks) == 1:
        return tasks[0]
    having = [t for t in tasks if all(n in ds.stage_vocabulary(t).stages for n in names)] if names else []
    if len(having) == 1:
        return having[0]
    raise UserError(f"{ds.root} holds tasks {', '.join(tasks)}; say which with --task")


def describe(ds, task: str) -> dict:
    """A task's vocabulary: the current stages and every version, with how many revisions each holds and
    whether they read in the current stages."""
    from ..format.stage_vocabulary import readable_from
    chain = ds.catalog.stage_chain(task)
    now = ds.stage_vocabulary(task)
    counts = ds.catalog.revision_counts(task)
    lo = readable_from(chain)
    versions = []
    for v in sorted(set(chain) | {0}):
        voc = chain.get(v) or ds.stage_vocabulary(task, 0)
        versions.append({"version": v, "change": voc.change, "stages": list(voc.stages),
                         "mapping": list(voc.mapping) if voc.mapping is not None else None, "author": voc.author,
                         "created_at": voc.created_at, "info": voc.info, "revisions": counts.get(v, 0),
                         "read_in_current": v >= lo})
    return {"task": task, "version": now.version, "stages": list(now.stages), "versions": versions}


def cmd_show(args):
    from ..format.dataset import Dataset
    with Dataset(args.dataset) as ds:
        tasks = [task_for(ds, args.task)] if args.task else ds.tasks()
        if not tasks:
            raise UserError(f"{args.dataset}: no episodes")
        out = [describe(ds, t) for t in tasks]
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    for d in out:
        print(f"task {d['task']}: {' > '.join(d['stages'])} (stage vocabulary version {d['version']})")
        for v in d["versions"]:
            what = {"spec": "the spec's stages", "rename": "renamed", "merge": "merged", "propose": "proposed",
                    "import": "imported"}.get(v["change"], v["change"])
            who = f" by {v['author']}" if v["author"] else ""
            when = f" {v['created_at']}" if v["created_at"] and v["version"] else ""
            reads = "" if v["read_in_current"] or not v["revisions"] else \
                " (kept under their own stages: a later proposal replaced them)"
            print(f"  version {v['version']}: {' > '.join(v['stages'])}  [{what}{who}{when}; "
                  f"{v['revisions']} revisions{reads}]")
    return 0


def _report(ds, task: str, v, what: str):
    from ..format.stage_vocabulary import readable_from
    counts = ds.catalog.revision_counts(task)
    lo = readable_from(ds.catalog.stage_chain(task))
    older = sum(n for k, n in counts.items() if lo <= k < v.version)
    print(f"task {task}: {what}; stages now {' > '.join(v.stages)} (stage vocabulary version {v.version}); "
          f"{older} revisions written before keep their own stage names and read in the new ones")


def cmd_rename(args):
    from ..format.dataset import Dataset
    with Dataset(args.dataset) as ds:
        task = task_for(ds, args.task, [args.old])
        v = ds.rename_stage(task, args.old, args.new, args.author)
        _report(ds, task, v, f"stage {args.old!r} renamed {args.new!r}")
    return 0


def cmd_merge(args):
    from ..format.dataset import Dataset
    with Dataset(args.dataset) as ds:
        task = task_for(ds, args.task, args.names)
        v = ds.merge_stages(task, args.names, args.into, args.author)
        _report(ds, task, v, f"stages {', '.join(args.names)} merged into {args.into!r}")
    return 0
