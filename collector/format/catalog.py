"""The dataset catalog: SQLite (WAL), append-only, an index of the journal.

Tables: `episodes` (one row per registered MCAP file), `reviews` (accept/reject decisions; the newest is the
episode's status), `revisions` (stage labels: per-step stage indices from a source, with author and parent, and the
version of the task's stage vocabulary they were written under), `vocabularies` (each task's stage names, versioned:
see stage_vocabulary.py),
`assignments` (which annotator's queue holds an episode, in rounds: the newest round of an episode counts),
`quality` (an episode file's quality flags, computed once; a newer row supersedes) and `journal_applied` (which
journal lines the tables hold). Triggers refuse every UPDATE and DELETE, so no revision,
review or registration is ever changed or lost; what looks like an edit is a new row.

Every write goes through the journal (journal.py) first: under the journal's lock and SQLite's write lock, the
catalog applies any lines a dead writer left, checks the write, appends and fsyncs its lines, then commits the same
rows. So the journal holds every acknowledged write in commit order, and a lost or damaged catalog is rebuilt from
it with ids, parents and reviews intact (Dataset.rebuild). A dataset the user may not write opens read-only.
"""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import threading
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CatalogError, StaleRevision
from .journal import Journal, JournalError
from .stage_vocabulary import OPS, StageVocabulary, check_mapping, check_names, readable_from, stage_map

SOURCES = ("rule", "llm", "human", "truth", "changepoint")
DEFAULT_PREFERENCE = ("human", "llm", "rule", "changepoint", "truth")
STATUSES = ("unreviewed", "accepted", "rejected")

SCHEMA = """
CREATE TABLE IF NOT EXISTS episodes (
    id TEXT PRIMARY KEY,
    task TEXT NOT NULL,
    parameters TEXT NOT NULL,
    duration_s REAL NOT NULL,
    n_steps INTEGER NOT NULL,
    num_stages INTEGER NOT NULL,
    path TEXT NOT NULL,
    checksum TEXT NOT NULL,
    recorded_at TEXT,
    operator TEXT,
    robot TEXT,
    recording_status TEXT,
    registered_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS reviews (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    episode_id TEXT NOT NULL REFERENCES episodes(id),
    status TEXT NOT NULL CHECK (status IN ('unreviewed', 'accepted', 'rejected')),
    note TEXT NOT NULL DEFAULT '',
    author TEXT NOT NULL,
    created_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS revisions (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    episode_id TEXT NOT NULL REFERENCES episodes(id),
    source TEXT NOT NULL CHECK (source IN ('rule', 'llm', 'human', 'truth', 'changepoint')),
    labels TEXT NOT NULL,
    author TEXT NOT NULL,
    created_at TEXT NOT NULL,
    parent_id INTEGER REFERENCES revisions(id),
    info TEXT NOT NULL DEFAULT '{}',
    vocabulary INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS vocabularies (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    task TEXT NOT NULL,
    version INTEGER NOT NULL,
    stages TEXT NOT NULL,
    mapping TEXT,
    change TEXT NOT NULL,
    author TEXT NOT NULL,
    created_at TEXT NOT NULL,
    info TEXT NOT NULL DEFAULT '{}',
    UNIQUE (task, version)
);
CREATE TABLE IF NOT EXISTS assignments (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    round INTEGER NOT NULL,
    episode_id TEXT NOT NULL REFERENCES episodes(id),
    annotator TEXT NOT NULL,
    created_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS quality (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    episode_id TEXT NOT NULL REFERENCES episodes(id),
    flags TEXT NOT NULL,
    created_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS journal_applied (
    seq INTEGER PRIMARY KEY,
    start INTEGER NOT NULL,
    end INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS revisions_by_episode ON revisions(episode_id, source, id);
CREATE INDEX IF NOT EXISTS reviews_by_episode ON reviews(episode_id, id);
CREATE INDEX IF NOT EXISTS assignments_by_round ON assignments(round, annotator);
CREATE INDEX IF NOT EXISTS quality_by_episode ON quality(episode_id, id);
"""
APPEND_ONLY = "".join(
    f"CREATE TRIGGER IF NOT EXISTS {t}_no_{op.lower()} BEFORE {op} ON {t} "
    f"BEGIN SELECT RAISE(ABORT, '{t} are append-only'); END;\n"
    for t in ("episodes", "reviews", "revisions", "assignments", "quality", "journal_applied", "vocabularies")
    for op in ("UPDATE", "DELETE"))


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + f".{int(time.time() * 1000) % 1000:03d}Z"


@dataclass(frozen=True)
class Revision:
    id: int
    episode_id: str
    source: str
    labels: list[int]
    author: str
    created_at: str
    parent_id: int | None
    info: dict
    vocabulary: int = 0   # the version of the task's stage vocabulary the labels were written under


@dataclass(frozen=True)
class EpisodeRow:
    id: str
    task: str
    parameters: dict
    duration_s: float
    n_steps: int
    num_stages: int
    path: str
    checksum: str
    recorded_at: str | None
    operator: str | None
    robot: str | None
    recording_status: str | None
    status: str = "unreviewed"
    note: str = ""


REVISION_COLUMNS = "id, episode_id, source, labels, author, created_at, parent_id, info"
EPISODE_COLUMNS = ("id", "task", "parameters", "duration_s", "n_steps", "num_stages", "path", "checksum",
                   "recorded_at", "operator", "robot", "recording_status", "registered_at")


class Catalog:
    """The catalog of one dataset. `journal` is the dataset's journal; without one (a scratch build) writes go only
    to SQLite. Thread-safe: one connection, writes serialised by a lock."""

    def __init__(self, path: str | Path, journal: Journal | None = None):
        self.path = Path(path)
        self.journal = journal
        self._lock = threading.RLock()
        self._pending: list[dict] | None = None   # the entries of the batch being written
        self.read_only = not _writable(self.path)
        self._ino = _inode(self.path)
        try:
            if self.read_only:
                self.db = _open_read_only(self.path)
            else:
                self.db = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
                self.db.execute("PRAGMA journal_mode=WAL")
                self.db.execute("PRAGMA synchronous=FULL")
                self.db.executescript(SCHEMA + APPEND_ONLY)
                self._migrate()
            self.db.execute("PRAGMA foreign_keys=ON")
            self.db.execute("SELECT COUNT(*) FROM episodes").fetchone()
            self._columns()
        except sqlite3.DatabaseError as e:
            raise CatalogError(f"{self.path}: not a usable catalog ({e}); "
                               "'msbot catalog rebuild' recreates it from the journal and the episodes") from None
        if self.journal is not None and not self.read_only and self._behind_journal():
            with self._writing():
                pass   # applies what a dead writer left in the journal, or starts the journal of an old dataset

    def _migrate(self):
        """A catalog made before stage vocabularies: its revisions gain the version column (all were written under
        version 0, the spec's stages)."""
        if "vocabulary" not in {r[1] for r in self.db.execute("PRAGMA table_info(revisions)")}:
            self.db.execute("ALTER TABLE revisions ADD COLUMN vocabulary INTEGER NOT NULL DEFAULT 0")

    def _columns(self):
        """What this catalog holds (one opened read-only may predate stage vocabularies)."""
        have = {r[1] for r in self.db.execute("PRAGMA table_info(revisions)")}
        self._rev_cols = REVISION_COLUMNS + (", vocabulary" if "vocabulary" in have else ", 0")
        self._has_vocabularies = self.db.execute(
            "SELECT COUNT(*) FROM sqlite_master WHERE type='table' AND name='vocabularies'").fetchone()[0] > 0

    def _behind_journal(self) -> bool:
        """Whether opening needs the write lock: the journal has bytes past the last line the catalog holds (a dead
        writer's lines, a torn tail, a lost catalog), or an old dataset has no journal yet. Most opens read only."""
        last = self.db.execute("SELECT end FROM journal_applied ORDER BY seq DESC LIMIT 1").fetchone()
        if last is None:
            return self.journal.size() > 0 or self.db.execute("SELECT COUNT(*) FROM episodes").fetchone()[0] > 0
        return self.journal.size() != last[0]

    def close(self):
        self.db.close()

    # -- the write path
    @contextmanager
    def batch(self):
        """Group writes into one commit: one journal append and one fsync for all of them (labelling runs)."""
        with self._writing():
            yield self

    @contextmanager
    def _writing(self):
        """Hold the journal's lock and SQLite's write lock and catch up with the journal; the writes inside insert
        their rows at once (later writes of the batch see them) and queue their journal entries; on leaving, the
        entries are appended and fsynced (the commit point), then SQLite commits. Re-entrant: nested writes join
        the outer batch. A failure before the commit takes back both."""
        if self.read_only:
            raise CatalogError(f"{self.path.parent}: the dataset is read-only here; nothing was saved")
        with self._lock:
            if self._pending is not None:
                yield
                return
            try:
                with self._locked_batch():
                    yield
            except OSError as e:   # the journal or the catalog cannot be written (permissions, a full disk)
                where = e.filename or (self.journal.path if self.journal is not None else self.path)
                raise CatalogError(f"{where}: cannot write ({e.strerror or e}); nothing was saved") from None
            except sqlite3.DatabaseError as e:   # locked past the timeout, or the file damaged underneath
                raise CatalogError(f"{self.path}: cannot write ({e}); nothing was saved; 'msbot catalog rebuild' "
                                   "remakes the catalog from the journal if it is damaged") from None

    @contextmanager
    def _locked_batch(self):
        with self.journal.locked() if self.journal is not None else nullcontext():
            self._reopen_if_replaced()
            self.db.execute("BEGIN IMMEDIATE")
            self._pending, size, appended = [], None, False
            try:
                if self.journal is not None:
                    self._catch_up()
                    size = self.journal.size()
                yield
                entries = self._pending
                with _deferred_interrupts():   # the commit point: Ctrl-C waits until both files agree
                    if entries and self.journal is not None:
                        spans = self.journal.append(entries)
                        appended = True
                        for e, (start, end) in zip(entries, spans):
                            self._mark(e, start, end)
                    self.db.execute("COMMIT")
            except BaseException:
                with _deferred_interrupts():
                    self.db.execute("ROLLBACK")
                    if appended:   # our lines are in the journal but not committed: take them back
                        self.journal.truncate(size)
                raise
            finally:
                self._pending = None

    def _write(self, entry: dict) -> dict:
        """One write of the current batch: its rows now, its journal line when the batch commits."""
        seq = self.db.execute("SELECT COALESCE(MAX(seq), 0) FROM journal_applied").fetchone()[0]
        entry["seq"] = seq + 1 + len(self._pending)
        self._apply(entry)
        self._pending.append(entry)
        return entry

    def _next_id(self, table: str) -> int:
        return self.db.execute(f"SELECT COALESCE(MAX(id), 0) + 1 FROM {table}").fetchone()[0]

    def _catch_up(self):
        """Apply the journal's lines that the catalog does not hold yet (a writer died after its append); cut off a
        torn last line (a writer died during its append: never acknowledged); start the journal of a catalog
        made before journals existed."""
        last = self.db.execute("SELECT seq, start, end FROM journal_applied ORDER BY seq DESC LIMIT 1").fetchone()
        if last is None and self.journal.size() == 0:
            if self.db.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]:
                self._start_journal_from_tables()
            return
        offset = 0
        if last is not None:
            seq, start, end = last
            lines, _ = self.journal.read(start)
            if not lines or lines[0].entry.get("seq") != seq or lines[0].end != end:
                raise CatalogError(f"{self.journal.path} does not match {self.path} (the catalog holds line {seq}, "
                                   "which the journal lacks); 'msbot catalog rebuild' makes the catalog from the "
                                   "journal")
            offset = end
        elif self.db.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]:
            raise CatalogError(f"{self.path} holds episodes that {self.journal.path} does not name; "
                               "'msbot catalog rebuild' makes the catalog from the journal and the episode files")
        lines, torn = self.journal.read(offset)
        for line in lines:
            self._apply(line.entry)
            self._mark(line.entry, line.start, line.end)
        if torn is not None:
            self.journal.truncate(torn)

    def _start_journal_from_tables(self):
        """A dataset from before journals: its rows become the journal's first lines, in their order."""
        entries = [{"op": "register", "episode": dict(zip(EPISODE_COLUMNS, r))} for r in self.db.execute(
            f"SELECT {', '.join(EPISODE_COLUMNS)} FROM episodes ORDER BY registered_at, id")]
        for e in entries:
            e["episode"]["parameters"] = json.loads(e["episode"]["parameters"])
        later = [(r.created_at, 0, r.id, _revision_entry(r)) for r in self.revisions()]
        later += [(r[5], 1, r[0], {"op": "review", "id": r[0], "episode": r[1], "status": r[2], "note": r[3],
                                   "author": r[4], "created_at": r[5]})
                  for r in self.db.execute("SELECT id, episode_id, status, note, author, created_at FROM reviews")]
        entries += [e for *_, e in sorted(later, key=lambda x: x[:3])]
        for k, e in enumerate(entries, 1):
            e["seq"] = k
        for e, (start, end) in zip(entries, self.journal.append(entries)):
            self._mark(e, start, end)

    def _apply(self, e: dict):
        """Insert one journal entry's rows (in the open transaction)."""
        op = e["op"]
        if op == "register":
            r = e["episode"]
            self.db.execute(
                f"INSERT INTO episodes({', '.join(EPISODE_COLUMNS)}) VALUES ({', '.join('?' * len(EPISODE_COLUMNS))})",
                tuple(json.dumps(r["parameters"], sort_keys=True) if c == "parameters" else r.get(c)
                      for c in EPISODE_COLUMNS))
        elif op == "revision":
            self.db.execute(
                "INSERT INTO revisions(id, episode_id, source, labels, author, created_at, parent_id, info, vocabulary)"
                " VALUES (?,?,?,?,?,?,?,?,?)",
                (e["id"], e["episode"], e["source"], json.dumps(e["labels"]), e["author"], e["created_at"],
                 e.get("parent"), json.dumps(e.get("info") or {}, sort_keys=True), e.get("vocabulary", 0)))
        elif op == "vocabulary":
            rows = ([{"version": 0, "stages": e["base"], "mapping": None, "change": "spec", "author": ""}]
                    if e.get("base") is not None else []) + [e]   # version 0: the spec's stages, stored with the first
            self.db.executemany(
                "INSERT INTO vocabularies(task, version, stages, mapping, change, author, created_at, info)"
                " VALUES (?,?,?,?,?,?,?,?)",
                [(e["task"], r["version"], json.dumps(r["stages"]),
                  None if r["mapping"] is None else json.dumps(r["mapping"]), r["change"], r["author"],
                  e["created_at"], json.dumps(r.get("info") or {}, sort_keys=True)) for r in rows])
        elif op == "review":
            self.db.execute("INSERT INTO reviews(id, episode_id, status, note, author, created_at)"
                            " VALUES (?,?,?,?,?,?)",
                            (e["id"], e["episode"], e["status"], e.get("note", ""), e["author"], e["created_at"]))
        elif op == "assign":
            self.db.executemany("INSERT INTO assignments(round, episode_id, annotator, created_at) VALUES (?,?,?,?)",
                                [(e["round"], eid, who, e["created_at"]) for eid, who in e["pairs"]])
        elif op == "quality":
            self.db.executemany("INSERT INTO quality(episode_id, flags, created_at) VALUES (?,?,?)",
                                [(eid, json.dumps(flags, sort_keys=True), e["created_at"])
                                 for eid, flags in e["flags"].items()])
        else:
            raise JournalError(f"journal line {e.get('seq')}: unknown operation {op!r}")

    def _mark(self, e: dict, start: int, end: int):
        """Record that the tables hold journal line e (at bytes start..end)."""
        self.db.execute("INSERT INTO journal_applied(seq, start, end) VALUES (?,?,?)", (e["seq"], start, end))

    def _reopen_if_replaced(self):
        """A rebuild in another process swapped catalog.sqlite: reconnect to the new file."""
        ino = _inode(self.path)
        if ino != self._ino:
            self.db.close()
            self.db = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
            self.db.executescript("PRAGMA journal_mode=WAL; PRAGMA synchronous=FULL; PRAGMA foreign_keys=ON;"
                                  + SCHEMA + APPEND_ONLY)
            self._migrate()
            self._columns()
        self._ino = ino

    # -- episodes
    def register(self, row: dict) -> bool:
        """Add an episode; registering the same file again is a no-op, a different file under the same id an error."""
        with self._writing():
            have = self.db.execute("SELECT checksum FROM episodes WHERE id=?", (row["id"],)).fetchone()
            if have:
                if have[0] != row["checksum"]:
                    raise CatalogError(f"episode {row['id']} is already registered with different content")
                return False
            base = self.stage_vocabulary(row["task"], 0)
            if base is not None and row["num_stages"] != base.size:
                raise CatalogError(f"{row['path']}: its spec has {row['num_stages']} stages; task {row['task']}'s "
                                   f"stages in this dataset start from {base.size} ({', '.join(base.stages)}); "
                                   "give it another task name")
            self._write({"op": "register", "episode": {**{c: row.get(c) for c in EPISODE_COLUMNS},
                                                        "registered_at": now_iso()}})
        return True

    def episodes(self, task: str | None = None, status: str | None = None) -> list[EpisodeRow]:
        return self._episodes(task=task, status=status)

    def _episodes(self, task=None, status=None, episode_id=None) -> list[EpisodeRow]:
        where, args = [], []
        for col, v in (("e.task", task), ("e.id", episode_id)):
            if v is not None:
                where.append(f"{col}=?")
                args.append(v)
        with self._lock:
            rows = self.db.execute(
                "SELECT e.id, e.task, e.parameters, e.duration_s, e.n_steps, e.num_stages, e.path, e.checksum,"
                " e.recorded_at, e.operator, e.robot, e.recording_status,"
                " COALESCE(r.status, 'unreviewed'), COALESCE(r.note, '') FROM episodes e"
                " LEFT JOIN reviews r ON r.id = (SELECT MAX(id) FROM reviews WHERE episode_id = e.id)"
                + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY e.recorded_at, e.id", args).fetchall()
        out = [EpisodeRow(r[0], r[1], json.loads(r[2]), *r[3:12], status=r[12], note=r[13]) for r in rows]
        return [e for e in out if status is None or e.status == status]

    def episode(self, episode_id: str) -> EpisodeRow:
        rows = self._episodes(episode_id=episode_id)
        if not rows:
            raise CatalogError(f"{self.path}: no episode {episode_id!r}")
        return rows[0]

    # -- reviews
    def review(self, episode_id: str, status: str, author: str, note: str = ""):
        if status not in STATUSES:
            raise CatalogError(f"review status must be one of {', '.join(STATUSES)}, not {status!r}")
        with self._writing():
            self.episode(episode_id)
            self._write({"op": "review", "id": self._next_id("reviews"), "episode": episode_id, "status": status,
                         "note": note, "author": author, "created_at": now_iso()})

    def reviews(self, episode_id: str) -> list[dict]:
        with self._lock:
            rows = self.db.execute("SELECT status, note, author, created_at FROM reviews WHERE episode_id=?"
                                   " ORDER BY id", (episode_id,)).fetchall()
        return [dict(zip(("status", "note", "author", "created_at"), r)) for r in rows]

    # -- label revisions
    def add_revision(self, episode_id: str, labels, source: str, author: str, parent_id: int | None = None,
                     info: dict | None = None, expect_newest: bool | int | None = False,
                     created_at: str | None = None, vocabulary: int = 0) -> Revision:
        """Append a revision. `expect_newest` is the newest revision id the edit was based on (True: the parent):
        if a human revision was saved after it, refuse with StaleRevision, so that two annotators cannot silently
        overwrite each other. Machine labels saved meanwhile (a labelling run) do not make a human's edit stale.
        The parent is the revision edited, which need not be the newest. `vocabulary`: the version of the task's
        stage vocabulary the labels are in (0: the stages of the spec in the episode file)."""
        if source not in SOURCES:
            raise CatalogError(f"label source must be one of {', '.join(SOURCES)}, not {source!r}")
        labels = [int(x) for x in labels]
        with self._writing():
            ep = self.episode(episode_id)
            if len(labels) != ep.n_steps:
                raise CatalogError(f"episode {episode_id}: {len(labels)} labels for {ep.n_steps} steps")
            size = ep.num_stages
            if vocabulary:
                v = self.stage_vocabulary(ep.task, vocabulary)
                if v is None:
                    raise CatalogError(f"episode {episode_id}: task {ep.task} has no stage vocabulary version "
                                       f"{vocabulary}")
                size = v.size
            if labels and (min(labels) < 0 or max(labels) >= size):
                raise CatalogError(f"episode {episode_id}: stage labels must lie in 0..{size - 1}")
            if expect_newest is not False:
                seen = parent_id if expect_newest is True else expect_newest
                newer = self.db.execute("SELECT MAX(id) FROM revisions WHERE episode_id=? AND source='human'"
                                        " AND id > ?", (episode_id, seen or 0)).fetchone()[0]
                if newer is not None:
                    raise StaleRevision(f"episode {episode_id}: revision {newer} was saved after these edits "
                                        f"started (from revision {seen}); reload and apply them again")
            entry = {"op": "revision", "id": self._next_id("revisions"), "episode": episode_id, "source": source,
                     "labels": labels, "author": author, "created_at": created_at or now_iso(),
                     "parent": parent_id, "info": info or {}}
            if vocabulary:
                entry["vocabulary"] = vocabulary   # absent: version 0, as every line before vocabularies
            e = self._write(entry)
        return Revision(e["id"], episode_id, source, labels, author, e["created_at"], parent_id, info or {},
                        vocabulary)

    def _revisions(self, where: str, args, tail: str = " ORDER BY id") -> list[Revision]:
        with self._lock:
            rows = self.db.execute(f"SELECT {self._rev_cols} FROM revisions" + (f" WHERE {where}" if where else "")
                                   + tail, args).fetchall()
        return [Revision(r[0], r[1], r[2], json.loads(r[3]), r[4], r[5], r[6], json.loads(r[7]), r[8])
                for r in rows]

    def revisions(self, episode_id: str | None = None, source: str | None = None) -> list[Revision]:
        where, args = [], []
        if episode_id is not None:
            where.append("episode_id=?")
            args.append(episode_id)
        if source is not None:
            where.append("source=?")
            args.append(source)
        return self._revisions(" AND ".join(where), args)

    def newest(self, episode_id: str, source: str, min_vocabulary: int = 0) -> Revision | None:
        """The newest revision of a source (of those written under vocabulary version `min_vocabulary` or later)."""
        if min_vocabulary and self._rev_cols.endswith(", 0"):
            return None   # an old catalog, read-only: every revision is of version 0
        rows = self._revisions("episode_id=? AND source=?" + (" AND vocabulary >= ?" if min_vocabulary else ""),
                               (episode_id, source, *([min_vocabulary] if min_vocabulary else [])),
                               " ORDER BY id DESC LIMIT 1")
        return rows[0] if rows else None

    def newest_revision_ids(self) -> list[tuple[str, str, int]]:
        """(episode id, source, id of its newest revision) for every episode and source, in one query."""
        with self._lock:
            return self.db.execute("SELECT episode_id, source, MAX(id) FROM revisions GROUP BY episode_id, source"
                                   ).fetchall()

    def labels_of(self, revision_ids) -> list[tuple[int, str, str, int]]:
        """(revision id, episode id, labels as stored JSON, vocabulary version) of the given revisions: the caller
        parses only what it has not cached."""
        ids = list(revision_ids)
        vocab = self._rev_cols.rsplit(", ", 1)[1]
        with self._lock:
            return self.db.execute(f"SELECT id, episode_id, labels, {vocab} FROM revisions WHERE id IN "
                                   f"({','.join('?' * len(ids))})", ids).fetchall()

    def current(self, episode_id: str, prefer=DEFAULT_PREFERENCE) -> Revision | None:
        """The newest revision of the most preferred source present that reads in the task's current stages (one
        written under stages that a proposal replaced is kept, but is no current label: see stage_vocabulary.py)."""
        lo = readable_from(self.stage_chain(self._task_of(episode_id)))
        for source in prefer:
            rev = self.newest(episode_id, source, lo)
            if rev is not None:
                return rev
        return None

    def _task_of(self, episode_id: str) -> str:
        with self._lock:
            row = self.db.execute("SELECT task FROM episodes WHERE id=?", (episode_id,)).fetchone()
        if row is None:
            raise CatalogError(f"{self.path}: no episode {episode_id!r}")
        return row[0]

    # -- stage vocabularies (stage_vocabulary.py)
    def stage_chain(self, task: str) -> dict[int, StageVocabulary]:
        """Every stored version of the task's stage vocabulary by number ({} when its stages never changed: all
        its labels are of version 0, the spec's)."""
        if not self._has_vocabularies:
            return {}
        with self._lock:
            rows = self.db.execute("SELECT version, stages, mapping, change, author, created_at, info"
                                   " FROM vocabularies WHERE task=? ORDER BY version", (task,)).fetchall()
        return {r[0]: StageVocabulary(task, r[0], tuple(json.loads(r[1])),
                                 None if r[2] is None else tuple(json.loads(r[2])), r[3], r[4], r[5], json.loads(r[6]))
                for r in rows}

    def stage_vocabulary(self, task: str, version: int | None = None) -> StageVocabulary | None:
        """A version of the task's stage vocabulary (default: the newest); None where it is not stored (version 0
        of a task whose stages never changed: the spec's, which the episode files hold)."""
        chain = self.stage_chain(task)
        return chain.get(max(chain, default=0) if version is None else version)

    def stage_vocabulary_tasks(self) -> list[str]:
        if not self._has_vocabularies:
            return []
        with self._lock:
            return [r[0] for r in self.db.execute("SELECT DISTINCT task FROM vocabularies ORDER BY task")]

    def copy_stage_chain(self, chain: dict[int, StageVocabulary]):
        """Another dataset's versions of a task's vocabulary, as they are (an export's copies carry labels in
        them), into a catalog that has none of that task's yet."""
        with self._writing():
            for v in sorted(k for k in chain if k > 0):
                c = chain[v]
                self.add_stage_vocabulary(c.task, c.stages, c.mapping, c.change, c.author,
                                    base=chain[0].stages if v == 1 else None, expect_version=v - 1, info=c.info)

    def revision_counts(self, task: str) -> dict[int, int]:
        """The task's label revisions by the vocabulary version they were written under."""
        vocab = "r." + self._rev_cols.rsplit(", ", 1)[1] if not self._rev_cols.endswith(", 0") else "0"
        with self._lock:
            return dict(self.db.execute(f"SELECT {vocab}, COUNT(*) FROM revisions r JOIN episodes e ON e.id ="
                                        f" r.episode_id WHERE e.task=? GROUP BY 1", (task,)).fetchall())

    def labels_in(self, rev: Revision, version: int | None = None, chain: dict | None = None) -> list[int] | None:
        """The revision's labels in a version of its task's vocabulary (default: the newest), or None where no
        chain of maps keeps their meaning (see vocabulary.stage_map)."""
        chain = self.stage_chain(self._task_of(rev.episode_id)) if chain is None else chain
        version = max(chain, default=0) if version is None else version
        if rev.vocabulary == version:
            return list(rev.labels)
        m = stage_map(chain, rev.vocabulary, version)
        return None if m is None else m[np.asarray(rev.labels, np.int64)].tolist()

    def add_stage_vocabulary(self, task: str, stages, mapping, change: str, author: str, base=None,
                       expect_version: int | None = None, info: dict | None = None) -> StageVocabulary:
        """Append the next version of a task's stage vocabulary: its stage names and the map from the version
        before (None: new stages, no map). The task's first change also stores version 0 as `base` (the stages
        of the spec its episodes hold). `expect_version`: the version the change was made from; if another was
        stored since, refuse (two people renaming at once never undo each other)."""
        if change not in OPS[1:]:
            raise CatalogError(f"vocabulary change must be one of {', '.join(OPS[1:])}, not {change!r}")
        stages = check_names(stages, f"task {task}: stages")
        with self._writing():
            sizes = [r[0] for r in self.db.execute("SELECT DISTINCT num_stages FROM episodes WHERE task=?", (task,))]
            chain = self.stage_chain(task)
            if not sizes and base is None and not chain:
                raise CatalogError(f"{self.path}: no episode of task {task!r}")
            now = max(chain, default=0)
            if expect_version is not None and expect_version != now:
                raise StaleRevision(f"task {task}: its stages changed meanwhile (now version {now}: "
                                    f"{', '.join(chain[now].stages)}); reload and try again")
            if 0 not in chain:
                if base is None:
                    raise CatalogError(f"task {task}: the first change of its stages needs the spec's stages")
                base = check_names(base, f"task {task}: the spec's stages")
                if sizes and sizes != [len(base)]:
                    raise CatalogError(f"task {task}: its episodes' specs have {' or '.join(map(str, sorted(sizes)))}"
                                       f" stages, not one set of {len(base)}; give the episodes of another spec "
                                       "another task name")
                before = len(base)
            else:
                base, before = None, chain[now].size
            if mapping is not None:
                mapping = check_mapping(mapping, before, len(stages), f"task {task}: map")
            entry = {"op": "vocabulary", "task": task, "version": now + 1, "stages": list(stages),
                     "mapping": None if mapping is None else list(mapping), "change": change, "author": author,
                     "created_at": now_iso(), "info": info or {}}
            if base is not None:
                entry["base"] = list(base)
            self._write(entry)
        return StageVocabulary(task, now + 1, stages, mapping, change, author, entry["created_at"], info or {})

    def sources(self, episode_id: str) -> list[str]:
        with self._lock:
            return [r[0] for r in self.db.execute(
                "SELECT DISTINCT source FROM revisions WHERE episode_id=? ORDER BY source", (episode_id,))]

    def sources_by_episode(self, episode_ids) -> dict[str, list[str]]:
        """The label sources of the given episodes, in one query (a page of a large dataset's episode table)."""
        ids = list(episode_ids)
        out: dict[str, list[str]] = {}
        marks = ",".join("?" * len(ids))
        with self._lock:
            for eid, source in self.db.execute(f"SELECT DISTINCT episode_id, source FROM revisions"
                                               f" WHERE episode_id IN ({marks}) ORDER BY episode_id, source", ids):
                out.setdefault(eid, []).append(source)
        return out

    # -- annotators' queues
    def assign(self, pairs: list[tuple[str, str]]) -> int:
        """Start a new round of assignments: (episode id, annotator) pairs; an episode may go to several
        annotators (overlap, for agreement). Episodes of the round replace their earlier queues; others keep theirs.
        Returns the round's number."""
        with self._writing():
            known = {e.id for e in self.episodes()}
            for eid, who in pairs:
                if eid not in known:
                    raise CatalogError(f"{self.path}: no episode {eid!r}")
                if not who.strip():
                    raise CatalogError("an assignment needs an annotator's name")
            rnd = self.db.execute("SELECT COALESCE(MAX(round), 0) + 1 FROM assignments").fetchone()[0]
            self._write({"op": "assign", "round": rnd, "pairs": [list(p) for p in pairs], "created_at": now_iso()})
        return rnd

    def assignments(self) -> dict[str, list[str]]:
        """Episode id -> its annotators, from the newest round that names the episode."""
        with self._lock:
            rows = self.db.execute(
                "SELECT episode_id, annotator FROM assignments a WHERE round ="
                " (SELECT MAX(round) FROM assignments b WHERE b.episode_id = a.episode_id) ORDER BY id").fetchall()
        out: dict[str, list[str]] = {}
        for eid, who in rows:
            out.setdefault(eid, []).append(who)
        return out

    def human_authors(self) -> dict[str, set[str]]:
        """Episode id -> the annotators who saved a human revision or a review of it (their done work)."""
        out: dict[str, set[str]] = {}
        with self._lock:
            for eid, who in self.db.execute("SELECT episode_id, author FROM revisions WHERE source='human'"
                                            " UNION SELECT episode_id, author FROM reviews"):
                out.setdefault(eid, set()).add(who)
        return out

    # -- quality flags
    def set_quality(self, flags: dict[str, dict]):
        """Store episodes' quality flags (episode id -> flags), one journal line for all of them."""
        if not flags:
            return
        with self._writing():
            self._write({"op": "quality", "flags": flags, "created_at": now_iso()})

    def quality(self) -> dict[str, dict]:
        """Episode id -> its newest stored quality flags."""
        with self._lock:
            rows = self.db.execute("SELECT episode_id, flags FROM quality q WHERE id ="
                                   " (SELECT MAX(id) FROM quality p WHERE p.episode_id = q.episode_id)").fetchall()
        return {eid: json.loads(f) for eid, f in rows}

    # -- human work as JSON
    def export_human(self) -> list[dict]:
        """Every human revision as JSON; one written under a changed stage vocabulary names its version and
        stages."""
        names = {}
        out = []
        for r in self.revisions(source="human"):
            if r.vocabulary and (r.episode_id, r.vocabulary) not in names:
                v = self.stage_vocabulary(self._task_of(r.episode_id), r.vocabulary)
                names[(r.episode_id, r.vocabulary)] = v.stages if v else ()
            out.append(_revision_json(r, names.get((r.episode_id, r.vocabulary))))
        return out

    def _imported_version(self, item: dict, i: int) -> int:
        """The vocabulary version of an imported human revision: the one it names, if this dataset has it with the
        same stages (a revision is never read in other stages than it was written in)."""
        version = item.get("vocabulary") or 0
        if not version:
            return 0
        v = self.stage_vocabulary(self._task_of(item["episode"]), version)
        if v is None or list(v.stages) != list(item.get("stages") or []):
            raise CatalogError(f"human revision #{i}: written under stages {', '.join(item.get('stages') or [])} "
                               f"(vocabulary version {version}), which this dataset's task does not have as that "
                               "version; nothing was imported")
        return version

    def import_human(self, items: list[dict]) -> int:
        """Re-add human revisions (from export_human, or an old dataset's labels/human.jsonl); ones already present
        are skipped. Journaled like every write, in one commit."""
        have = {(r.episode_id, r.created_at, tuple(r.labels), r.author) for r in self.revisions(source="human")}
        known = {e.id for e in self.episodes()}
        added = 0
        with self._writing():
            for i, item in enumerate(items):
                try:
                    key = (item["episode"], item["created_at"], tuple(item["labels"]), item["author"])
                except (KeyError, TypeError):
                    raise CatalogError(f"human revision #{i}: needs episode, labels, author, created_at") from None
                if key in have or item["episode"] not in known:
                    continue
                self.add_revision(item["episode"], item["labels"], "human", item["author"],
                                  info={**item.get("info", {}), "imported": True}, created_at=item["created_at"],
                                  vocabulary=self._imported_version(item, i))
                have.add(key)
                added += 1
        return added


def _revision_json(r: Revision, stages=None) -> dict:
    out = {"episode": r.episode_id, "labels": r.labels, "author": r.author, "created_at": r.created_at,
           "revision": r.id, "parent": r.parent_id, "info": r.info}
    if r.vocabulary:
        out.update(vocabulary=r.vocabulary, stages=list(stages or ()))
    return out


def _revision_entry(r: Revision) -> dict:
    out = {"op": "revision", "id": r.id, "episode": r.episode_id, "source": r.source, "labels": r.labels,
           "author": r.author, "created_at": r.created_at, "parent": r.parent_id, "info": r.info}
    if r.vocabulary:
        out["vocabulary"] = r.vocabulary
    return out


@contextmanager
def _deferred_interrupts():
    """SIGINT and SIGTERM wait until the block is done (then raise as they would have): a journal append and its
    commit, or a rollback, is never cut in half by Ctrl-C. Only the main thread receives signals."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    old = {sig: signal.signal(sig, lambda n, f: got.append(n)) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        for sig in got[:1]:
            signal.raise_signal(sig)


def _inode(path: Path) -> int | None:
    try:
        return os.stat(path).st_ino
    except FileNotFoundError:
        return None


def _writable(path: Path) -> bool:
    """Whether this process may write the catalog (and beside it: SQLite's WAL and shared-memory files)."""
    if path.exists():
        return os.access(path, os.W_OK) and os.access(path.parent, os.W_OK)
    return os.access(path.parent, os.W_OK)


def _open_read_only(path: Path) -> sqlite3.Connection:
    """A catalog this process may not write: read it as it is. In a read-only directory SQLite cannot make the
    WAL's shared-memory file, so the file is opened as immutable (nobody can be writing it from here)."""
    if not path.exists():
        raise sqlite3.DatabaseError("no catalog, and the dataset is read-only")
    uri = path.resolve().as_uri()
    try:
        db = sqlite3.connect(f"{uri}?mode=ro", uri=True, timeout=30, isolation_level=None, check_same_thread=False)
        db.execute("SELECT COUNT(*) FROM episodes").fetchone()
        return db
    except sqlite3.OperationalError:
        return sqlite3.connect(f"{uri}?mode=ro&immutable=1", uri=True, isolation_level=None, check_same_thread=False)
