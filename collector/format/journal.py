"""The journal: every catalog write, in commit order, one checksummed JSON line each (DATASET/journal.jsonl).

The journal is the dataset's durable record; catalog.sqlite is an index of it that can always be rebuilt from it.
A write appends its lines and fsyncs them while it holds the journal's lock and SQLite's write lock, then commits
the same rows to SQLite; that append is the commit point. A writer killed after its append leaves lines that the
next writer (or the next open) applies before anything else, so the catalog never loses an appended write and
never applies one twice (each line has a sequence number, and the catalog records which it has applied). A writer
killed during its append leaves a torn last line, which was never acknowledged: the next writer cuts it off.

A line is {"seq": N, "op": "register" | "revision" | "review" | "assign" | "quality" | "vocabulary", ...,
"crc": "xxxxxxxx"}, the CRC-32 of the line's JSON without the crc key (keys sorted), so a damaged line is found by its
number before anything is changed.
"""
from __future__ import annotations

import fcntl
import json
import os
import threading
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from ..errors import CatalogError

JOURNAL = "journal.jsonl"


class JournalError(CatalogError):
    """A journal line that is not what was written (bad JSON, a wrong checksum, a sequence out of order)."""


@dataclass(frozen=True)
class Line:
    entry: dict
    start: int      # byte offset of the line
    end: int        # byte offset just past its newline


def _crc(body: dict) -> str:
    """CRC-32 of the entry's canonical JSON (keys sorted, no spaces), without its crc key."""
    text = json.dumps({k: v for k, v in body.items() if k != "crc"}, sort_keys=True, separators=(",", ":"))
    return f"{zlib.crc32(text.encode()):08x}"


def encode(entry: dict) -> bytes:
    body = {k: v for k, v in entry.items() if k != "crc"}
    return (json.dumps({**body, "crc": _crc(body)}, sort_keys=True, separators=(",", ":")) + "\n").encode()


def decode(raw: bytes, where: str) -> dict:
    try:
        entry = json.loads(raw)
        if not isinstance(entry, dict):
            raise ValueError
    except ValueError:
        raise JournalError(f"{where}: not valid JSON") from None
    if entry.get("crc") != _crc(entry):
        raise JournalError(f"{where}: checksum mismatch (the line was changed or damaged)")
    return {k: v for k, v in entry.items() if k != "crc"}


class Journal:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._thread_lock = threading.RLock()   # threads of this process; flock is between processes
        self._depth = 0

    def exists(self) -> bool:
        return self.path.exists()

    def size(self) -> int:
        try:
            return self.path.stat().st_size
        except FileNotFoundError:
            return 0

    @contextmanager
    def locked(self):
        """The journal's exclusive lock, across processes (the kernel releases it if the holder dies) and across
        this process's threads; re-entrant within a thread (a rebuild holds it while its new catalog writes)."""
        with self._thread_lock:
            if self._depth:
                self._depth += 1
                try:
                    yield
                finally:
                    self._depth -= 1
                return
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                self._depth = 1
                yield
            finally:
                self._depth = 0
                os.close(fd)   # closing releases the lock

    def read(self, start: int = 0) -> tuple[list[Line], int | None]:
        """The complete lines from byte `start` on, and the offset of a torn last line (no newline), if any."""
        try:
            with open(self.path, "rb") as f:
                f.seek(start)
                data = f.read()
        except FileNotFoundError:
            return [], None
        lines, pos = [], 0
        while pos < len(data):
            nl = data.find(b"\n", pos)
            if nl < 0:
                return lines, start + pos
            raw = data[pos:nl]
            if raw.strip():
                number = data.count(b"\n", 0, pos) + 1
                where = f"{self.path}:{number}" if start == 0 else f"{self.path} (byte {start + pos})"
                lines.append(Line(decode(raw, where), start + pos, start + nl + 1))
            pos = nl + 1
        return lines, None

    def read_all(self) -> tuple[list[Line], int | None]:
        """Every line, checked: JSON, checksum and increasing sequence numbers. Raises JournalError naming the line."""
        lines, torn = self.read(0)
        last = 0
        for n, line in enumerate(lines, 1):
            seq = line.entry.get("seq")
            if not isinstance(seq, int) or seq <= last:
                raise JournalError(f"{self.path}: line with seq {seq!r} after seq {last} (entry {n}): out of order")
            last = seq
        return lines, torn

    def append(self, entries: list[dict]) -> list[tuple[int, int]]:
        """Append entries as lines and fsync; returns each line's (start, end). Call under `locked()`."""
        data = [encode(e) for e in entries]
        with open(self.path, "ab") as f:
            start = f.tell()
            f.write(b"".join(data))
            f.flush()
            os.fsync(f.fileno())
        spans = []
        for d in data:
            spans.append((start, start + len(d)))
            start += len(d)
        return spans

    def truncate(self, size: int):
        """Cut the file back to `size` bytes (a torn tail, or this writer's own lines when its commit failed)."""
        with open(self.path, "r+b") as f:
            f.truncate(size)
            f.flush()
            os.fsync(f.fileno())
