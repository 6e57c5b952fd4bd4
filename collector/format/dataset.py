"""A dataset is a directory: episodes/*.mcap, catalog.sqlite and labels/human.jsonl.

Every other package reads and writes data through this module: it opens episodes, registers them, hands out the
catalog and selects curated subsets (accepted only, label-source preference, train/validation split).
"""
from __future__ import annotations

import hashlib
import json
import random
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import CatalogError, UserError
from .catalog import DEFAULT_PREFERENCE, Catalog, EpisodeRow, Revision
from .episode import PARTIAL, Episode

CATALOG = "catalog.sqlite"
HUMAN_LOG = "labels/human.jsonl"


def checksum(path: Path) -> str:
    with open(path, "rb") as f:
        return "sha256:" + hashlib.file_digest(f, "sha256").hexdigest()


class Dataset:
    def __init__(self, root: str | Path, create: bool = False):
        self.root = Path(root)
        if not self.root.is_dir():
            if not create:
                raise UserError(f"{self.root}: no such dataset directory")
            self.root.mkdir(parents=True)
        elif not create and not (self.root / CATALOG).exists() and not (self.root / "episodes").is_dir():
            raise UserError(f"{self.root}: not a dataset (no {CATALOG} and no episodes/)")
        self.episodes_dir.mkdir(exist_ok=True)
        self.catalog = Catalog(self.root / CATALOG, self.root / HUMAN_LOG)

    @property
    def episodes_dir(self) -> Path:
        return self.root / "episodes"

    def close(self):
        self.catalog.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- episodes
    def new_episode_path(self, task: str) -> tuple[str, Path]:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        for n in range(1, 10_000):
            eid = f"{task}-{stamp}-{n:03d}"
            path = self.episodes_dir / f"{eid}.mcap"
            if not path.exists() and not path.with_name(path.name + PARTIAL).exists():
                return eid, path
        raise CatalogError(f"{self.episodes_dir}: cannot find a free episode name")

    def unfinished(self) -> list[Path]:
        """Episode files whose writer never finished (crash, kill -9, power loss)."""
        return sorted(self.episodes_dir.glob(f"*.mcap{PARTIAL}"))

    def path_of(self, row: EpisodeRow) -> Path:
        return self.root / row.path

    def open(self, episode_id: str) -> Episode:
        return Episode(self.path_of(self.catalog.episode(episode_id)))

    def register(self, path: str | Path, with_truth: bool = True) -> EpisodeRow:
        """Add a finished episode file to the catalog (and its physics truth labels, when it has them)."""
        path = Path(path)
        with Episode(path) as ep:
            meta, spec = ep.meta, ep.spec
            n_steps = ep.streams["action"].count if "action" in ep.streams else 0
            row = {"id": meta.get("episode_id") or path.stem, "task": meta.get("task", spec.name),
                   "parameters": meta.get("parameters", {}), "duration_s": ep.duration_s, "n_steps": n_steps,
                   "num_stages": spec.num_stages, "path": str(path.resolve().relative_to(self.root.resolve())),
                   "checksum": checksum(path), "recorded_at": meta.get("created_at"),
                   "operator": meta.get("operator"), "robot": meta.get("robot"),
                   "recording_status": ep.recording.get("status", "unknown")}
            truth = [t["stage"] for t in ep.truth()] if with_truth else []
        new = self.catalog.register(row)
        if new and truth and len(truth) == n_steps:
            self.catalog.add_revision(row["id"], truth, "truth", "physics")
        return self.catalog.episode(row["id"])

    def rebuild(self, progress=None) -> dict:
        """Recreate the catalog from the episode files and labels/human.jsonl; the old catalog is kept as a backup."""
        self.catalog.close()
        old = self.root / CATALOG
        backup = None
        if old.exists():
            backup = old.with_name(f"{CATALOG}.bak-{time.strftime('%Y%m%d-%H%M%S')}")
            shutil.move(old, backup)
            for ext in ("-wal", "-shm"):
                side = old.with_name(CATALOG + ext)
                if side.exists():
                    shutil.move(side, backup.with_name(backup.name + ext))
        self.catalog = Catalog(old, self.root / HUMAN_LOG)
        files = sorted(self.episodes_dir.glob("*.mcap"))
        skipped = []
        for f in (progress(files) if progress else files):
            try:
                self.register(f)
            except UserError as e:
                skipped.append(str(e))
        human = 0
        log = self.root / HUMAN_LOG
        if log.exists():
            human = self.catalog.import_human(read_jsonl(log))
        return {"episodes": len(self.catalog.episodes()), "skipped": skipped, "human_revisions": human,
                "backup": str(backup) if backup else None}

    # -- curation, shared by every export and by trainset building
    def select(self, only_accepted: bool = False, prefer=DEFAULT_PREFERENCE, task: str | None = None,
               split: tuple[int, int] | None = None, seed: int = 0) -> list["Selected"]:
        rows = [e for e in self.catalog.episodes(task=task) if e.status != "rejected"]
        if only_accepted:
            rows = [e for e in rows if e.status == "accepted"]
        out = []
        for e in rows:
            rev = self.catalog.current(e.id, prefer)
            if rev is not None:
                out.append(Selected(e, rev, "train"))
        if split:
            out = assign_split(out, split, seed)
        return out


@dataclass
class Selected:
    episode: EpisodeRow
    revision: Revision
    split: str


def assign_split(items: list[Selected], split: tuple[int, int], seed: int = 0) -> list[Selected]:
    """Split per task-parameter setting in the given proportions (the paper: 20 train / 10 validation)."""
    n_train, n_val = split
    groups: dict[str, list[Selected]] = {}
    for s in items:
        groups.setdefault(json.dumps([s.episode.task, s.episode.parameters], sort_keys=True), []).append(s)
    rng = random.Random(seed)
    for group in groups.values():
        order = sorted(group, key=lambda s: s.episode.id)
        rng.shuffle(order)
        k = round(len(order) * n_train / (n_train + n_val))
        for i, s in enumerate(order):
            s.split = "train" if i < k else "val"
    return items


def parse_split(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.split("/"))
        if a < 0 or b < 0 or a + b == 0:
            raise ValueError
        return a, b
    except ValueError:
        raise UserError(f"--split {text!r}: expected TRAIN/VAL, e.g. 20/10") from None


def parse_labels(text: str) -> tuple[str, ...]:
    from .catalog import SOURCES
    out = tuple(s.strip() for s in text.split(",") if s.strip())
    for s in out:
        if s not in SOURCES:
            raise UserError(f"--labels: unknown source {s!r} (known: {', '.join(SOURCES)})")
    return out


def read_jsonl(path: Path) -> list[dict]:
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                # a torn last line from a crash mid-append; everything before it is intact
                if n != len(path.read_text().splitlines()):
                    raise UserError(f"{path}:{n}: not valid JSON") from None
    return out
