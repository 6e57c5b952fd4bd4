"""What every importer shares: each source episode becomes one episode file, written whole or not at all, and an
import that was stopped continues where it stopped when the same command runs again.

An importer names each episode after its source (the same name on every run), so a run finds what is done:
  - an episode the catalog holds is skipped (after checking it was imported with the same task spec);
  - an episode file that was finished but not registered (killed between the rename and the catalog write) is
    registered;
  - a file a dead import left half-written is written again from the start. Episodes are written in the dataset's
    `.importing/` folder and moved into episodes/ when finished, so nothing there ever looks like a recording to
    recover.
An episode's imported stage labels travel inside its file (the "msbot.labels" metadata record) and are registered
with it in one catalog write, so a kill leaves both or neither, and `msbot catalog rebuild` restores them too.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import UserError
from ..format.dataset import Dataset
from ..format.episode import PARTIAL, Episode, EpisodeWriter, _fsync_dir, being_written, episode_meta
from ..format.spec import TaskSpec
from ..progress import progress

LABELS_RECORD = "msbot.labels"
STAGING = ".importing"


@dataclass
class ImportReport:
    """What one import run did."""
    source: str
    spec: TaskSpec
    episodes: int = 0                 # imported by this run
    skipped: int = 0                  # already in the dataset from an earlier run
    frames: int = 0                   # messages written
    labelled: int = 0                 # episodes that came with stage labels
    seconds: float = 0.0              # recorded time imported
    wall_s: float = 0.0
    lacking: dict[str, list[str]] = field(default_factory=dict)   # episode -> streams it lacks (--skip-missing-*)
    notes: list[str] = field(default_factory=list)                # one line each, said after the import

    def summary(self, dataset) -> str:
        done = f"imported {self.episodes} episodes" + (f" ({self.skipped} already there)" if self.skipped else "")
        rate = f", {self.seconds / self.wall_s:.0f}x real time" if self.wall_s > 0 and self.seconds else ""
        return (f"{done} of task {self.spec.name} into {dataset}: {self.seconds:.1f} s recorded, "
                f"{self.labelled} with stage labels{rate}")


def labels_record(labels, source: str, author: str, stages, info: dict | None = None) -> dict:
    """The "msbot.labels" metadata of an episode that brings its own stage labels (a revision on registration)."""
    return {"labels": json.dumps([int(x) for x in labels]), "source": source, "author": author,
            "stages": json.dumps(list(stages)), "info": json.dumps(info or {}, sort_keys=True)}


def spec_digest(spec: TaskSpec) -> str:
    return hashlib.sha256(spec.source.encode()).hexdigest()[:16]


class ImportRun:
    """One import into a dataset: `episode()` writes an episode and registers it; `done()` says whether an earlier
    run finished it. Shows a bar for the episodes and one for the current episode's messages."""

    def __init__(self, dataset: str | Path, spec: TaskSpec, source: str, total: int, operator: str, robot: str):
        root = Path(dataset)
        if root.exists() and not os.access(root, os.W_OK):
            raise UserError(f"{root}: the dataset is read-only here; nothing was imported")
        if not root.exists() and not os.access(root.parent if root.parent.exists() else Path("."), os.W_OK):
            raise UserError(f"{root.parent}: cannot create the dataset here (read-only); nothing was imported")
        self.ds = Dataset(root, create=True)
        if not os.access(self.ds.episodes_dir, os.W_OK) or self.ds.catalog.read_only:
            self.ds.close()
            raise UserError(f"{root}: the dataset is read-only here; nothing was imported")
        self.spec, self.operator, self.robot = spec, operator, robot
        self.report = ImportReport(source, spec)
        self._known = {r.id for r in self.ds.catalog.episodes()}
        self._bar = progress()
        self._total = total
        self._start = time.monotonic()

    def __enter__(self):
        self._bar.__enter__()
        self._episodes = self._bar.add_task(f"importing {Path(self.report.source).name}", total=self._total,
                                            status="")
        self._messages = self._bar.add_task("  episode", total=None, status="")
        return self

    def __exit__(self, *exc):
        self._bar.__exit__(*exc)
        self.report.wall_s = time.monotonic() - self._start
        try:
            (self.ds.root / STAGING).rmdir()   # only when empty: a killed episode's file stays to be redone
        except OSError:
            pass
        self.ds.close()

    def path(self, episode_id: str) -> Path:
        return self.ds.episodes_dir / f"{episode_id}.mcap"

    def done(self, episode_id: str, source: str | Path | None = None) -> bool:
        """Whether an earlier run imported this episode (registering a file it finished but did not register). An
        episode of that name imported from another `source` (two datasets of one folder name) or with another spec
        is one line: never skipped as if it were done."""
        path = self.path(episode_id)
        if episode_id not in self._known and not path.exists():
            return False
        if not path.exists():
            raise UserError(f"{self.ds.root}: episode {episode_id} is in the catalog but its file {path} is gone")
        with Episode(path) as ep:
            same = spec_digest(ep.spec) == spec_digest(self.spec) or ep.spec.source == self.spec.source
            origin = ep.meta.get("imported_from")
        if not same:
            raise UserError(f"{path}: already imported with another task spec; import into a new dataset to use "
                            f"{self.spec.path}")
        if source is not None and origin and Path(origin).resolve() != Path(source).resolve():
            raise UserError(f"{path}: episode {episode_id} was imported from {origin}, not {source}; import this "
                            "one into another dataset")
        if episode_id not in self._known:
            self.ds.register(path)
            self._known.add(episode_id)
        self.report.skipped += 1
        self.advance(episode_id)
        return True

    def advance(self, status: str = ""):
        self._bar.update(self._episodes, advance=1, status=status)

    def tick(self, n: int = 1):
        """n more messages of the current episode written."""
        self._bar.update(self._messages, advance=n)

    @contextmanager
    def episode(self, episode_id: str, parameters: dict, sensors: dict, expected: int | None = None,
                labels: dict | None = None, **meta):
        """Write one episode: yields its EpisodeWriter; on leaving, the file is finished, renamed and registered
        with its labels (a `labels_record`) in one catalog write. An exception leaves no file and no row."""
        path = self.path(episode_id)
        staged = self.ds.root / STAGING / path.name
        partial = staged.with_name(staged.name + PARTIAL)
        if partial.exists() and being_written(partial):
            raise UserError(f"{partial}: another import is writing this episode right now")
        self._bar.reset(self._messages, total=expected, status=episode_id)
        if "imported_from" in meta:   # absolute: a rerun from another folder is still the same source
            meta["imported_from"] = str(Path(meta["imported_from"]).resolve())
        writer = EpisodeWriter(staged, episode_meta(self.spec, parameters, episode_id, self.operator, self.robot,
                                                    sensors, **meta))
        try:
            yield writer
            if labels is not None:
                writer.add_metadata(LABELS_RECORD, labels)
            writer.close({"status": "imported", "steps": writer.counts.get("action", 0)})
        except BaseException:
            writer.discard()
            raise
        os.replace(staged, path)
        _fsync_dir(path.parent)
        self.ds.register(path)
        self._known.add(episode_id)
        r = self.report
        r.episodes += 1
        r.frames += sum(writer.counts.values())
        r.labelled += labels is not None
        if writer.start_ns is not None:
            r.seconds += (writer.end_ns - writer.start_ns) / 1e9
        self.advance(episode_id)
