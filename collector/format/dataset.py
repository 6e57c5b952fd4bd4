"""A dataset is a directory: episodes/*.mcap, journal.jsonl (every catalog write, the durable record) and
catalog.sqlite (its index).

Every other package reads and writes data through this module: it opens episodes, registers them, hands out the
catalog, names each task's stages (its stage vocabulary: the spec's, or as renamed, merged or proposed since; see
stage_vocabulary.py) and selects curated subsets (accepted only, label-source preference, train/validation split) with
their labels in the current stages.
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import CatalogError, EpisodeError, UserError
from .catalog import DEFAULT_PREFERENCE, Catalog, EpisodeRow, Revision
from .episode import PARTIAL, Episode
from .journal import JOURNAL, Journal
from .stage_vocabulary import StageVocabulary, merged, renamed, restaged
from .steps import ControlSteps, load_steps, read_steps, refresh_steps, steps_file, sweep, write_file

CATALOG = "catalog.sqlite"
LEGACY_HUMAN_LOG = "labels/human.jsonl"   # before the journal: human revisions only
BACKUPS = "catalog-backups"


def checksum(path: Path) -> str:
    with open(path, "rb") as f:
        return "sha256:" + hashlib.file_digest(f, "sha256").hexdigest()


class Dataset:
    def __init__(self, root: str | Path, create: bool = False, open_catalog: bool = True):
        self.root = Path(root)
        if not self.root.is_dir():
            if not create:
                raise UserError(f"{self.root}: no such dataset directory")
            self.root.mkdir(parents=True)
        elif not create and not any((self.root / n).exists() for n in (CATALOG, JOURNAL, "episodes")):
            raise UserError(f"{self.root}: not a dataset (no {CATALOG}, no {JOURNAL} and no episodes/)")
        if not self.episodes_dir.is_dir() and os.access(self.root, os.W_OK):
            self.episodes_dir.mkdir()
        self.journal = Journal(self.root / JOURNAL)
        self._spec_stages: dict[str, tuple[str, ...]] = {}   # task -> the stages of the spec in its files
        # A missing catalog is made anew from the journal as it opens (the journal is the record).
        self.catalog = Catalog(self.root / CATALOG, self.journal) if open_catalog else None

    @property
    def episodes_dir(self) -> Path:
        return self.root / "episodes"

    def close(self):
        if self.catalog is not None:
            self.catalog.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- episodes
    def new_episode_path(self, task: str) -> tuple[str, Path]:
        """A free episode name, reserved: its partial file is created exclusively, so two recorders writing to one
        dataset in the same second never get the same name (the writer then opens the empty file it reserved)."""
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        self.episodes_dir.mkdir(parents=True, exist_ok=True)
        for n in range(1, 10_000):
            eid = f"{task}-{stamp}-{n:03d}"
            path = self.episodes_dir / f"{eid}.mcap"
            if path.exists():
                continue
            try:
                open(path.with_name(path.name + PARTIAL), "xb").close()
            except FileExistsError:
                continue
            return eid, path
        raise CatalogError(f"{self.episodes_dir}: cannot find a free episode name")

    def unfinished(self) -> list[Path]:
        """Episode files whose writer never finished (crash, kill -9, power loss); not those a live recorder, in
        this process or another, is writing."""
        from .episode import being_written
        return sorted(p for p in self.episodes_dir.glob(f"*.mcap{PARTIAL}") if not being_written(p))

    def path_of(self, row: EpisodeRow) -> Path:
        return self.root / row.path

    def open(self, episode_id: str) -> Episode:
        return Episode(self.path_of(self.catalog.episode(episode_id)))

    def control_steps(self, row: EpisodeRow) -> ControlSteps:
        """What labelling reads of an episode, without its media (collector.format.steps): from its steps file,
        made again from the episode file where that is missing or stale."""
        return load_steps(self.path_of(row), steps_file(self.root, row.path))

    def ensure_steps(self, progress=None) -> int:
        """Make every episode's steps file that is missing or stale; returns how many were made. An episode file
        that is gone or unreadable is left to whoever reads it."""
        sweep(self.root)
        rows = self.catalog.episodes()
        made = 0
        for row in progress(rows, "steps files") if progress and rows else rows:
            try:
                made += refresh_steps(self.path_of(row), steps_file(self.root, row.path))
            except UserError:
                pass
        return made

    def register(self, path: str | Path, with_truth: bool = True, episode_id: str | None = None) -> EpisodeRow:
        """Add a finished episode file to the catalog with the labels it carries (its physics truth, and the
        "msbot.labels" record an import or an MCAP export wrote), all in one catalog write, and write its steps
        file. `episode_id`: the id to register it under instead of the one it records (a hard link of an episode
        file kept as an episode of its own)."""
        path = Path(path)
        with Episode(path) as ep:
            meta, spec = ep.meta, ep.spec
            n_steps = ep.streams["action"].count if "action" in ep.streams else 0
            row = {"id": episode_id or meta.get("episode_id") or path.stem, "task": meta.get("task", spec.name),
                   "parameters": meta.get("parameters", {}), "duration_s": ep.duration_s, "n_steps": n_steps,
                   "num_stages": spec.num_stages, "path": str(path.resolve().relative_to(self.root.resolve())),
                   "checksum": checksum(path), "recorded_at": meta.get("created_at"),
                   "operator": meta.get("operator"), "robot": meta.get("robot"),
                   "recording_status": ep.recording.get("status", "unknown")}
            try:   # the truth and the steps in one pass over the chunks
                steps, got = read_steps(ep, also=("truth",) if with_truth else ())
                truth = [s.message["stage"] for s in got.get("truth", ())]
            except EpisodeError:   # damaged data: registered as before, the steps are left to their reader
                steps, truth = None, [t["stage"] for t in ep.truth()] if with_truth else []
            carried = carried_labels(ep)
        sidecar = steps_file(self.root, row["path"])
        if steps is not None and sidecar is not None:
            write_file(sidecar, steps)
        with self.catalog.batch():
            new = self.catalog.register(row)
            if new and truth and len(truth) == n_steps:
                self.catalog.add_revision(row["id"], truth, "truth", "physics")
            if new and carried is not None and len(carried["labels"]) == n_steps:
                named = carried["stages"]
                version = 0 if named is None or named == spec.stages else \
                    self._version_named(row["task"], named, spec.stages, row["path"])
                self.catalog.add_revision(row["id"], carried["labels"], carried["source"], carried["author"],
                                          info=carried["info"], vocabulary=version)
        return self.catalog.episode(row["id"])

    def rebuild(self, progress=None) -> dict:
        """Make the catalog anew from the journal, then register the episode files the journal does not name.

        The journal is checked whole first: a damaged line stops the rebuild, naming it, before anything changes
        (a torn last line, an append that never finished, is left out and reported). The new catalog is built
        beside the live one and swapped in with one rename; the old one is kept under catalog-backups/ with a name
        no other rebuild uses. Killed at any point, the live catalog is the old one or the new one, never a part."""
        if not os.access(self.root, os.W_OK) or (self.root / CATALOG).exists() and \
                not os.access(self.root / CATALOG, os.W_OK):
            raise UserError(f"{self.root}: the dataset is read-only here; nothing was changed")
        with self.journal.locked():
            lines, torn = self.journal.read_all()
            if self.catalog is not None:
                self.catalog.close()
                self.catalog = None
            live = self.root / CATALOG
            for old in self.root.glob(f".{CATALOG}.rebuild-*"):
                old.unlink()   # a rebuild that was killed
            tmp = self.root / f".{CATALOG}.rebuild-{os.getpid()}"
            new = Catalog(tmp, self.journal)   # the lock is held: it catches up from nothing, replaying every line
            report = {"journal_lines": len(lines), "torn_tail": torn is not None, "skipped": []}
            self.catalog = new
            known = {r.path for r in new.episodes()}
            files = [f for f in sorted(self.episodes_dir.glob("*.mcap"))
                     if str(f.resolve().relative_to(self.root.resolve())) not in known]
            with new.batch():
                for f in (progress(files, "registering") if progress and files else files):
                    try:
                        self.register(f)
                    except UserError as e:
                        report["skipped"].append(str(e))
                legacy = self.root / LEGACY_HUMAN_LOG
                report["legacy_human_revisions"] = new.import_human(read_jsonl(legacy)) \
                    if not lines and legacy.exists() else 0
            new.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            new.close()
            report["backup"] = self._set_aside(live)
            os.replace(tmp, live)
            for ext in ("-wal", "-shm"):
                Path(f"{tmp}{ext}").unlink(missing_ok=True)
            self.catalog = Catalog(live, self.journal)
        cat = self.catalog
        revs = cat.revisions()
        report.update(
            episodes=len(cat.episodes()), reviews=cat.db.execute("SELECT COUNT(*) FROM reviews").fetchone()[0],
            revisions={s: sum(r.source == s for r in revs) for s in sorted({r.source for r in revs})},
            parents=sum(r.parent_id is not None for r in revs),
            vocabularies={t: max(cat.stage_chain(t)) for t in cat.stage_vocabulary_tasks()},
            missing=[r.id for r in cat.episodes() if not self.path_of(r).exists()])
        report["human_revisions"] = report["revisions"].get("human", 0)
        report["steps_made"] = self.ensure_steps(progress)
        return report

    def _set_aside(self, live: Path) -> str | None:
        """Keep the live catalog (and its WAL) under catalog-backups/ by hard links, under a fresh name; then take
        its WAL files away, so that they cannot be applied to the catalog that replaces it."""
        if not live.exists():
            return None
        (self.root / BACKUPS).mkdir(exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        for k in range(1000):
            backup = self.root / BACKUPS / f"catalog-{stamp}-{os.getpid()}-{k}.sqlite"
            try:
                os.link(live, backup)   # fails if the name exists: no backup is ever overwritten
                break
            except FileExistsError:
                continue
        for ext in ("-wal", "-shm"):
            side = Path(f"{live}{ext}")
            if side.exists():
                if ext == "-wal":
                    os.link(side, Path(f"{backup}{ext}"))
                side.unlink()
        return str(backup)

    # -- stage vocabularies (stage_vocabulary.py)
    def tasks(self) -> list[str]:
        return sorted({e.task for e in self.catalog.episodes()})

    def stage_vocabulary(self, task: str, version: int | None = None) -> StageVocabulary:
        """A version of the task's stage names (default: the current one). Version 0 is the spec's: stored with the
        task's first change, read from an episode file before that."""
        v = self.catalog.stage_vocabulary(task, version)
        if v is not None:
            return v
        if version not in (None, 0):
            raise UserError(f"task {task}: no stage vocabulary version {version}")
        return StageVocabulary(task, 0, self.spec_stages(task))

    def spec_stages(self, task: str) -> tuple[str, ...]:
        """The stages of the spec in the task's episode files (its first readable one)."""
        if task not in self._spec_stages:
            rows = self.catalog.episodes(task=task)
            if not rows:
                raise UserError(f"{self.root}: no episode of task {task!r} "
                                f"(tasks: {', '.join(self.tasks()) or 'none'})")
            for row in rows:
                try:
                    with Episode(self.path_of(row)) as ep:
                        self._spec_stages[task] = ep.spec.stages
                        break
                except UserError:
                    continue
            else:
                raise UserError(f"{self.root}: no episode file of task {task} can be read: its stage names are "
                                "unknown")
        return self._spec_stages[task]

    def stage_names(self, rev: Revision) -> tuple[str, ...]:
        """The stage names a revision was written in (its own version's, whatever the current one is)."""
        return self.stage_vocabulary(self.catalog.episode(rev.episode_id).task, rev.vocabulary).stages

    def rename_stage(self, task: str, old: str, new: str, author: str, expect_version: int | None = None
                     ) -> StageVocabulary:
        """Rename one stage of a task, for the whole dataset: a new vocabulary version (the old one is kept)."""
        return self._change_stages(task, lambda v: renamed(v, old, new), "rename", author, expect_version,
                                   {"renamed": [old, new]})

    def merge_stages(self, task: str, names, into: str, author: str, expect_version: int | None = None
                     ) -> StageVocabulary:
        """Merge adjacent stages of a task into one, for the whole dataset: a new vocabulary version that maps
        them to one stage, so every revision before reads in it."""
        return self._change_stages(task, lambda v: merged(v, names, into), "merge", author, expect_version,
                                   {"merged": list(names), "into": into})

    def propose_stages(self, task: str, stages, author: str, info: dict | None = None) -> StageVocabulary:
        """New stages for a task (an LLM's proposal): a version without a map from the old ones, whose labels keep
        their own stages."""
        return self._change_stages(task, lambda v: (tuple(stages), None), "propose", author, None, info or {})

    def _change_stages(self, task, change, kind: str, author: str, expect_version, info) -> StageVocabulary:
        base = self.spec_stages(task) if self.catalog.stage_vocabulary(task, 0) is None else None
        with self.catalog.batch():   # read and write under the catalog's write lock: no change comes between
            now = self.stage_vocabulary(task)
            if expect_version is not None and expect_version != now.version:
                from ..errors import StaleRevision
                raise StaleRevision(f"task {task}: its stages changed meanwhile (now version {now.version}: "
                                    f"{', '.join(now.stages)}); reload and try again")
            stages, mapping = change(now)
            return self.catalog.add_stage_vocabulary(task, stages, mapping, kind, author,
                                               base=base if now.version == 0 else None,
                                               expect_version=now.version, info=info)

    def _version_named(self, task: str, stages: tuple[str, ...], spec_stages, path: str) -> int:
        """The vocabulary version whose stages a file's carried labels name (an MCAP export of a dataset whose
        stages changed, or its LeRobot export imported again): the newest with those names, else a new one."""
        chain = self.catalog.stage_chain(task)
        have = [v for v, voc in chain.items() if voc.stages == stages]
        if have:
            return max(have)
        v = self.catalog.add_stage_vocabulary(task, stages, None, "import", "import",
                                        base=None if 0 in chain else spec_stages, info={"from": path})
        return v.version

    def current_spec(self, spec):
        """The spec (of an episode file) with its task's current stage names: what a training set stores."""
        return restaged(spec, self.catalog.stage_chain(spec.name))

    # -- curation, shared by every export and by trainset building
    def select(self, only_accepted: bool = False, prefer=DEFAULT_PREFERENCE, task: str | None = None,
               split: tuple[int, int] | None = None, seed: int = 0) -> list["Selected"]:
        rows = [e for e in self.catalog.episodes(task=task) if e.status != "rejected"]
        if only_accepted:
            rows = [e for e in rows if e.status == "accepted"]
        out, chains, names = [], {}, {}
        for e in rows:
            rev = self.catalog.current(e.id, prefer)
            if rev is not None:
                chain = chains.setdefault(e.task, self.catalog.stage_chain(e.task))
                if e.task not in names:
                    names[e.task] = self.stage_vocabulary(e.task).stages if chain else None
                out.append(Selected(e, rev, "train", self.catalog.labels_in(rev, chain=chain), names[e.task]))
        if split:
            out = assign_split(out, split, seed)
        return out


@dataclass
class Selected:
    """An episode chosen for an export or a training set, its current revision, and that revision's labels in the
    task's current stages (`stages`: their names; None where the stages never changed: the spec's)."""
    episode: EpisodeRow
    revision: Revision
    split: str
    labels: list[int] | None = None
    stages: tuple[str, ...] | None = None

    def __post_init__(self):
        if self.labels is None:
            self.labels = list(self.revision.labels)

    def stage_names(self, spec) -> tuple[str, ...]:
        return self.stages if self.stages is not None else spec.stages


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


def carried_labels(ep: Episode) -> dict | None:
    """The stage labels an episode file carries in its "msbot.labels" record (an import's, an MCAP export's):
    labels, source, author, info; None where it has none or they do not fit the file's spec."""
    from .catalog import SOURCES
    rec = ep.metadata.get("msbot.labels")
    if not rec:
        return None
    try:
        labels = [int(x) for x in json.loads(rec["labels"])]
        info = json.loads(rec.get("info") or "{}")
    except (KeyError, ValueError, TypeError):
        return None
    source = rec.get("source", "human")
    try:   # the stage names the labels are in (an export of a dataset whose stages changed: not the spec's)
        stages = tuple(json.loads(rec["stages"])) if rec.get("stages") else None
        if stages is not None:
            from .stage_vocabulary import check_names
            check_names(stages)
    except (ValueError, TypeError, UserError):
        return None
    size = len(stages) if stages is not None else ep.spec.num_stages
    if source not in SOURCES or any(not 0 <= x < size for x in labels):
        return None
    return {"labels": labels, "source": source, "author": rec.get("author") or "import", "info": info,
            "stages": stages}


def read_jsonl(path: Path) -> list[dict]:
    """An old dataset's labels/human.jsonl: a torn last line (a crash mid-append) is left out; any other bad line
    is an error naming it."""
    lines = path.read_text().splitlines()
    out = []
    for n, line in enumerate(lines, 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                if n != len(lines):
                    raise UserError(f"{path}:{n}: not valid JSON") from None
    return out
