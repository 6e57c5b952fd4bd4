"""Nothing acknowledged is lost: kill -9 loops of mixed writers, racing writers, torn and damaged journals, a lost,
garbage or half-rebuilt catalog, deleted episode files, read-only datasets, damaged chunks. Every check runs the
real commands on real files."""
import json
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from collector import Dataset, EpisodeError, load_task
from collector.format.episode import Episode, recover
from collector.record.synthetic import make_episode

HERE = Path(__file__).parent
MSBOT = [sys.executable, "-m", "collector.cli"]
WRITER = [sys.executable, str(HERE / "mixed_writer.py")]


def msbot(*args, user=None):
    cmd = [*MSBOT, *map(str, args)]
    if user is not None:   # as another user (the tests run as root, whom no permission bit stops)
        cmd = ["setpriv", f"--reuid={user}", f"--regid={user}", "--clear-groups", *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd="/")


def make_dataset(root: Path, n: int = 4) -> Path:
    spec = load_task("peg_insertion")
    with Dataset(root, create=True) as ds:
        for k in range(n):
            make_episode(ds, spec, [0] * 4 + [5] * 3 + [4] * 3 + [1] * 2, truth=[0] * 4 + [1] * 4 + [2] * 4,
                         episode_id=f"peg-{k}", seed=k, size=(32, 24), rates={"rgb": 5.0, "depth": 5.0,
                                                                             "tactile": 5.0})
    return root


def dump(root: Path) -> dict:
    """Everything the catalog holds, in a comparable form."""
    with Dataset(root) as ds:
        db = ds.catalog.db
        return {"episodes": [r.id for r in ds.catalog.episodes()],
                "revisions": [(r.id, r.episode_id, r.source, tuple(r.labels), r.author, r.parent_id,
                               json.dumps(r.info, sort_keys=True)) for r in ds.catalog.revisions()],
                "reviews": db.execute("SELECT id, episode_id, status, note, author FROM reviews ORDER BY id").fetchall()}


def acks(out: str) -> list[dict]:
    """The writer's acknowledged writes: complete lines only (the last may have been cut by the kill)."""
    lines = out.split("\n")[:-1]
    return [a for a in map(json.loads, lines) if "op" in a]


def assert_acknowledged(state: dict, acked: list[dict]):
    revs = {r[0]: r for r in state["revisions"]}
    for a in acked:
        if a["op"] == "revision":
            r = revs.get(a["id"])
            assert r is not None, f"acknowledged revision {a['id']} is missing"
            assert r[1] == a["episode"] and r[2] == a["source"] and list(r[3]) == a["labels"] and r[5] == a["parent"]
        else:
            assert any(v[1] == a["episode"] and v[2] == a["status"] and v[3] == a["note"] for v in state["reviews"])


def rebuild_from_journal(root: Path) -> dict:
    for name in ("catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm"):
        (root / name).unlink(missing_ok=True)
    r = msbot("catalog", "rebuild", root)
    assert r.returncode == 0, r.stderr
    return dump(root)


def test_kill_9_loop_of_mixed_writes_loses_nothing_acknowledged(tmp_path):
    root = make_dataset(tmp_path / "ds")
    rng = random.Random(7)
    acked, kills = [], 0
    for i in range(12):
        p = subprocess.Popen([*WRITER, str(root), str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        first = p.stdout.readline()            # killed mid-writing, however slowly the machine starts Python
        assert first, p.communicate()[1][-300:]
        time.sleep(rng.uniform(0.2, 0.9))
        p.send_signal(signal.SIGKILL)
        out = p.stdout.read()                  # through the same buffer as readline (communicate() would skip it)
        p.stderr.read()
        p.wait()
        kills += p.returncode == -signal.SIGKILL
        acked += acks(first + out)
    assert kills >= 10 and len(acked) >= 36, (kills, len(acked))
    live = dump(root)                      # opening catches up with lines a killed writer appended
    assert_acknowledged(live, acked)
    parents = {r[0] for r in live["revisions"]}
    assert all(r[5] in parents for r in live["revisions"] if r[5] is not None)
    with sqlite3.connect(root / "catalog.sqlite") as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    rebuilt = rebuild_from_journal(root)   # the catalog lost: the journal alone restores it, ids and all
    assert rebuilt == live
    assert_acknowledged(rebuilt, acked)


def test_racing_writers_keep_commit_order_and_rebuild_the_same(tmp_path):
    root = make_dataset(tmp_path / "ds", n=2)
    procs = [subprocess.Popen([*WRITER, str(root), str(100 + k), "--ops", "40"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-300:] for o in outs]
    acked = [a for out, _ in outs for a in acks(out)]
    stale = sum('"stale"' in line for out, _ in outs for line in out.splitlines())
    live = dump(root)
    assert_acknowledged(live, acked)
    # the journal is in commit order: revision and review ids only grow down the file
    ids = {"revision": [], "review": []}
    for line in (root / "journal.jsonl").read_text().splitlines():
        e = json.loads(line)
        if e["op"] in ids:
            ids[e["op"]].append(e["id"])
    assert all(v == sorted(v) and len(v) == len(set(v)) for v in ids.values())
    assert rebuild_from_journal(root) == live
    assert stale > 0   # the four raced on two episodes: some saves were refused, none was lost


def test_machine_labels_do_not_make_a_human_draft_stale(tmp_path):
    root = make_dataset(tmp_path / "ds", n=2)
    with Dataset(root) as ds:
        base = ds.catalog.revisions("peg-0")[-1].id          # the annotator opens the episode
        r = msbot("label", "rules", root)                     # a labelling run adds rule revisions meanwhile
        assert r.returncode == 0, r.stderr
        assert ds.catalog.revisions("peg-0")[-1].id > base
        rev = ds.catalog.add_revision("peg-0", [0] * 4 + [1] * 4 + [2] * 4, "human", "ana", parent_id=base,
                                      expect_newest=base)
        assert rev.parent_id == base


def test_torn_and_damaged_journal(tmp_path):
    root = make_dataset(tmp_path / "ds", n=2)
    with Dataset(root) as ds:
        ds.catalog.add_revision("peg-0", [0] * 6 + [1] * 3 + [2] * 3, "human", "ana")
    journal = root / "journal.jsonl"
    with open(journal, "ab") as f:
        f.write(b'{"seq": 99, "op": "revi')      # a writer killed in the middle of its append
    with Dataset(root) as ds:                     # the next save cuts the torn line off, then appends
        ds.catalog.add_revision("peg-1", [0] * 5 + [1] * 4 + [2] * 3, "human", "bob")
    lines = journal.read_bytes().split(b"\n")
    assert lines[-1] == b"" and all(json.loads(x)["crc"] for x in lines[:-1])
    assert [h[4] for h in rebuild_from_journal(root)["revisions"] if h[2] == "human"] == ["ana", "bob"]

    with open(journal, "ab") as f:                # torn again; rebuild leaves it out and says so
        f.write(b'{"seq": 100, "op"')
    r = msbot("catalog", "rebuild", root)
    assert r.returncode == 0 and "torn last journal line" in r.stdout, r.stdout + r.stderr

    before = dump(root)
    catalog_bytes = (root / "catalog.sqlite").read_bytes()
    text = journal.read_text().splitlines()
    n = next(k for k, line in enumerate(text) if '"ana"' in line)
    text[n] = text[n].replace('"ana"', '"eve"')   # a changed line in the middle
    journal.write_text("\n".join(text) + "\n")
    r = msbot("catalog", "rebuild", root)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and f"journal.jsonl:{n + 1}: checksum mismatch" in r.stderr
    assert (root / "catalog.sqlite").read_bytes() == catalog_bytes and dump(root) == before   # nothing changed


def test_garbage_catalog_is_rebuilt_and_kept_aside(tmp_path):
    root = make_dataset(tmp_path / "ds", n=2)
    with Dataset(root) as ds:
        ds.catalog.add_revision("peg-1", [0] * 5 + [1] * 4 + [2] * 3, "human", "ana")
        ds.catalog.review("peg-1", "accepted", "ana", "good")
    before = dump(root)
    (root / "catalog.sqlite").write_bytes(os.urandom(8192))
    r = msbot("info", root)
    assert r.returncode == 2 and "catalog rebuild" in r.stderr and r.stderr.count("\n") == 1
    r = msbot("catalog", "rebuild", root)
    assert r.returncode == 0 and "1 human revisions restored" in r.stdout and "1 reviews" in r.stdout, r.stdout
    assert dump(root) == before
    r2 = msbot("catalog", "rebuild", root)        # twice in the same second: a second backup, the first kept
    backups = sorted((root / "catalog-backups").glob("*.sqlite"))
    assert r2.returncode == 0 and len(backups) == 2 and len({b.read_bytes()[:16] for b in backups}) == 2


def test_lost_catalog_is_replayed_on_open(tmp_path):
    root = make_dataset(tmp_path / "ds", n=2)
    with Dataset(root) as ds:
        ds.catalog.add_revision("peg-0", [0] * 5 + [1] * 4 + [2] * 3, "human", "ana")
    before = dump(root)
    for name in ("catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm"):
        (root / name).unlink(missing_ok=True)
    assert dump(root) == before                   # no command needed: the journal is the record


def test_kill_9_during_rebuild_never_leaves_a_partial_catalog(tmp_path):
    root = make_dataset(tmp_path / "ds", n=30)
    with Dataset(root) as ds, ds.catalog.batch():
        for row in ds.catalog.episodes():
            for k in range(10):
                ds.catalog.add_revision(row.id, [0] * (2 + k % 5) + [1] * 4 + [2] * (6 - k % 5), "rule", "bot")
    before = dump(root)
    rng = random.Random(3)
    for _ in range(6):
        p = subprocess.Popen([*MSBOT, "catalog", "rebuild", str(root)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE)
        time.sleep(rng.uniform(0.3, 1.5))
        p.kill()
        p.communicate()
        assert dump(root) == before               # the old catalog or the new one, never a part
    r = msbot("catalog", "rebuild", root)
    assert r.returncode == 0 and dump(root) == before


def test_imported_labels_survive_a_rebuild(tmp_path):
    src = make_dataset(tmp_path / "a", n=2)
    dst = tmp_path / "b"
    shutil.copytree(src, dst)
    with Dataset(src) as ds:
        ds.catalog.add_revision("peg-0", [0] * 5 + [1] * 4 + [2] * 3, "human", "ana")
    assert msbot("catalog", "export-labels", src, tmp_path / "h.json").returncode == 0
    r = msbot("catalog", "import-labels", dst, tmp_path / "h.json")
    assert r.returncode == 0 and r.stdout.startswith("imported 1")
    assert [h[4] for h in rebuild_from_journal(dst)["revisions"] if h[2] == "human"] == ["ana"]


def test_deleted_episode_file_is_reported_and_its_labels_kept(tmp_path):
    root = make_dataset(tmp_path / "ds", n=3)
    with Dataset(root) as ds:
        ds.catalog.add_revision("peg-1", [0] * 5 + [1] * 4 + [2] * 3, "human", "ana")
    (root / "episodes" / "peg-1.mcap").unlink()
    r = msbot("catalog", "rebuild", root)
    assert r.returncode == 0 and "missing: episode peg-1" in r.stderr
    with Dataset(root) as ds:
        assert ds.catalog.newest("peg-1", "human").author == "ana"
    r = msbot("label", "rules", root)
    assert r.returncode == 0 and "2 new revisions" in r.stdout and "skipped peg-1" in r.stderr, r.stdout + r.stderr
    r = msbot("info", root)
    assert r.returncode == 0 and "unreadable" in r.stdout and "peg-1" in r.stdout


@pytest.fixture
def readonly_dataset(tmp_path):
    """A dataset that another user may read but not write (the tests run as root, so as `nobody`)."""
    if shutil.which("setpriv") is None:
        pytest.skip("setpriv (util-linux) is not installed")
    probe = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable, "-c",
                            "import collector"], capture_output=True, cwd="/")
    if probe.returncode != 0:   # the checkout lies where that user cannot reach it (a private home directory)
        pytest.skip("user nobody cannot run this checkout's Python")
    base = Path(tempfile.mkdtemp(prefix="msbot-ro-"))
    try:
        os.chmod(base, 0o755)
        root = make_dataset(base / "ds", n=2)
        with Dataset(root) as ds:
            ds.catalog.add_revision("peg-0", [0] * 5 + [1] * 4 + [2] * 3, "human", "ana")
        for d, dirs, files in os.walk(base):
            os.chmod(d, 0o755)
            for f in files:
                os.chmod(os.path.join(d, f), 0o644)
        out = base / "out"
        out.mkdir()
        os.chown(out, 65534, 65534)
        yield root, out
    finally:
        shutil.rmtree(base, ignore_errors=True)


def test_read_only_dataset_opens_for_reading(readonly_dataset):
    root, out = readonly_dataset
    nobody = 65534
    r = msbot("info", root, "--json", user=nobody)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["count"] == 2
    reads = (["label", "eval", root, "--source", "human", "--against", "truth"],
             ["export", "mcap", root, out / "copy"], ["label", "prompt", root, "peg-0"],
             ["export", "rrd", root, out / "peg-0.rrd", "--episode", "peg-0"],
             ["export", "lerobot", root, out / "lerobot", "--labels", "human,truth"], ["tasks"])
    sample = Path(__file__).resolve().parents[1] / "data" / "lerobot-v21-lerobot-0.3.3-so101"
    writes = (["label", "rules", root], ["review", root, "peg-0", "accepted"], ["catalog", "rebuild", root],
              ["import", "lerobot", sample, root])
    with ThreadPoolExecutor(2) as pool:   # independent processes, two at a time: readers share a read-only dataset
        done = list(pool.map(lambda args: msbot(*args, user=nobody), reads + writes))
    for args, r in zip(reads, done):
        assert r.returncode == 0, (args, r.stderr)
    for args, r in zip(writes, done[len(reads):]):
        assert r.returncode == 2 and "read-only" in r.stderr and r.stderr.count("\n") == 1, (args, r.stderr)
    assert not list(root.glob("*-wal")) and not list(root.glob("*-shm"))


def damaged_copy(src: Path, dst: Path, must_decompress: bool, inner: bool = False) -> int:
    """A copy of the episode with one byte changed inside the largest chunk's compressed records; with
    `must_decompress`, a byte whose change still decompresses (only the chunk's CRC can tell); with `inner`, the
    largest chunk after the first that ends in the episode's first half, so what is lost is a gap with seconds of
    data (keyframes too) kept after it; the threaded recorder's chunk layout varies from run to run, so the choice
    is by time, not by position. Returns the chunk's offset."""
    import zstandard
    from mcap.reader import make_reader
    with open(src, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    if inner:
        half = (chunks[0].message_start_time + max(c.message_end_time for c in chunks)) / 2
        chunks = [c for c in chunks[1:] if c.message_end_time <= half]
    chunks = sorted(chunks, key=lambda c: -c.compressed_size)
    data = bytearray(src.read_bytes())
    for ci in chunks:
        start = ci.chunk_start_offset + ci.chunk_length - ci.compressed_size
        for pos in range(start + ci.compressed_size // 2, start + ci.compressed_size - 8):
            trial = bytearray(data)
            trial[pos] ^= 0x40
            if must_decompress:
                try:
                    zstandard.ZstdDecompressor().decompress(bytes(trial[start:start + ci.compressed_size]),
                                                            max_output_size=ci.uncompressed_size)
                except zstandard.ZstdError:
                    continue
            dst.write_bytes(trial)
            return ci.chunk_start_offset
    raise AssertionError("no byte to damage found")


@pytest.mark.parametrize("zstd_checksum", [True, False], ids=["zstd-checksum", "crc-only (older files)"])
def test_damaged_chunk_is_one_line_and_recover_keeps_the_rest(tmp_path, monkeypatch, zstd_checksum):
    from collector.format import episode
    monkeypatch.setattr(episode, "ZSTD_CHECKSUM", zstd_checksum)
    root = make_dataset(tmp_path / "ds", n=1)
    src = root / "episodes" / "peg-0.mcap"
    bad = tmp_path / "bad.mcap"
    offset = damaged_copy(src, bad, must_decompress=not zstd_checksum)
    with Episode(bad) as ep:
        with pytest.raises(EpisodeError, match=f"damaged chunk at byte {offset}"):
            for s in ep.streams:
                ep.read(s)
    r = msbot("export", "rrd", bad, tmp_path / "x.rrd")
    assert r.returncode == 2 and "damaged chunk" in r.stderr and "internal error" not in r.stderr, r.stderr
    rec = recover(bad, tmp_path / "fixed.mcap")
    with Episode(src) as a, Episode(tmp_path / "fixed.mcap") as b:
        total = sum(s.count for s in a.streams.values())
        assert rec.damaged_chunks == 1 and 0 < rec.messages < total
        for s in b.streams:
            b.read(s)                              # everything kept reads cleanly


def test_a_dataset_from_before_journals_gets_one_from_its_catalog(tmp_path):
    """An older release's dataset: catalog.sqlite without journal tables, no journal.jsonl."""
    root = make_dataset(tmp_path / "ds", n=2)
    with Dataset(root) as ds:
        base = ds.catalog.add_revision("peg-0", [0] * 5 + [1] * 4 + [2] * 3, "rule", "bot")
        ds.catalog.add_revision("peg-0", [0] * 6 + [1] * 3 + [2] * 3, "human", "ana", parent_id=base.id)
        ds.catalog.review("peg-1", "rejected", "ana", "blurry")
    before = dump(root)
    old = root / "old.sqlite"
    with sqlite3.connect(root / "catalog.sqlite") as live, sqlite3.connect(old) as db:
        for table in ("episodes", "reviews", "revisions"):   # the old schema: these three tables only
            db.execute(live.execute("SELECT sql FROM sqlite_master WHERE name=?", (table,)).fetchone()[0])
            rows = live.execute(f"SELECT * FROM {table}").fetchall()
            db.executemany(f"INSERT INTO {table} VALUES ({','.join('?' * len(rows[0]))})", rows)
    for name in ("catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm", "journal.jsonl"):
        (root / name).unlink(missing_ok=True)
    old.rename(root / "catalog.sqlite")
    assert dump(root) == before                       # opens as it was; its rows became the journal's first lines
    assert (root / "journal.jsonl").stat().st_size > 0
    assert rebuild_from_journal(root) == before       # and the journal alone restores them, ids and parents
