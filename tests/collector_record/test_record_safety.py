"""Data safety of the recorder: kill -9, a full disk (RLIMIT_FSIZE), and sensors that stall or die."""
import os
import signal
import subprocess
import time

from record_testkit import MSBOT, RIGHT

from collector import Dataset, Episode, load_task
from collector.format.dataset import checksum
from collector.record.devices.base import Frame
from collector.record.devices.synthetic import SyntheticRobot
from collector.record.recorder import Session

SYNTH = ("--robot", "synthetic", "--teleop", "keyboard", "--task", "pouring")


def test_kill_9_loses_at_most_about_a_second_and_collect_recovers(tmp_path, terminal):
    root = tmp_path / "ds"
    t = terminal(root, *SYNTH, "--episodes", "1")
    t.start_take()
    t.hold(RIGHT, 2.5)
    killed_ns = time.time_ns()
    os.kill(t.pid, signal.SIGKILL)
    t.wait()
    partial = list((root / "episodes").glob("*.mcap.partial"))
    assert len(partial) == 1
    out = subprocess.run([MSBOT, "recover", str(partial[0]), "-o", str(tmp_path / "r.mcap")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    with Episode(tmp_path / "r.mcap") as ep:
        assert ep.recording["status"] == "recovered"
        for name in ("rgb", "audio", "tactile", "pose", "action"):
            last = int(ep.times(name)[-1])
            assert killed_ns - last < 1.2e9, (name, (killed_ns - last) / 1e9)
        assert "x+" in [ep.spec.action(int(a)).name for a in ep.actions()]
        for name in ("rgb", "tactile"):   # video cut mid-GOP by the kill: every frame still decodes, the last too
            assert ep.encoding(name).startswith("h264")
            frames = ep.read(name)
            assert all(f.decode().ndim == 3 for f in frames[-40:])

    # the next `msbot collect` finds the unfinished file and (with --recover) registers it before recording
    t = terminal(root, *SYNTH, "--recover")
    t.wait_for(b"ready")
    t.send(b"q")
    assert t.wait() == 0
    assert b"recovered" in t.out
    with Dataset(root) as ds:
        rows = ds.catalog.episodes()
        assert [r.recording_status for r in rows] == ["recovered"] and rows[0].n_steps >= 8
        assert not ds.unfinished()


def test_full_disk_gives_one_clear_error_and_keeps_earlier_episodes(tmp_path, terminal):
    root = tmp_path / "ds"
    t = terminal(root, *SYNTH, "--episodes", "1")
    t.start_take()
    t.pump(1.0)
    t.send(b"\r")
    assert t.wait() == 0
    with Dataset(root) as ds:
        (first,) = ds.catalog.episodes()
        first_sum = first.checksum
    # a file size limit below one second of these streams: the next episode's file hits it
    t = terminal(root, *SYNTH, "--episodes", "2", fsize=1_500_000)
    t.start_take()
    code = t.wait(timeout=20)
    assert code == 2, t.out[-1500:]
    errors = [line for line in t.out.decode(errors="replace").splitlines() if "msbot: error:" in line]
    assert len(errors) == 1 and "file size limit" in errors[0] and "earlier episodes are intact" in errors[0]
    assert "Traceback" not in t.out.decode(errors="replace")
    with Dataset(root) as ds:
        rows = ds.catalog.episodes()
        assert [r.id for r in rows] == [first.id]
        assert checksum(ds.path_of(rows[0])) == first_sum
        with ds.open(first.id) as ep:
            assert ep.recording["status"] == "complete"


def test_refuses_an_unwritable_directory(tmp_path):
    root = tmp_path / "ds"
    (root / "episodes").mkdir(parents=True)
    os.chmod(root / "episodes", 0o500)
    try:
        if os.access(root / "episodes", os.W_OK):      # running as root: permissions do not bind
            return
        out = subprocess.run([MSBOT, "collect", str(root), "--teleop", "scripted"], capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 2 and out.stderr.startswith("msbot: error:") and "not writable" in out.stderr
    finally:
        os.chmod(root / "episodes", 0o700)


class FaultySensor:
    """A tactile camera that stalls for a while, or an audio device that dies."""

    def __init__(self, name, kind, rate_hz, stall=None, die_at=None):
        self.name, self.kind, self.rate_hz, self.stall, self.die_at = name, kind, rate_hz, stall, die_at
        self.n = 0

    def connect(self, clock):
        self.clock, self.t0 = clock, time.monotonic()

    def read(self):
        time.sleep(1 / self.rate_hz)
        age = time.monotonic() - self.t0
        if self.die_at is not None and age > self.die_at:
            raise OSError("device unplugged")
        if self.stall and self.stall[0] < age < self.stall[1]:
            time.sleep(self.stall[1] - age)
        self.n += 1
        import numpy as np
        value = np.zeros((60, 80, 3), np.uint8) if self.kind == "image" else np.zeros(441, np.int16)
        return Frame(value, self.clock.now_ns(), seq=self.n)

    def disconnect(self):
        pass

    def describe(self):
        return {"rate_hz": self.rate_hz, "shape": [60, 80, 3]} | ({"chunks_per_s": 100} if self.kind == "audio" else {})


def test_stalling_and_dying_sensors_are_reported_and_the_episode_kept(tmp_path):
    spec = load_task("pouring")
    params = spec.resolve_params({})
    notices = []
    with Dataset(tmp_path / "ds", create=True) as ds:
        robot = SyntheticRobot(spec, realtime=True, modalities=())
        sensors = [FaultySensor("tactile", "image", 15.0, stall=(0.6, 2.4)),
                   FaultySensor("audio", "audio", 44100.0 / 441 * 441, die_at=1.0)]
        sensors[1].rate_hz = 44100.0
        with Session(ds, spec, params, robot, "tester", "keyboard", extra_sensors=sensors,
                     on_notice=notices.append) as session:
            take = session.begin()
            end = time.monotonic() + 3.4
            while time.monotonic() < end:
                take.step(spec.hold)
                time.sleep(0.2)
            row = take.save()
        assert row.recording_status == "complete-with-stalls"
        with ds.open(row.id) as ep:
            rec = ep.recording
            assert rec["stalled"] == ["audio", "tactile"]
            reasons = {s["stream"]: s for s in rec["stalls"]}
            assert "unplugged" in reasons["audio"]["reason"] and reasons["tactile"]["end_ns"] is not None
            logs = [s.value for s in ep.read("log")]
            assert any("tactile stalled" in m for m in logs) and any("tactile resumed" in m for m in logs)
            assert any("audio died" in m for m in logs)
            t = ep.times("tactile")
            assert ep.streams["tactile"].count > 15 and (t[-1] - t[0]) / 1e9 > 2.5   # kept before and after
    assert any("stalled" in n for n in notices) and any("died" in n for n in notices)


RESERVE = """
import sys, time
sys.path.insert(0, {root!r})
from collector import Dataset
ds = Dataset({ds!r})
while time.time() < {at}:
    pass
print(",".join(ds.new_episode_path("pouring")[0] for _ in range(5)))
"""


def test_racing_recorders_never_share_an_episode_name_and_a_live_file_is_not_unfinished(tmp_path):
    """Two processes take names in one dataset at the same instant (the names carry only the second): every name
    is distinct, since each is reserved by creating its partial file exclusively. A file a live writer holds is not
    offered for recovery; once its writer dies without finishing it, it is."""
    import sys
    from pathlib import Path

    from collector.format.episode import EpisodeWriter
    root = str(Path(__file__).resolve().parents[2])
    with Dataset(tmp_path / "ds", create=True):
        pass
    at = time.time() + 1.5
    code = RESERVE.format(root=root, ds=str(tmp_path / "ds"), at=at)
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) for _ in range(3)]
    names = [n for p in procs for n in p.communicate(timeout=60)[0].strip().split(",")]
    assert len(names) == 15 and len(set(names)) == 15
    with Dataset(tmp_path / "ds") as ds:
        empty = ds.unfinished()   # the reservations nobody wrote: dead, empty
        assert len(empty) == 15 and all(f.stat().st_size == 0 for f in empty)
        eid, path = ds.new_episode_path("pouring")
        w = EpisodeWriter(path, {"episode_id": eid})
        live = path.with_name(path.name + ".partial")
        assert live.stat().st_size > 0 and live not in ds.unfinished()
        w._file.close()   # the writer dies without finishing: its lock goes with it
        assert live in ds.unfinished()
