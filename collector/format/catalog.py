"""The dataset catalog: SQLite (WAL), append-only.

Tables: `episodes` (one row per registered MCAP file), `reviews` (accept/reject decisions; the newest is the
episode's status) and `revisions` (stage labels: per-step stage indices from a source, with author and parent).
Triggers refuse every UPDATE and DELETE, so no revision, review or registration is ever changed or lost; what looks
like an edit is a new row. Human revisions are also appended to labels/human.jsonl (fsynced) beside the catalog, so
that a lost catalog does not lose annotators' work: `msbot catalog rebuild` reads them back.
"""
from __future__ import annotations

import json
import os
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import CatalogError, StaleRevision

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
    info TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS revisions_by_episode ON revisions(episode_id, source, id);
CREATE INDEX IF NOT EXISTS reviews_by_episode ON reviews(episode_id, id);
"""
APPEND_ONLY = "".join(
    f"CREATE TRIGGER IF NOT EXISTS {t}_no_{op.lower()} BEFORE {op} ON {t} "
    f"BEGIN SELECT RAISE(ABORT, '{t} are append-only'); END;\n"
    for t in ("episodes", "reviews", "revisions") for op in ("UPDATE", "DELETE"))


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


class Catalog:
    def __init__(self, path: str | Path, human_log: str | Path | None = None):
        self.path = Path(path)
        self.human_log = Path(human_log) if human_log else None
        try:
            self.db = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            self.db.execute("PRAGMA foreign_keys=ON")
            self.db.executescript(SCHEMA + APPEND_ONLY)
        except sqlite3.DatabaseError as e:
            raise CatalogError(f"{self.path}: not a usable catalog ({e}); "
                               "'msbot catalog rebuild' recreates it from the episodes") from None

    def close(self):
        self.db.close()

    # -- episodes
    def register(self, row: dict) -> bool:
        """Add an episode; registering the same file again is a no-op, a different file under the same id an error."""
        have = self.db.execute("SELECT checksum FROM episodes WHERE id=?", (row["id"],)).fetchone()
        if have:
            if have[0] != row["checksum"]:
                raise CatalogError(f"episode {row['id']} is already registered with different content")
            return False
        self.db.execute(
            "INSERT INTO episodes(id, task, parameters, duration_s, n_steps, num_stages, path, checksum, recorded_at,"
            " operator, robot, recording_status, registered_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (row["id"], row["task"], json.dumps(row["parameters"], sort_keys=True), row["duration_s"],
             row["n_steps"], row["num_stages"], row["path"], row["checksum"], row.get("recorded_at"),
             row.get("operator"), row.get("robot"), row.get("recording_status"), now_iso()))
        return True

    def episodes(self, task: str | None = None, status: str | None = None) -> list[EpisodeRow]:
        rows = self.db.execute(
            "SELECT e.id, e.task, e.parameters, e.duration_s, e.n_steps, e.num_stages, e.path, e.checksum,"
            " e.recorded_at, e.operator, e.robot, e.recording_status,"
            " COALESCE(r.status, 'unreviewed'), COALESCE(r.note, '') FROM episodes e"
            " LEFT JOIN reviews r ON r.id = (SELECT MAX(id) FROM reviews WHERE episode_id = e.id)"
            " ORDER BY e.recorded_at, e.id").fetchall()
        out = [EpisodeRow(r[0], r[1], json.loads(r[2]), *r[3:12], status=r[12], note=r[13]) for r in rows]
        return [e for e in out if (task is None or e.task == task) and (status is None or e.status == status)]

    def episode(self, episode_id: str) -> EpisodeRow:
        for e in self.episodes():
            if e.id == episode_id:
                return e
        raise CatalogError(f"{self.path}: no episode {episode_id!r}")

    # -- reviews
    def review(self, episode_id: str, status: str, author: str, note: str = ""):
        if status not in STATUSES:
            raise CatalogError(f"review status must be one of {', '.join(STATUSES)}, not {status!r}")
        self.episode(episode_id)
        self.db.execute("INSERT INTO reviews(episode_id, status, note, author, created_at) VALUES (?,?,?,?,?)",
                        (episode_id, status, note, author, now_iso()))

    def reviews(self, episode_id: str) -> list[dict]:
        rows = self.db.execute("SELECT status, note, author, created_at FROM reviews WHERE episode_id=? ORDER BY id",
                               (episode_id,)).fetchall()
        return [dict(zip(("status", "note", "author", "created_at"), r)) for r in rows]

    # -- label revisions
    def add_revision(self, episode_id: str, labels, source: str, author: str, parent_id: int | None = None,
                     info: dict | None = None, expect_newest: bool | int | None = False,
                     created_at: str | None = None) -> Revision:
        """Append a revision. `expect_newest` is the episode's newest revision id the edit was based on (True: the
        parent); if another revision was saved since, refuse with StaleRevision, so that two annotators cannot
        silently overwrite each other. The parent is the revision edited, which need not be the newest (a human
        may correct the rule labels while a newer change-point revision exists)."""
        if source not in SOURCES:
            raise CatalogError(f"label source must be one of {', '.join(SOURCES)}, not {source!r}")
        ep = self.episode(episode_id)
        labels = [int(x) for x in labels]
        if len(labels) != ep.n_steps:
            raise CatalogError(f"episode {episode_id}: {len(labels)} labels for {ep.n_steps} steps")
        if labels and (min(labels) < 0 or max(labels) >= ep.num_stages):
            raise CatalogError(f"episode {episode_id}: stage labels must lie in 0..{ep.num_stages - 1}")
        created_at = created_at or now_iso()
        self.db.execute("BEGIN IMMEDIATE")
        try:
            if expect_newest is not False:
                seen = parent_id if expect_newest is True else expect_newest
                newest = self.db.execute("SELECT MAX(id) FROM revisions WHERE episode_id=?", (episode_id,)).fetchone()[0]
                if newest != seen:
                    raise StaleRevision(f"episode {episode_id}: revision {newest} was saved after these edits "
                                        f"started (from revision {seen}); reload and apply them again")
            cur = self.db.execute(
                "INSERT INTO revisions(episode_id, source, labels, author, created_at, parent_id, info)"
                " VALUES (?,?,?,?,?,?,?)",
                (episode_id, source, json.dumps(labels), author, created_at, parent_id,
                 json.dumps(info or {}, sort_keys=True)))
            self.db.execute("COMMIT")
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        rev = Revision(cur.lastrowid, episode_id, source, labels, author, created_at, parent_id, info or {})
        if source == "human" and self.human_log is not None:
            self._log_human(rev)
        return rev

    def _log_human(self, rev: Revision):
        self.human_log.parent.mkdir(parents=True, exist_ok=True)
        line = json.dumps(_revision_json(rev), sort_keys=True) + "\n"
        with open(self.human_log, "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def revisions(self, episode_id: str | None = None, source: str | None = None) -> list[Revision]:
        q, args = "SELECT id, episode_id, source, labels, author, created_at, parent_id, info FROM revisions", []
        where = []
        if episode_id is not None:
            where.append("episode_id=?")
            args.append(episode_id)
        if source is not None:
            where.append("source=?")
            args.append(source)
        if where:
            q += " WHERE " + " AND ".join(where)
        return [Revision(r[0], r[1], r[2], json.loads(r[3]), r[4], r[5], r[6], json.loads(r[7]))
                for r in self.db.execute(q + " ORDER BY id", args)]

    def newest(self, episode_id: str, source: str) -> Revision | None:
        revs = self.revisions(episode_id, source)
        return revs[-1] if revs else None

    def current(self, episode_id: str, prefer=DEFAULT_PREFERENCE) -> Revision | None:
        """The newest revision of the most preferred source present."""
        for source in prefer:
            rev = self.newest(episode_id, source)
            if rev is not None:
                return rev
        return None

    def sources(self, episode_id: str) -> list[str]:
        return [r[0] for r in self.db.execute(
            "SELECT DISTINCT source FROM revisions WHERE episode_id=? ORDER BY source", (episode_id,))]

    # -- human work as JSON
    def export_human(self) -> list[dict]:
        return [_revision_json(r) for r in self.revisions(source="human")]

    def import_human(self, items: list[dict]) -> int:
        """Re-add human revisions (from export_human or labels/human.jsonl); ones already present are skipped."""
        have = {(r.episode_id, r.created_at, tuple(r.labels), r.author) for r in self.revisions(source="human")}
        known = {e.id for e in self.episodes()}
        added = 0
        for i, item in enumerate(items):
            try:
                key = (item["episode"], item["created_at"], tuple(item["labels"]), item["author"])
            except (KeyError, TypeError):
                raise CatalogError(f"human revision #{i}: needs episode, labels, author, created_at") from None
            if key in have or item["episode"] not in known:
                continue
            log, self.human_log = self.human_log, None   # the log already holds what we import
            try:
                self.add_revision(item["episode"], item["labels"], "human", item["author"],
                                  info={**item.get("info", {}), "imported": True}, created_at=item["created_at"])
            finally:
                self.human_log = log
            have.add(key)
            added += 1
        return added


def _revision_json(r: Revision) -> dict:
    return {"episode": r.episode_id, "labels": r.labels, "author": r.author, "created_at": r.created_at,
            "revision": r.id, "parent": r.parent_id, "info": r.info}
