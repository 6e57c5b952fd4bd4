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
                   help="name saved with your label revisions (default $USER; editable in the page)")
    p.set_defaults(func=cmd_view)

    from collector.cli.parsing import subgroup
    g = subgroup(sub, "export", "export curated data: lerobot, mcap, rrd")
    p = g.add_parser("rrd", help="one episode as a Rerun recording (.rrd) with a blueprint")
    p.add_argument("episode", help="an episode .mcap file, or a dataset directory with --episode")
    p.add_argument("out", help=".rrd file to write")
    p.add_argument("--episode", dest="episode_id", help="episode id in the dataset (adds its catalog labels)")
    p.set_defaults(func=cmd_export_rrd)


def cmd_view(args):
    from .app import LOOPBACK, Viewer, ViewerConfig
    if args.host not in LOOPBACK:
        print(f"warning: serving on {args.host}: anyone who can reach this machine can read the dataset and "
              "change its labels (there is no login)", file=sys.stderr)
    if not 0 <= args.port < 65536:
        raise UserError(f"--port: {args.port} is not a port number")
    viewer = Viewer(args.dataset, ViewerConfig(host=args.host, port=args.port, annotator=args.annotator))
    print(f"msbot view: open {viewer.url}  (Ctrl+C to stop)", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


def cmd_export_rrd(args):
    from collector import Dataset, Episode
    from collector.format.analysis import read_analysis
    from collector.progress import progress

    from .rrd import export_rrd
    src, out = Path(args.episode), Path(args.out)
    if out.suffix != ".rrd":
        raise UserError(f"{out}: the output file must end in .rrd")
    analysis = None
    if src.is_dir():
        if not args.episode_id:
            raise UserError(f"{src}: a dataset needs --episode ID (or give the episode's .mcap file)")
        with Dataset(src) as ds:
            row = ds.catalog.episode(args.episode_id)
            path = ds.path_of(row)
            labels = {}
            for source in ds.catalog.sources(row.id):
                rev = ds.catalog.newest(row.id, source)
                labels[source] = rev.labels
            analysis = read_analysis(ds.root, row.id)
    else:
        if not src.exists():
            raise UserError(f"{src}: no such file")
        if args.episode_id:
            raise UserError("--episode needs a dataset directory, not an episode file")
        path = src
        with Episode(path) as ep:
            truth = ep.truth()
        labels = {"truth": [t["stage"] for t in truth]} if truth else {}
    with progress() as p:
        task = p.add_task(f"exporting {path.name}", total=None, status="")
        result = export_rrd(path, out, labels, analysis,
                            progress=lambda done, total: p.update(task, completed=done, total=total))
        p.update(task, completed=result["frames"], total=result["frames"])
    print(f"wrote {out}: {len(result['entities'])} entities ({', '.join(result['entities'])})")
    return 0
