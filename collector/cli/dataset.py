"""The commands on datasets and episode files: info, recover, catalog rebuild / export-labels / import-labels,
review, tasks."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from ..errors import UserError


def register(sub):
    p = sub.add_parser("info", help="describe a dataset or one episode file")
    p.add_argument("path", help="dataset directory or episode .mcap file")
    p.add_argument("--json", action="store_true", help="print JSON (keys: docs/formats.md, msbot info --json)")
    p.add_argument("--sort", choices=("score", "recorded", "duration"), default="score",
                   help="dataset: order of the episodes (score: the ones needing a look first; recorded: oldest "
                        "first; duration: longest first)")
    p.add_argument("--flag", metavar="NAME",
                   help="dataset: only the episodes with this quality flag raised (names: docs/annotating.md)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("recover", help="make a valid indexed copy of an episode whose writer died")
    p.add_argument("file", help="the damaged .mcap or .mcap.partial file (never modified)")
    p.add_argument("-o", "--output", help="where to write the copy (default: beside it)")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("catalog", help="rebuild the catalog; export or import annotators' label revisions")
    csub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    q = csub.add_parser("rebuild", help="recreate catalog.sqlite from the episode files (old one kept as backup)")
    q.add_argument("dataset")
    q.set_defaults(func=cmd_catalog_rebuild)
    q = csub.add_parser("export-labels", help="write every human label revision to a JSON file")
    q.add_argument("dataset")
    q.add_argument("out", help="JSON file to write")
    q.set_defaults(func=cmd_catalog_export)
    q = csub.add_parser("import-labels", help="add human label revisions from a JSON file (duplicates skipped)")
    q.add_argument("dataset")
    q.add_argument("file", help="JSON file written by export-labels")
    q.set_defaults(func=cmd_catalog_import)

    p = sub.add_parser("review", help="mark an episode accepted or rejected, with a note")
    p.add_argument("dataset")
    p.add_argument("episode")
    p.add_argument("status", choices=["accepted", "rejected", "unreviewed"])
    p.add_argument("--note", default="")
    p.add_argument("--author", default=os.environ.get("USER", "unknown"))
    p.set_defaults(func=cmd_review)

    p = sub.add_parser("tasks", help="list the task specs, or validate a spec file")
    p.add_argument("spec", nargs="?", help="a task name or .toml file to validate and describe")
    p.set_defaults(func=cmd_tasks)


def episode_info(ep, detail: bool = True) -> dict:
    """What `msbot info --json` says of one episode file. `detail`: also read each vector stream's first message
    (its size where the channel names no elements) and each camera's first frame (its size); without it only the
    file's summary and channel records are read (a dataset's listing)."""
    meta = ep.meta
    streams = {}
    for s in ep.streams.values():
        row = {"kind": s.kind, "schema": s.schema, "count": s.count, "rate_hz": round(s.rate_hz, 3)}
        if s.kind in ("image", "depth"):
            row["encoding"] = ep.encoding(s.name)
        if s.kind == "vector" or s.name == "action":
            names = ep.names(s.name)
            size = _width(ep, s.name) if detail and s.count else None
            if names or size is not None:
                row["size"], row["names"] = size if size is not None else len(names), names
        streams[s.name] = row
    out = {"path": str(ep.path), "episode_id": meta.get("episode_id"), "task": meta.get("task"),
           "parameters": meta.get("parameters", {}), "operator": meta.get("operator"), "robot": meta.get("robot"),
           "duration_s": round(ep.duration_s, 3), "recording": ep.recording, "streams": streams}
    return {**out, **robot_info(ep, streams, detail)}


def robot_info(ep, streams: dict, detail: bool = True) -> dict:
    """The episode's action, state and cameras: {"action": {kind: "named", actions} or {kind: "vector", size, names,
    units, gripper, mode}, "state": {size, names, units, gripper} or None, "cameras": {name: {kind, encoding, size
    [w, h] (with `detail`), count, rate_hz}}}, from the file's channels and the spec stored in it."""
    try:
        spec = ep.spec
    except UserError:
        spec = None
    action = None
    if "action" in streams:
        if spec is not None and spec.discrete:
            action = {"kind": "named", "actions": [a.name for a in spec.actions]}
        else:
            vec = spec.action_vector if spec is not None else None
            action = {"kind": "vector", **_vector_info(streams["action"], vec)}
            if vec is not None:
                action["mode"] = vec.mode
    state = _vector_info(streams["state"], spec.state if spec is not None else None) if "state" in streams else None
    cameras = {}
    for name, row in streams.items():
        if row["kind"] in ("image", "depth"):
            cam = {"kind": row["kind"], "encoding": row.get("encoding", "")}
            if detail:
                cam["size"] = _frame_size(ep, name)
            cameras[name] = {**cam, "count": row["count"], "rate_hz": row["rate_hz"]}
    return {"action": action, "state": state, "cameras": cameras}


def _vector_info(row: dict, vec) -> dict:
    names = row.get("names") or (list(vec.names) if vec is not None else [])
    return {"size": row.get("size", len(names) or None), "names": names,
            "units": list(vec.units) if vec is not None else [], "gripper": vec.gripper if vec is not None else None}


def _width(ep, stream: str) -> int | None:
    """The number of values in a stream's first message (an /action of named actions: None)."""
    t = int(ep.times(stream)[0])
    got = ep.read(stream, t, t + 1)
    m = got[0].message if got else None
    values = m.get("values") if isinstance(m, dict) else None
    return len(values) if isinstance(values, list) else None


def _frame_size(ep, stream: str) -> list[int] | None:
    """[width, height] of a camera's first frame (None where it does not decode)."""
    t = int(ep.times(stream)[0]) if ep.streams[stream].count else None
    if t is None:
        return None
    try:
        frame = ep.read(stream, t, t + 1)[0].value
    except (UserError, IndexError):
        return None
    return [int(frame.shape[1]), int(frame.shape[0])]


def cmd_info(args):
    from ..format.dataset import Dataset
    from ..format.episode import Episode
    from ..format.quality import FLAGS, ensure_quality, quality_table
    path = Path(args.path)
    if args.flag is not None and args.flag not in FLAGS:
        raise UserError(f"--flag {args.flag!r}: unknown quality flag (known: {', '.join(FLAGS)})")
    if path.is_dir():
        with Dataset(path) as ds:
            table = quality_table(ds, ensure_quality(ds, progress=_stderr_bar() if args.json else True))
            episodes = {e.id: e for e in ds.catalog.episodes()}
            order = list(table)   # worst first
            if args.sort == "recorded":
                order = list(episodes)
            elif args.sort == "duration":
                order = sorted(episodes, key=lambda i: -episodes[i].duration_s)
            if args.flag:
                order = [i for i in order if args.flag in table[i].raised]
            rows, tasks = [], {}
            for eid in order:
                e, q = episodes[eid], table[eid]
                row = {"id": e.id, "task": e.task, "parameters": e.parameters, "duration_s": round(e.duration_s, 3),
                       "n_steps": e.n_steps, "path": e.path, "status": e.status, "note": e.note,
                       "recording_status": e.recording_status, "label_sources": ds.catalog.sources(e.id),
                       "quality": {"score": q.score, "issues": q.issues, "flags": q.raised,
                                   "details": {k: v for k, v in q.flags.items() if k in FLAGS}}}
                try:
                    with Episode(ds.path_of(e)) as ep:
                        row["streams"] = episode_info(ep, detail=False)["streams"]
                        if e.task not in tasks:   # each task's robot, described once (its first readable file)
                            tasks[e.task] = robot_info(ep, episode_info(ep)["streams"])
                except UserError as err:
                    row["error"] = str(err)
                rows.append(row)
            info = {"path": str(path), "episodes": rows, "count": len(rows), "tasks": tasks,
                    "duration_s": round(sum(r["duration_s"] for r in rows), 3),
                    "sort": args.sort, "flag": args.flag, "total": len(episodes),
                    "unfinished": [str(p) for p in ds.unfinished()]}
            for task in tasks:   # the dataset's stage names: the spec's, or as renamed, merged or proposed since
                try:
                    v = ds.stage_vocabulary(task)
                    tasks[task] = {**tasks[task], "stages": list(v.stages), "stages_version": v.version}
                except UserError:
                    pass
        if args.json:
            print(json.dumps(info, indent=2))
        else:
            _print_dataset(info)
        return 0
    if not path.exists():
        raise UserError(f"{path}: no such file or directory")
    with Episode(path) as ep:
        info = episode_info(ep)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        _print_episode(info)
    return 0


def _stderr_bar():
    """The usual progress bar, on stderr: stdout carries the JSON."""
    from rich.console import Console
    from rich.progress import Progress
    from ..progress import progress
    return Progress(*progress().columns, console=Console(stderr=True))


def _print_episode(info: dict):
    from rich.markup import escape

    from ..tables import Col, FitTable, console
    c = console()
    c.print(f"[bold]{escape(info['path'])}[/]  task {info['task']}  {info['duration_s']:.1f} s  "
            f"params {escape(json.dumps(info['parameters']))}  status {info['recording'].get('status', '?')}")
    t = FitTable(Col("stream"), Col("kind", drop=2), Col("messages", "right", drop=1), Col("rate (Hz)", "right"),
                 Col("holds"))
    for name, s in info["streams"].items():
        t.add_row(escape(name), s["kind"], str(s["count"]), f"{s['rate_hz']:.2f}", escape(_holds(s)))
    t.print(c)
    for line in _robot_lines(info):
        c.print(line, highlight=False, markup=False)


def _holds(stream: dict) -> str:
    """A stream's content in a few words: a camera's encoding, a vector's size and element names."""
    if "encoding" in stream:
        return stream["encoding"]
    return f"{stream['size']} values" if stream.get("size") is not None else ""


def _robot_lines(info: dict) -> list[str]:
    """The action, state and cameras of an episode (or a task) in a line each."""
    out = []
    a = info.get("action")
    if a and a["kind"] == "named":
        out.append(f"action: named ({', '.join(a['actions'])})")
    elif a:
        out.append(f"action: a vector of {a['size']}" + (f" ({a['mode']})" if a.get("mode") else "") +
                   (f": {_elements(a)}" if a["names"] else "") + (f"; gripper {a['gripper']}" if a["gripper"] else ""))
    if info.get("state"):
        st = info["state"]
        out.append(f"state: a vector of {st['size']}" + (f": {_elements(st)}" if st["names"] else ""))
    for name, row in (info.get("streams") or {}).items():   # vector sensors: a wrench, joint efforts
        if row["kind"] == "vector" and name != "state" and row.get("size") is not None:
            out.append(f"{name}: a vector of {row['size']}" + (f": {', '.join(row['names'])}" if row["names"] else ""))
    cams = info.get("cameras") or {}
    if cams:
        out.append("cameras: " + ", ".join(
            f"{n} ({c['kind']}, {c['encoding'] or '?'}" + (f", {c['size'][0]}x{c['size'][1]}" if c.get("size") else "")
            + ")" for n, c in cams.items()))
    return out


def _elements(v: dict) -> str:
    """Element names, each run of one unit followed by it: "a, b [deg], c [percent]"."""
    names, units = v["names"], v.get("units") or []
    if len(units) != len(names):
        return ", ".join(names)
    return ", ".join(n + (f" [{u}]" if k + 1 == len(names) or units[k + 1] != u else "")
                     for k, (n, u) in enumerate(zip(names, units)))


def _print_dataset(info: dict):
    from rich.markup import escape

    from ..tables import Col, FitTable, console
    c = console()
    shown = f"{info['count']} episodes" if info["flag"] is None else \
        f"{info['count']} of {info['total']} episodes flagged {info['flag']}"
    c.print(f"[bold]{escape(info['path'])}[/]: {shown}, {info['duration_s'] / 60:.1f} min; "
            f"sorted by {info['sort']}", highlight=False)
    for task, robot in info["tasks"].items():
        stages = [f"stages {' > '.join(robot['stages'])}" + (f" (stage vocabulary version {robot['stages_version']})"
                                                            if robot["stages_version"] else "")] \
            if "stages" in robot else []
        c.print(f"task {task}: " + "; ".join(stages + _robot_lines(robot)), highlight=False, markup=False)
    # where the terminal is narrow, what a look needs stays: the id (whole, what one copies), score and issues
    one_task = len({r["task"] for r in info["episodes"]}) <= 1   # then the line above names it
    t = FitTable(Col("episode"), Col("task", drop=9 if one_task else 3), Col("parameters", drop=7),
                 Col("s", "right", drop=5), Col("steps", "right", drop=8), Col("labels", drop=6),
                 Col("review", drop=4), Col("score", "right"), Col("issues"))
    for r in info["episodes"]:
        q = r["quality"]
        t.add_row(escape(r["id"]) + (" [red](unreadable)[/]" if "error" in r else ""), escape(r["task"]),
                  escape(" ".join(f"{k}={v}" for k, v in r["parameters"].items())), f"{r['duration_s']:.1f}",
                  str(r["n_steps"]), ", ".join(r["label_sources"]), r["status"], f"{q['score']:g}",
                  escape("; ".join("unreadable" if i.startswith("unreadable") else i for i in q["issues"]) or "-"))
    t.print(c)
    for r in info["episodes"]:
        if "error" in r:
            c.print(f"[red]unreadable[/] {r['id']}: {r['error']}", markup=True, highlight=False)
    for p in info["unfinished"]:
        c.print(f"[yellow]unfinished[/] {p}: run msbot recover {p}")


def cmd_recover(args):
    from ..format.episode import recover
    src = Path(args.file)
    if not src.exists():
        raise UserError(f"{src}: no such file")
    r = recover(src, args.output)
    tail = "; the incomplete tail was dropped" if r.damaged_tail else ""
    tail += f"; {r.damaged_chunks} damaged chunks skipped" if r.damaged_chunks else ""
    print(f"recovered {r.messages} messages in {r.chunks} chunks on {r.channels} channels into {r.output}{tail}")
    return 0


def cmd_catalog_rebuild(args):
    from ..format.dataset import Dataset
    from ..progress import track
    with Dataset(args.dataset, open_catalog=False) as ds:   # the old catalog may be garbage: never opened
        r = ds.rebuild(progress=track)
    revs = ", ".join(f"{n} {s}" for s, n in r["revisions"].items()) or "none"
    print(f"catalog rebuilt from {r['journal_lines']} journal lines: {r['episodes']} episodes, {r['reviews']} "
          f"reviews, revisions {revs} ({r['parents']} with parents); {r['human_revisions']} human revisions restored"
          + (f"; old catalog kept as {r['backup']}" if r["backup"] else ""))
    if r["vocabularies"]:
        print("stage names: " + "; ".join(f"{t} at version {v}" for t, v in r["vocabularies"].items())
              + " (msbot stages show)")
    if r["steps_made"]:
        print(f"steps files made again: {r['steps_made']} (what labelling reads of an episode, without its media)")
    if r["torn_tail"]:
        print("left out: a torn last journal line (a write that never finished, so never acknowledged)")
    if r["legacy_human_revisions"]:
        print(f"imported {r['legacy_human_revisions']} human revisions from the old labels/human.jsonl")
    for eid in r["missing"]:
        print(f"missing: episode {eid}: its file is gone; its catalog rows and labels are kept", file=sys.stderr)
    for s in r["skipped"]:
        print(f"skipped: {s}", file=sys.stderr)
    return 0


def cmd_catalog_export(args):
    from ..format.atomic import write_text
    from ..format.dataset import Dataset
    with Dataset(args.dataset) as ds:
        items = ds.catalog.export_human()
    write_text(args.out, json.dumps({"human_revisions": items}, indent=1))
    print(f"wrote {len(items)} human revisions to {args.out}")
    return 0


def cmd_catalog_import(args):
    from ..format.dataset import Dataset
    path = Path(args.file)
    try:
        doc = json.loads(path.read_text())
        items = doc["human_revisions"] if isinstance(doc, dict) else doc
        if not isinstance(items, list):
            raise TypeError
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None
    except (json.JSONDecodeError, KeyError, TypeError):
        raise UserError(f"{path}: not a label export (expected {{\"human_revisions\": [...]}})") from None
    with Dataset(args.dataset) as ds:
        n = ds.catalog.import_human(items)
    print(f"imported {n} human revisions ({len(items) - n} already present or for unknown episodes)")
    return 0


def cmd_review(args):
    from ..format.dataset import Dataset
    with Dataset(args.dataset) as ds:
        ds.catalog.review(args.episode, args.status, args.author, args.note)
    print(f"{args.episode}: {args.status}")
    return 0


def cmd_tasks(args):
    from ..format.spec import available_tasks, load_task
    names = [args.spec] if args.spec else available_tasks()
    for n in names:
        s = load_task(n)
        parts = [f"stages {' > '.join(s.stages)}", f"modalities {', '.join(s.modalities) or 'none'}"]
        if s.discrete:
            parts.append("actions " + ", ".join(f"{a.name}={a.key or '(none)'}" for a in s.actions))
        for what, v in (("action", s.action_vector), ("state", s.state)):
            if v is not None:
                parts.append(f"{what} vector {', '.join(v.names)}" + (f" ({v.mode})" if what == "action" else ""))
        parts.append(f"rules {', '.join(s.rules)} (default {s.default_rules})" if s.rules else "no rules")
        print(f"{s.name}: " + "; ".join(parts))
    return 0
