"""Quality flags (issue 17): real episodes in which each flag is induced, stored once in the catalog (journaled,
restored by rebuild), joined with the dataset-relative flags, and shown worst first by `msbot info`."""
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from collector import Dataset, load_task, parse_task
from collector.cli.app import main
from collector.format import quality
from collector.format.catalog import Catalog
from collector.format.episode import EpisodeWriter, encode_audio, encode_image, encode_pose, episode_meta, recover
from collector.format.quality import compute_flags, ensure_quality, quality_table
from collector.format.stages import boundaries_from_labels as boundaries
from collector.record.devices.base import Frame
from collector.record.devices.synthetic import SyntheticRobot
from collector.record.recorder import Session, Take
from collector.record.scripted import record_scripted
from collector.record.synthetic import make_episode

ROOT = Path(__file__).resolve().parents[2]

POUR_SENSORS = {"rgb": ("image", 30.0), "tactile": ("image", 15.0), "audio": ("audio", 5.0)}


def craft(ds, spec, eid, n_steps, actions=None, skip=None, frozen=None, recording=None):
    """Write and register an episode as the recorder lays it out (EpisodeWriter, its encoders, the sensors'
    metadata), with frames left out (`skip`: stream -> predicate on (frame index, time s)) or one frame repeated
    (`frozen`: stream -> (t0, t1) in s)."""
    skip, frozen = skip or {}, frozen or {}
    sensors = {m: {"kind": kind, "rate_hz": 44100.0 if kind == "audio" else hz,
                   **({"chunks_per_s": hz} if kind == "audio" else {})} for m, (kind, hz) in POUR_SENSORS.items()}
    path = ds.episodes_dir / f"{eid}.mcap"
    w = EpisodeWriter(path, episode_meta(spec, spec.resolve_params({}), eid, "test", "synthetic", sensors))
    dt = 1.0 / spec.control_hz
    moves = [a.id for a in spec.actions if not a.is_hold][:2]
    actions = actions if actions is not None else [moves[i % 2] for i in range(n_steps)]
    events = [(i * dt, "step", i) for i in range(n_steps)]
    for m, (_, hz) in POUR_SENSORS.items():
        events += [(k / hz, m, k) for k in range(int(n_steps * dt * hz) + 1)
                   if not (m in skip and skip[m](k, k / hz))]
    events.sort(key=lambda e: (e[0], e[1] != "step"))
    rng = np.random.default_rng(0)
    for t, name, i in events:
        ns = int(round(t * 1e9))
        if name == "step":
            a = spec.action(int(actions[i]))
            w.write("pose", ns, encode_pose([0.001 * i, 0, 0.3, 0.0], ns))
            w.write_json("action", ns, {"step": i, "action": a.id, "name": a.name, "key": a.key, "move": a.move()})
        elif name == "audio":
            w.write(name, ns, encode_audio(rng.normal(0, 500, 8820).astype(np.int16), ns, 44100), ns)
        else:
            t0, t1 = frozen.get(name, (None, None))
            level = 99 if t0 is not None and t0 <= t < t1 else (i * 37) % 256
            img = np.full((24, 32, 3), level, np.uint8)
            w.write(name, ns, encode_image(img, ns, name), ns)
    w.close({"status": "complete", "steps": n_steps, **(recording or {})})
    return ds.register(path)


@pytest.fixture
def pouring():
    return load_task("pouring")


@pytest.fixture
def ds(tmp_path):
    d = Dataset(tmp_path / "ds", create=True)
    yield d
    d.close()


def issues_of(ds):
    return {eid: q.issues for eid, q in quality_table(ds).items()}


class Spy:
    """Records the episode files the quality module opens (`opened`) and computes flags of (`calls`)."""
    def __init__(self, monkeypatch):
        self.calls, self.opened = [], []
        real, episode = quality.compute_flags, quality.Episode

        def spy(ep, spec=None):
            self.calls.append(ep.path.name)
            return real(ep, spec)

        def opening(path):
            self.opened.append(path.name)
            return episode(path)
        monkeypatch.setattr(quality, "compute_flags", spy)
        monkeypatch.setattr(quality, "Episode", opening)


# ---------------------------------------------------------------- at registration, by the recorder

def test_recorder_stores_flags_at_registration_and_marks_an_interrupted_take(ds, pouring, monkeypatch):
    ok = record_scripted(ds, pouring, pouring.resolve_params({}), seed=0, max_seconds=3)
    real_step = Take.step

    def step(self, action):
        if self.steps == 8:
            raise KeyboardInterrupt   # Ctrl-C in the middle of the take
        return real_step(self, action)
    monkeypatch.setattr(Take, "step", step)
    with pytest.raises(KeyboardInterrupt):
        record_scripted(ds, pouring, pouring.resolve_params({}), seed=1, max_seconds=3)
    monkeypatch.undo()
    cut = next(r for r in ds.catalog.episodes() if r.id != ok.id)
    assert cut.recording_status == "interrupted" and cut.n_steps == 8

    stored = ds.catalog.quality()          # stored at registration: nobody called ensure_quality
    assert set(stored) == {ok.id, cut.id}
    assert quality.raised(stored[ok.id]) == [] and stored[ok.id]["version"] == quality.VERSION
    assert stored[cut.id]["interrupted"] is True

    table = quality_table(ds)
    assert list(table) == [cut.id, ok.id]                   # worst first
    assert table[cut.id].issues[0] == "interrupted" and table[cut.id].score >= 20
    assert table[ok.id].issues == [] and table[ok.id].score == 0 and table[ok.id].checked


class PacedCamera:
    """A live camera on the recorder's clock: frames due every period (a late one is followed by an early one),
    a new picture each frame except while `frozen` (t0, t1 s after connecting); silent while `stall`; its frame
    counter skips `lose` frames at frame 20 (frames the device itself lost)."""

    def __init__(self, name, rate_hz, frozen=None, stall=None, lose=0):
        self.name, self.kind, self.rate_hz = name, "image", rate_hz
        self.frozen, self.stall, self.lose = frozen, stall, lose
        self.n = self.seq = 0

    def connect(self, clock):
        self.clock, self.t0 = clock, time.monotonic()

    def read(self):
        self.n += 1
        due = self.t0 + self.n / self.rate_hz
        if self.stall and self.stall[0] <= due - self.t0 < self.stall[1]:
            self.n = int(self.stall[1] * self.rate_hz) + 1
            due = self.t0 + self.n / self.rate_hz
        time.sleep(max(due - time.monotonic(), 0))
        age = due - self.t0
        self.seq += 1 + (self.lose if self.n == 20 else 0)
        level = 99 if self.frozen and self.frozen[0] <= age < self.frozen[1] else (self.n * 37) % 256
        return Frame(np.full((24, 32, 3), level, np.uint8), self.clock.now_ns(), seq=self.seq)

    def disconnect(self):
        pass

    def describe(self):
        return {"rate_hz": self.rate_hz, "shape": [24, 32, 3]}


def test_live_recording_with_a_stalling_a_frozen_and_a_lossy_camera(ds, pouring):
    robot = SyntheticRobot(pouring, realtime=True, modalities=())
    cams = [PacedCamera("rgb", 30.0, frozen=(1.0, 2.4), lose=3), PacedCamera("tactile", 15.0, stall=(0.6, 2.0))]
    with Session(ds, pouring, pouring.resolve_params({}), robot, "tester", "keyboard", extra_sensors=cams) as session:
        take = session.begin()
        moves = [pouring.action("x+"), pouring.action("x-")]
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            take.step(moves[take.steps % 2])
            time.sleep(0.2)
        row = take.save()
    assert row.recording_status == "complete-with-stalls"
    flags = ds.catalog.quality()[row.id]                       # stored by the recorder as it registered the take
    assert set(quality.raised(flags)) >= {"stall", "frozen", "dropped"}
    assert 1.1 < flags["stall"]["tactile"]["s"] < 1.8 and set(flags["stall"]) == {"tactile"}
    assert 1.1 < flags["frozen"]["rgb"]["s"] < 1.6 and set(flags["frozen"]) == {"rgb"}
    assert flags["dropped"]["rgb"] >= 3 and "tactile" not in flags["dropped"]
    got = quality_table(ds)[row.id].issues
    assert got[0].startswith("stall 1.") and got[0].endswith(" s in tactile") and got[1].startswith("rgb frozen 1.")


def test_a_failing_hook_never_loses_the_recording(ds, pouring, monkeypatch):
    def broken(self, flags):
        raise OSError("disk went away while storing flags")
    monkeypatch.setattr(Catalog, "set_quality", broken)
    row = record_scripted(ds, pouring, pouring.resolve_params({}), seed=2, max_seconds=2)
    monkeypatch.undo()
    assert [r.id for r in ds.catalog.episodes()] == [row.id] and row.n_steps >= 10
    with ds.open(row.id) as ep:
        assert ep.recording["status"] == "complete" and len(ep.actions()) == row.n_steps
    assert ds.catalog.quality() == {}
    q = quality_table(ds)[row.id]
    assert not q.checked and q.score == 0
    assert set(ensure_quality(ds, progress=False)) == {row.id}     # computed later, lazily
    assert quality_table(ds)[row.id].checked


# ---------------------------------------------------------------- per file

def test_dropped_frames_and_stalls_from_timestamps_and_the_recorder(ds, pouring):
    bad = craft(ds, pouring, "gappy", 30,
                skip={"rgb": lambda k, t: k in (40, 41, 42),        # 3 frames missing: a gap of 4 periods
                      "tactile": lambda k, t: 2.0 < t < 3.2 - 1e-9},  # nothing from 2.0 s to 3.2 s
                recording={"dropped": {"audio": 4, "rgb": 1, "tactile": 0}})  # what the recorder counted
    clean = craft(ds, pouring, "clean", 30)
    flags = ensure_quality(ds, progress=False)
    assert flags[bad.id]["dropped"] == {"audio": 4, "rgb": 3}      # the stall is not counted as drops
    assert flags[bad.id]["stall"] == {"tactile": {"s": 1.2, "at_s": 2.0, "n": 1}}
    assert quality.raised(flags[clean.id]) == []
    with ds.open(bad.id) as ep:
        assert compute_flags(ep, pouring) == flags[bad.id]        # what was stored is what the file gives
    got = issues_of(ds)
    assert got[bad.id] == ["stall 1.2 s in tactile", "4 dropped audio frames", "3 dropped rgb frames"]
    assert got[clean.id] == []


def test_recorder_logged_stall_and_a_sensor_that_never_delivered(ds, pouring):
    with_stall = craft(ds, pouring, "logged", 30, recording={"stalls": [
        {"stream": "rgb", "start_ns": int(1.0e9), "end_ns": int(2.5e9), "reason": "no frames"}]})
    # tactile configured but silent for the whole episode (the recorder registers a stream at its first frame)
    silent = craft(ds, pouring, "silent", 30, skip={"tactile": lambda k, t: True})
    flags = ensure_quality(ds, progress=False)
    assert flags[with_stall.id]["stall"]["rgb"] == {"s": 1.5, "at_s": 1.0, "n": 1}
    assert flags[silent.id]["stall"]["tactile"]["s"] == pytest.approx(6.0, abs=0.01)


def test_frozen_camera(ds, pouring):
    row = craft(ds, pouring, "frozen", 30, frozen={"rgb": (1.0, 2.5)})
    short = craft(ds, pouring, "blink", 30, frozen={"rgb": (1.0, 1.5)})   # 0.5 s of one frame: not frozen
    flags = ensure_quality(ds, progress=False)
    assert flags[row.id]["frozen"] == {"rgb": {"frames": 45, "s": 1.467, "at_s": 1.0}}
    assert "frozen" not in flags[short.id]
    assert issues_of(ds)[row.id] == ["rgb frozen 1.5 s"]


def test_idle_stretch_from_the_specs_hold_action(ds, pouring):
    ids = lambda names: [pouring.action(n).id for n in names]   # noqa: E731
    idle = make_episode(ds, pouring, ids(["x+"] * 5 + ["hold"] * 45 + ["x-"] * 5), episode_id="idle", size=(32, 24),
                        rates={"rgb": 10.0, "tactile": 5.0, "audio": 10.0})
    brief = make_episode(ds, pouring, ids(["x+"] * 5 + ["hold"] * 20 + ["x-"] * 5), episode_id="brief",
                         size=(32, 24), rates={"rgb": 10.0, "tactile": 5.0, "audio": 10.0})
    flags = ensure_quality(ds, progress=False)
    assert flags[idle.id]["idle"] == {"s": 9.0, "at_s": 1.0, "steps": 45}
    assert "idle" not in flags[brief.id]                       # 4 s of holding still is part of pouring
    assert issues_of(ds)[idle.id] == ["idle 9.0 s"]


def test_recovered_episode(tmp_path, ds, pouring):
    with Dataset(tmp_path / "scratch", create=True) as scratch:
        src = craft(scratch, pouring, "salvaged", 60)
        data = scratch.path_of(src).read_bytes()
    cut = ds.episodes_dir / "salvaged.mcap.partial"
    cut.write_bytes(data[: len(data) // 2])                # the writer died half-way
    r = recover(cut)
    row = ds.register(r.output)
    assert row.recording_status == "recovered"
    flags = ensure_quality(ds, progress=False)
    assert flags[row.id]["recovered"] == {"damaged_chunks": 0}
    assert issues_of(ds)[row.id][0] == "recovered"


# ---------------------------------------------------------------- dataset-relative

def test_unusual_length_for_its_task(ds, pouring):
    peg = load_task("peg_insertion")
    steps = {"p0": 20, "p1": 21, "p2": 20, "p3": 22, "p4": 21, "p5": 20, "long": 60, "short": 5}
    for eid, n in steps.items():
        make_episode(ds, peg, [0, 1] * (n // 2) + [0] * (n % 2), episode_id=eid, size=(16, 12),
                     rates={"rgb": 5.0, "depth": 5.0, "tactile": 5.0})
    for eid, n in (("pour-a", 20), ("pour-b", 80)):        # two pouring episodes: too few to judge lengths
        make_episode(ds, pouring, [0, 1] * (n // 2), episode_id=eid, size=(16, 12),
                     rates={"rgb": 5.0, "tactile": 5.0, "audio": 5.0})
    table = quality_table(ds)
    flagged = {eid for eid, q in table.items() if "length" in q.raised}
    assert flagged == {"long", "short"}
    d = np.array([ds.catalog.episode(e).duration_s for e in steps])
    med = np.median(d)
    scale = max(1.4826 * np.median(np.abs(d - med)), 0.05 * med)
    z = (ds.catalog.episode("long").duration_s - med) / scale
    assert table["long"].flags["length"]["z"] == round(z, 1) and z > 30
    assert table["long"].issues == [f"long for its task (z={z:.1f})"]
    assert table["short"].issues[0].startswith("short for its task (z=-")
    assert list(table)[:2] == ["long", "short"]


def test_boundaries_are_the_first_step_past_each_stage():
    assert list(boundaries([0, 0, 1, 1, 1, 2, 3], 4)) == [2, 5, 6]
    assert list(boundaries([0] * 3 + [2] * 3, 4)) == [3, 3, 6]     # a skipped stage; a stage never reached


def test_label_sources_that_disagree(ds, pouring):
    truth = [0] * 10 + [1] * 10 + [2] * 10 + [3] * 10
    for eid in ("a", "b"):
        make_episode(ds, pouring, [0, 1] * 20, truth=truth, episode_id=eid, size=(16, 12),
                     rates={"rgb": 5.0, "tactile": 5.0, "audio": 5.0})
    cat = ds.catalog
    cat.add_revision("a", [0] * 10 + [1] * 22 + [2] * 0 + [3] * 8, "rule", "rules")   # boundary 1: 20 -> 32
    cat.add_revision("b", [0] * 12 + [1] * 9 + [2] * 9 + [3] * 10, "rule", "rules")   # at most 2 steps off
    table = quality_table(ds)
    assert table["a"].flags["labels"] == {"steps": 12, "sources": ["rule", "truth"]}
    assert table["a"].issues == ["labels disagree by 12 steps (rule vs truth)"]
    assert "labels" not in table["b"].raised
    # from the newest revision of each source: a corrected rule revision and a disagreeing llm one
    cat.add_revision("a", [0] * 11 + [1] * 10 + [2] * 9 + [3] * 10, "rule", "rules")
    cat.add_revision("b", [0] * 5 + [1] * 15 + [2] * 10 + [3] * 10, "llm", "model")   # 7 from rule, 5 from truth
    table = quality_table(ds)
    assert "labels" not in table["a"].raised
    assert table["b"].issues == ["labels disagree by 7 steps (llm vs rule)"]
    assert list(table) == ["b", "a"]


# ---------------------------------------------------------------- stored once, journaled, unreadable files

def test_flags_are_stored_once_journaled_and_survive_rebuild(ds, pouring, monkeypatch):
    for k in range(3):
        craft(ds, pouring, f"e{k}", 20, skip={"rgb": (lambda k_: lambda i, t: i == 10 + k_)(k)})
    spy = Spy(monkeypatch)
    first = ensure_quality(ds, progress=False)
    assert sorted(spy.calls) == ["e0.mcap", "e1.mcap", "e2.mcap"]
    assert all(f["dropped"] == {"rgb": 1} for f in first.values())
    lines = [json.loads(x) for x in (ds.root / "journal.jsonl").read_text().splitlines()]
    assert [x["op"] for x in lines].count("quality") == 1        # one batch, one journal line

    assert ensure_quality(ds, progress=False) == first and len(spy.opened) == 3   # no file opened again
    for name in ("catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm"):
        (ds.root / name).unlink(missing_ok=True)
    ds.rebuild()
    assert ds.catalog.quality() == first
    assert ensure_quality(ds, progress=False) == first and len(spy.opened) == 3
    assert all(q.issues == ["1 dropped rgb frame"] for q in quality_table(ds).values())


def test_missing_and_unreadable_files_are_flagged_and_retried_once_changed(ds, pouring, monkeypatch):
    good, gone, garbled = (craft(ds, pouring, n, 20) for n in ("good", "gone", "garbled"))
    data = ds.path_of(garbled).read_bytes()
    ds.path_of(gone).rename(ds.root / "gone.mcap.away")
    ds.path_of(garbled).write_bytes(b"not an mcap file")
    spy = Spy(monkeypatch)
    flags = ensure_quality(ds, progress=False)
    assert "cannot open" in flags[gone.id]["unreadable"] and "gone.mcap" in flags[gone.id]["unreadable"]
    assert "not an MCAP file" in flags[garbled.id]["unreadable"]
    table = quality_table(ds)
    assert list(table)[2] == good.id and table[gone.id].score >= 100
    assert table[garbled.id].issues == [f"unreadable: {ds.path_of(garbled)}: not an MCAP file"]
    assert sorted(spy.opened) == ["garbled.mcap", "gone.mcap", "good.mcap"] and spy.calls == ["good.mcap"]
    ensure_quality(ds, progress=False)
    assert len(spy.opened) == 3                                 # unchanged files are not tried again
    ds.path_of(garbled).write_bytes(data)                       # restored from a backup
    flags = ensure_quality(ds, progress=False)
    assert spy.opened[3:] == ["garbled.mcap"] and quality.raised(flags[garbled.id]) == []
    assert "unreadable" in flags[gone.id]


# ---------------------------------------------------------------- msbot info

def test_msbot_info_shows_flags_worst_first_sorts_and_filters(ds, pouring, capsys):
    ids = lambda names: [pouring.action(n).id for n in names]   # noqa: E731
    craft(ds, pouring, "clean", 30)
    craft(ds, pouring, "stalled", 25, skip={"tactile": lambda k, t: 1.0 < t < 2.5})
    craft(ds, pouring, "dropping", 20, skip={"rgb": lambda k, t: k in (5, 6, 30)})
    make_episode(ds, pouring, ids(["x+"] * 2 + ["hold"] * 50 + ["x-"] * 2), episode_id="idle", size=(16, 12),
                 rates={"rgb": 5.0, "tactile": 5.0, "audio": 5.0})
    root = str(ds.root)
    ds.close()

    def info(*args):
        rc = main(["info", root, *args])
        out, err = capsys.readouterr()
        return rc, out, err

    rc, out, err = info("--json")
    assert rc == 0, err
    doc = json.loads(out)
    order = [r["id"] for r in doc["episodes"]]
    assert order == ["stalled", "idle", "dropping", "clean"]
    scores = [r["quality"]["score"] for r in doc["episodes"]]
    assert scores == sorted(scores, reverse=True) and scores[-1] == 0
    by_id = {r["id"]: r["quality"] for r in doc["episodes"]}
    assert by_id["stalled"]["issues"] == ["stall 1.5 s in tactile"] and by_id["stalled"]["flags"] == ["stall"]
    assert by_id["dropping"]["issues"] == ["3 dropped rgb frames"]
    assert by_id["idle"]["details"]["idle"]["s"] == 10.0

    rc, out, _ = info("--json", "--sort", "duration")
    assert [r["id"] for r in json.loads(out)["episodes"]] == ["idle", "clean", "stalled", "dropping"]
    rc, out, _ = info("--json", "--sort", "recorded")
    with Dataset(root) as again:
        assert [r["id"] for r in json.loads(out)["episodes"]] == [r.id for r in again.catalog.episodes()]
    rc, out, _ = info("--json", "--flag", "idle")
    doc = json.loads(out)
    assert [r["id"] for r in doc["episodes"]] == ["idle"] and doc["count"] == 1 and doc["total"] == 4

    rc, out, err = info()
    assert rc == 0 and "issues" in out and "score" in out
    lines = out.splitlines()
    row = {eid: next(i for i, line in enumerate(lines) if f" {eid} " in line) for eid in order}
    assert row["stalled"] < row["idle"] < row["dropping"] < row["clean"]
    assert "stall 1.5 s in tactile" in lines[row["stalled"]] and "idle 10.0 s" in lines[row["idle"]]
    rc, out, err = info("--flag", "stall")
    assert rc == 0 and "stalled" in out and "dropping" not in out and "1 of 4 episodes flagged stall" in out

    rc, out, err = info("--flag", "wobbly")
    assert rc == 2 and out == "" and err.count("\n") == 1 and "--flag 'wobbly'" in err and "stall" in err


# ---------------------------------------------------------------- speed of the viewer's episode list

def test_quality_table_of_300_stored_episodes_takes_well_under_a_second(ds, pouring):
    truth = [0] * 40 + [1] * 40 + [2] * 40 + [3] * 30
    first = make_episode(ds, pouring, [0, 1] * 75, truth=truth, episode_id="e000", size=(16, 12),
                         rates={"rgb": 5.0, "tactile": 5.0, "audio": 5.0})
    base = {c: getattr(first, c) for c in ("task", "parameters", "n_steps", "num_stages", "path", "checksum",
                                           "recorded_at", "operator", "robot", "recording_status")}
    stored = ensure_quality(ds, progress=False)
    rng = np.random.default_rng(0)
    with ds.catalog.batch():
        for k in range(1, 300):      # 300 catalog rows (the same file under other ids), lengths spread out
            ds.catalog.register({**base, "id": f"e{k:03d}", "duration_s": float(30 + rng.normal(0, 2))})
        for k in range(300):
            shift = int(rng.integers(-6, 7))
            ds.catalog.add_revision(f"e{k:03d}", truth[shift:] + [3] * shift if shift >= 0 else
                                    [0] * -shift + truth[:shift], "rule", "rules")
            ds.catalog.add_revision(f"e{k:03d}", truth, "llm", "model")
    ds.catalog.set_quality({f"e{k:03d}": stored["e000"] for k in range(1, 300)})
    quality._BOUNDS.clear()                                      # as the viewer's first call after it starts
    t0 = time.perf_counter()
    table = quality_table(ds)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    quality_table(ds)
    warm = time.perf_counter() - t0
    print(f"quality_table, 300 episodes: {cold * 1000:.0f} ms cold, {warm * 1000:.0f} ms warm")
    assert len(table) == 300 and cold < 0.5 and warm < 0.5
    assert any("labels" in q.raised for q in table.values())   # the table did the real work


# ---------------------------------------------------------------- any robot: continuous actions, imported video

SO101 = "tests/data/specs/so101_pick.toml"
ENCODERS = {"h265": ("libx265", {"x265-params": "bframes=0:log-level=error"}),      # what importers remux
            "av1": ("libsvtav1", {"g": "2", "crf": "30", "preset": "10"}),          # lerobot's settings
            "vp9": ("libvpx-vp9", {"g": "2"})}


def encoded_elsewhere(codec, frames):
    """Access units and keyframe flags of RGB frames encoded by another encoder (as an import keeps them)."""
    from fractions import Fraction

    import av
    name, opts = ENCODERS[codec]
    ctx = av.CodecContext.create(name, "w")
    ctx.width, ctx.height, ctx.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
    ctx.time_base, ctx.framerate, ctx.options = Fraction(1, 30), Fraction(30), opts
    packets = []
    for i, img in enumerate(frames):
        f = av.VideoFrame.from_ndarray(img, format="rgb24")
        f.pts = i
        packets += ctx.encode(f)
    packets += ctx.encode(None)
    return [(bytes(p), bool(p.is_keyframe)) for p in packets]


def imported(ds, spec, eid, codec, frozen, seconds=4.0):
    """A continuous-action episode whose /front camera holds video encoded elsewhere, frozen over `frozen` (s);
    the rest of the time a live camera: the scene moves a little and every frame has sensor noise."""
    from collector.format.codecs import PassThrough
    rng = np.random.default_rng(1)
    scene = rng.integers(0, 255, (8, 8, 3)).repeat(8, 0).repeat(8, 1).astype(np.int16)
    n = int(seconds * 30)
    frames = []
    for k in range(n):
        still = frozen[0] <= k / 30 < frozen[1]
        img = scene if still else np.roll(scene, k // 10, 1) + rng.integers(-3, 4, scene.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    units = encoded_elsewhere(codec, frames)
    assert len(units) == n
    path = ds.episodes_dir / f"{eid}.mcap"
    w = EpisodeWriter(path, episode_meta(spec, {}, eid, "test", "imported", {"front": {"rate_hz": 30.0}}))
    enc = PassThrough(codec, (64, 64), [k for k, (_, key) in enumerate(units) if key], n)
    w.declare("front", enc)
    w.name_vectors(spec)
    for k, (unit, _) in enumerate(units):
        ns = int(k * 1e9 / 30)
        w.write("front", ns, enc.message(unit, ns, "front"), ns, "image")
        w.write_json("action", ns, {"step": k, "values": [float(k)] * spec.action_vector.size})
    w.close({"status": "imported", "steps": n})
    return ds.register(path)


@pytest.mark.parametrize("codec", sorted(ENCODERS))
def test_frozen_frames_of_video_encoded_elsewhere(ds, codec):
    spec = load_task(SO101)
    row = imported(ds, spec, f"frozen-{codec}", codec, frozen=(1.0, 2.5))
    live = imported(ds, spec, f"live-{codec}", codec, frozen=(9.0, 9.0))
    flags = ensure_quality(ds, progress=False)
    got = flags[row.id]["frozen"]["front"]
    assert set(flags[row.id]["frozen"]) == {"front"} and 40 <= got["frames"] <= 46, got
    assert got["at_s"] == pytest.approx(1.0, abs=0.07) and got["s"] == pytest.approx(1.45, abs=0.1)
    assert "frozen" not in flags[live.id]                      # sensor noise is no freeze, whatever the sizes


def test_idle_stretch_of_a_continuous_action_vector(ds):
    spec = load_task(SO101)                                      # 6 joints (deg, gripper percent), 30 Hz
    rng = np.random.default_rng(0)
    t = np.arange(300) / 30.0
    reach = 40 * np.sin(np.minimum(t, 2.0)[:, None] + np.arange(6))        # moves for 2 s, then holds
    held = reach + rng.normal(0, 0.1, reach.shape)                          # servo noise while held
    moving = held.copy()
    moving[200:, 0] += np.linspace(0, 30, 100)                               # the pan joint moves again at 6.67 s
    rates = {"front": 5.0, "wrist": 5.0}
    idle = make_episode(ds, spec, held, episode_id="still", size=(32, 24), rates=rates)
    brief = make_episode(ds, spec, moving, episode_id="brief", size=(32, 24), rates=rates)
    flags = ensure_quality(ds, progress=False)
    assert flags[idle.id]["idle"]["steps"] >= 235 and flags[idle.id]["idle"]["at_s"] <= 2.2, flags[idle.id]
    assert "idle" not in flags[brief.id]                         # 4.7 s still: under IDLE_S
    assert issues_of(ds)[idle.id] == [f"idle {flags[idle.id]['idle']['s']:.1f} s"]
    # a velocity vector is idle where it is near 0, not where it stays the same
    text = open(SO101).read().replace('mode = "position"', 'mode = "velocity"').replace('"deg"', '"deg/s"')
    vspec = parse_task(text, "velocity.toml")
    cruise = np.full((300, 6), 20.0)
    cruise[100:] = rng.normal(0, 0.05, (200, 6))                            # stops at 3.33 s
    row = make_episode(ds, vspec, cruise, episode_id="velocity", size=(32, 24), rates=rates)
    got = ensure_quality(ds, progress=False)[row.id]["idle"]
    assert got == {"s": pytest.approx(6.667, abs=0.01), "at_s": pytest.approx(3.333, abs=0.01), "steps": 200}


def test_streams_an_import_lacks_are_missing_not_stalls(tmp_path):
    """An episode without a camera its spec names (an import with --skip-missing-video) and a take whose index
    lists frames its folder lacks (the MS-Bot code's sample ships frame 0 only) say what is missing."""
    src = tmp_path / "src"
    shutil.copytree(ROOT / "tests/data/lerobot-v21-lerobot-0.3.3-so101", src)
    (src / "videos/chunk-000/observation.images.wrist/episode_000001.mp4").unlink()
    assert main(["import", "lerobot", str(src), str(tmp_path / "lr"), "--skip-missing-video"]) == 0
    with Dataset(tmp_path / "lr") as d:
        flags = ensure_quality(d, progress=False)
        assert flags["src-000001"]["missing"] == {"wrist": {"frames": 0, "of": 0}}
        assert "wrist" not in flags["src-000001"].get("stall", {}) and "missing" not in flags["src-000000"]
        assert "no wrist" in quality_table(d)["src-000001"].issues
    take = tmp_path / "take"
    assert main(["import", "msbot-code", str(ROOT / "tests/data/msbot-code/data/pour/120-40-1"), str(take)]) == 0
    with Dataset(take) as d:
        flags = ensure_quality(d, progress=False)["msbot-pour-120-40-1"]
        assert flags["missing"] == {"audio": {"frames": 0, "of": 0}, "rgb": {"frames": 2257, "of": 2258},
                                    "tactile": {"frames": 1221, "of": 1222}}
        assert not flags.get("stall")   # nor is the code's pre-roll before the first step a stall of the steps
        assert quality_table(d)["msbot-pour-120-40-1"].issues[:3] == [
            "no audio", "rgb lacks 2257 of 2258 frames", "tactile lacks 1221 of 1222 frames"]
