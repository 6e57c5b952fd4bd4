"""The `msbot` subcommands of the viewer package: `msbot view` and `msbot export rrd`."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from collector.errors import UserError


def register(sub):
    """Add this package's subcommands to the msbot parser."""
    p = sub.add_parser("view", help="browse episodes, scrub their streams and correct stage labels in the browser")
    p.add_argument("dataset", help="dataset directory")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to serve on (default loopback; another host exposes the labels to the network)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if taken)")
    p.add_argument("--annotator", default=os.environ.get("USER", ""),
                   help="the name the page offers when it asks who is annotating (default $USER; on loopback "
                        "each browser tab answers for itself)")
    p.add_argument("--annotators", help="beyond loopback: comma-separated names, each given a URL with a token of "
                                        "their own; saves carry the name of the token's annotator")
    p.set_defaults(func=cmd_view)

    from collector.cli.parsing import subgroup
    g = subgroup(sub, "export", "export curated data: lerobot, mcap, rrd")
    p = g.add_parser("rrd", help="one episode as a Rerun recording (.rrd) with a blueprint")
    p.add_argument("episode", help="an episode .mcap file, or a dataset directory with --episode")
    p.add_argument("out", help=".rrd file to write")
    p.add_argument("--episode", dest="episode_id", help="episode id in the dataset (adds its catalog labels)")
    p.set_defaults(func=cmd_export_rrd)


def cmd_view(args):
    from .app import Viewer, ViewerConfig
    if not 0 <= args.port < 65536:
        raise UserError(f"--port: {args.port} is not a port number")
    names = tuple(n.strip() for n in (args.annotators or "").split(",") if n.strip())
    viewer = Viewer(args.dataset, ViewerConfig(host=args.host, port=args.port, annotator=args.annotator,
                                               annotators=names))
    try:
        if viewer.guard.loopback:
            print(f"msbot view: open {viewer.url}  (Ctrl+C to stop)", flush=True)
        else:
            print(f"msbot view: serving on {args.host}: only a browser holding an annotator's token gets in; "
                  "send each annotator their own URL", file=sys.stderr)
            _hand_out(viewer.urls, viewer.port)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


def _hand_out(urls: dict[str, str], port: int):
    """The annotators' URLs carry their tokens: to the terminal of whoever started the viewer, or, when output
    goes elsewhere (a log, a service), to a file only this user can read."""
    lines = [f"  {who}: {url}" for who, url in urls.items()]
    if sys.stdout.isatty():
        print("msbot view: open, one URL per annotator (Ctrl+C to stop):\n" + "\n".join(lines), flush=True)
        return
    home = Path(os.environ.get("XDG_RUNTIME_DIR") or Path.home() / ".cache" / "msbot")
    home.mkdir(parents=True, exist_ok=True)
    path = home / f"viewer-{port}.urls"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"msbot view: serving on port {port}; the annotators' URLs (with their tokens) are in {path}, readable "
          "by you only (Ctrl+C to stop)", flush=True)


def cmd_export_rrd(args):
    from collector import Dataset, Episode
    from collector.format.analysis import read_analysis
    from collector.progress import progress

    from .rrd import export_rrd
    src, out = Path(args.episode), Path(args.out)
    if out.suffix != ".rrd":
        raise UserError(f"{out}: the output file must end in .rrd")
    analysis, stages = None, None
    if src.is_dir():
        if not args.episode_id:
            raise UserError(f"{src}: a dataset needs --episode ID (or give the episode's .mcap file)")
        with Dataset(src) as ds:
            row = ds.catalog.episode(args.episode_id)
            path = ds.path_of(row)
            labels = {}
            for source in ds.catalog.sources(row.id):   # each source's newest revision in the current stages
                rev = ds.catalog.current(row.id, (source,))
                if rev is not None:
                    labels[source] = ds.catalog.labels_in(rev)
            if ds.catalog.stage_chain(row.task):
                stages = ds.stage_vocabulary(row.task).stages
            analysis = read_analysis(ds.root, row.id)
    else:
        if not src.exists():
            raise UserError(f"{src}: no such file")
        if args.episode_id:
            raise UserError("--episode needs a dataset directory, not an episode file")
        path = src
        with Episode(path) as ep:
            truth = ep.truth()
            exported = ep.stage_labels()   # an `msbot export mcap` copy carries its labels on /stage
        labels = {"truth": [t["stage"] for t in truth]} if truth else {}
        labels.update(exported)
    with progress() as p:
        task = p.add_task(f"exporting {path.name}", total=None, status="")
        result = export_rrd(path, out, labels, analysis,
                            progress=lambda done, total: p.update(task, completed=done, total=total), stages=stages)
        p.update(task, completed=result["frames"], total=result["frames"])
    print(f"wrote {out}: {len(result['entities'])} entities ({', '.join(result['entities'])})")
    return 0
