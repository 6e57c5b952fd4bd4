"""Export curated episodes as MCAP copies that carry their current stage labels, so Foxglove and Rerun show them.

Each copy holds every source record unchanged (schemas, channels, messages with their log and publish times,
metadata, attachments) plus:
  /stage          one JSON message (schema "msbot.Stage") per control step, at the step's action time:
                  {"step", "stage" (index), "name", "source", "revision"}; a /stage channel already in the source
                  (an earlier export) is replaced, never duplicated
  msbot.labels    a metadata record: the revision exported (id, source, author, created, parent), the labels,
                  the stage names, the split, the label preference, when it was exported and the revision's
                  info; registering the file (here, or `msbot catalog rebuild` on a copy) adds it as a revision
Labels and names are the task's current stages in the dataset (its stage vocabulary: stage_vocabulary.py), which the
copies' catalog gets too; a copy registered elsewhere stores its labels under a vocabulary version with those names.
The output is a dataset in its own right: episodes/<id>.mcap and a fresh catalog in which each episode is
registered, carries the exported revision as its newest revision of that source, and keeps its review status.
Everything is written to OUT.tmp and renamed to OUT at the end, so OUT is complete or absent.
"""
from __future__ import annotations

import heapq
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from ..errors import UserError
from ..format.catalog import DEFAULT_PREFERENCE
from ..format.dataset import Dataset, Selected
from ..format.episode import JSON_SCHEMAS, Episode, _fsync_dir
from ..version import __version__

STAGE_TOPIC = "/stage"


@dataclass
class McapExportConfig:
    only_accepted: bool = False
    prefer: tuple[str, ...] = DEFAULT_PREFERENCE
    split: tuple[int, int] | None = (20, 10)
    task: str | None = None
    seed: int = 0


@dataclass
class McapExportResult:
    out: Path
    episodes: int
    stage_messages: int


def prepare_output(out: str | Path) -> tuple[Path, Path]:
    """(final, temporary) directories of an export. Never overwrites: OUT must not exist."""
    out = Path(out)
    if out.exists():
        raise UserError(f"{out}: already exists; choose a new output directory")
    if not out.parent.is_dir():
        raise UserError(f"{out.parent}: no such directory")
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():           # left by an export that was killed; it only ever holds export output
        shutil.rmtree(tmp)
    tmp.mkdir()
    return out, tmp


def finish_output(tmp: Path, out: Path):
    os.replace(tmp, out)
    _fsync_dir(out.parent)


def select(ds: Dataset, cfg) -> list[Selected]:
    chosen = ds.select(only_accepted=cfg.only_accepted, prefer=cfg.prefer, task=cfg.task, split=cfg.split,
                       seed=cfg.seed)
    if not chosen:
        raise UserError(f"{ds.root}: no episodes to export (none {'accepted ' if cfg.only_accepted else ''}"
                        f"with labels from {','.join(cfg.prefer)})")
    return chosen


def export_mcap(ds: Dataset, out: str | Path, cfg: McapExportConfig = McapExportConfig()) -> McapExportResult:
    from ..progress import progress
    chosen = select(ds, cfg)
    out, tmp = prepare_output(out)
    n_stage = 0
    try:
        target = Dataset(tmp, create=True)
        try:
            for task in sorted({s.episode.task for s in chosen}):   # the copies' labels are in these stages
                target.catalog.copy_stage_chain(ds.catalog.stage_chain(task))
            with progress() as bar:
                task = bar.add_task("exporting mcap", total=len(chosen), status="")
                for s in chosen:
                    path = target.episodes_dir / f"{s.episode.id}.mcap"
                    n_stage += copy_with_stages(ds.path_of(s.episode), path, s, cfg.prefer, str(ds.root))
                    target.register(path)   # with the revision its msbot.labels record carries
                    if s.episode.status != "unreviewed":
                        target.catalog.review(s.episode.id, s.episode.status, "export", s.episode.note)
                    bar.update(task, advance=1, status=s.episode.id)
        finally:
            target.close()
        finish_output(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return McapExportResult(out, len(chosen), n_stage)


def stage_messages(src: Path, s: Selected) -> tuple[list[tuple[int, dict]], tuple[str, ...]]:
    """(log time, /stage message) per control step, at the step's action time; and the stage names."""
    with Episode(src) as ep:
        actions = ep.read("action")
        stages = s.stage_names(ep.spec)   # the task's current stages in the dataset
    labels = s.labels
    if len(labels) != len(actions):
        raise UserError(f"{src}: revision {s.revision.id} has {len(labels)} labels for {len(actions)} steps")
    return [(a.t_ns, {"step": k, "stage": int(st), "name": stages[st], "source": s.revision.source,
                      "revision": s.revision.id}) for k, (a, st) in enumerate(zip(actions, labels))], stages


def copy_with_stages(src: Path, dst: Path, s: Selected, prefer=DEFAULT_PREFERENCE, origin: str = "") -> int:
    """Copy one episode file with the selected revision written in as /stage. Returns the /stage messages written."""
    stages, stage_names = stage_messages(src, s)
    tmp = dst.with_name(dst.name + ".partial")
    with open(src, "rb") as f, open(tmp, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile=reader.get_header().profile, library=f"msbot {__version__} (export mcap)")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for sid, schema in sorted(summary.schemas.items()):
            schema_ids[sid] = w.register_schema(schema.name, schema.encoding, schema.data)
        for cid, ch in sorted(summary.channels.items()):
            if ch.topic != STAGE_TOPIC:
                channel_ids[cid] = w.register_channel(ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0),
                                                      dict(ch.metadata))
        name, schema = JSON_SCHEMAS["stage"]
        stage_cid = w.register_channel(STAGE_TOPIC, "json", w.register_schema(
            name, "jsonschema", json.dumps(schema).encode()), {"msbot.kind": "json"})

        def source():
            for _, channel, m in reader.iter_messages(log_time_order=True):
                if channel.id in channel_ids:
                    yield m.log_time, 0, (channel_ids[channel.id], m)

        def labelled():
            for k, (t, msg) in enumerate(stages):
                yield t, 1, (k, msg)   # after the source messages of the same time (the action comes first)

        last_flush = None
        for t, is_stage, (a, b) in heapq.merge(source(), labelled(), key=lambda x: (x[0], x[1])):
            if is_stage:
                w.add_message(stage_cid, t, json.dumps(b, separators=(",", ":")).encode(), t, a)
            else:
                w.add_message(a, b.log_time, b.data, b.publish_time, b.sequence)
            if last_flush is None:
                last_flush = t
            elif t - last_flush >= 1_000_000_000:   # end a chunk about once a second, as the recorder does
                w.flush()
                last_flush = t
        for m in reader.iter_metadata():
            if m.name != "msbot.labels":   # an earlier export's or import's labels: replaced below
                w.add_metadata(m.name, dict(m.metadata))
        r = s.revision
        w.add_metadata("msbot.labels", {
            "revision": str(r.id), "source": r.source, "author": r.author, "created_at": r.created_at,
            "parent": json.dumps(r.parent_id), "labels": json.dumps(s.labels),
            "stages": json.dumps(list(stage_names)),
            "split": s.split, "preference": ",".join(prefer),
            "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "info": json.dumps({**r.info, "exported_from": origin, "source_revision": r.id, "split": s.split},
                               sort_keys=True)})
        for att in reader.iter_attachments():
            w.add_attachment(att.log_time, att.create_time, att.name, att.media_type, att.data)
        w.finish()
        g.flush()
        os.fsync(g.fileno())
    os.replace(tmp, dst)
    return len(stages)
