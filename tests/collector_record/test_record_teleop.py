"""Keyboard teleoperation through a real pseudo-terminal, against the simulator at wall-clock pace."""
from record_testkit import DOWN, LEFT, RIGHT

from collector import Dataset
from collector.record.teleop import KeyParser


def names(ds, row):
    with ds.open(row.id) as ep:
        return [ep.spec.action(int(a)).name for a in ep.actions()], ep.recording, ep.streams


def test_keyboard_session_hold_rerecord_and_stop(tmp_path, terminal):
    root = tmp_path / "ds"
    t = terminal(root, "--robot", "sim", "--teleop", "keyboard", "--task", "pouring", "--episodes", "3")
    t.start_take()                       # take 1 of episode 1: x+ ... then discarded
    t.hold(RIGHT, 0.8)
    t.send(b"r")
    t.start_take()                       # take 2 of episode 1: hold, x- held for 1 s, hold, saved with Enter
    t.pump(0.6)
    t.hold(LEFT, 1.0)
    t.pump(0.8)
    t.send(b"\r")
    t.start_take()                       # episode 2: phi- held, then q saves it and stops before episode 3
    t.hold(DOWN, 0.6)
    t.pump(0.3)
    t.send(b"q")
    assert t.wait() == 0, t.out[-1500:]
    assert b"2 episode(s) saved" in t.out, t.out[-1500:]
    with Dataset(root) as ds:
        rows = sorted(ds.catalog.episodes(), key=lambda r: r.recorded_at + r.id)
        assert len(rows) == 2
        first, rec, streams = names(ds, rows[0])
        second, _, _ = names(ds, rows[1])
        assert "x+" not in first + second          # the discarded take left nothing behind
        assert first[0] == "hold" and first[-1] == "hold"
        run = [a for a in first if a != "hold"]
        assert set(run) == {"x-"} and 3 <= len(run) <= 7, first   # ~1 s of a held key at 5 Hz
        i = first.index("x-")
        assert "hold" not in first[i:i + len(run)], first    # key repeat keeps the action going
        assert "phi-" in second and "x-" not in second
        assert rec["status"] == "complete" and sum(rec["dropped"].values()) == 0
        assert set(streams) >= {"rgb", "audio", "tactile", "pose", "action", "truth"}
        assert abs(streams["action"].rate_hz - 5.0) < 0.5 and abs(streams["rgb"].rate_hz - 30) < 1.5
        assert not list((root / "episodes").glob("*.partial"))
    assert b"episode 1 of 3" in t.out and b"free" in t.out and b"Hz" in t.out and b"Backspace/r" in t.out


def test_key_parser_sequences_and_lone_escape():
    p = KeyParser()
    assert p.feed(b"\x1b[A\x1b[Bq\r\x7fN") == ["up", "down", "q", "enter", "backspace", "n"]
    assert p.feed(b"\x1b") == [] and p.flush() == ["esc"]          # a lone Esc after the timeout
    assert p.feed(b"\x1b[") == [] and p.feed(b"D") == ["left"]     # a sequence split across reads
    assert p.feed(b"\x1bOC\x1b[5~\x1b[2;5Ax") == ["right", "pageup", "x"]   # unknown CSI skipped


def test_ctrl_c_finishes_and_registers_the_take(tmp_path, terminal):
    root = tmp_path / "ds"
    t = terminal(root, "--robot", "synthetic", "--teleop", "keyboard", "--episodes", "2")
    t.start_take()
    t.hold(LEFT, 0.8)
    t.send(b"\x03")                       # Ctrl-C: the terminal sends SIGINT
    assert t.wait() == 130
    with Dataset(root) as ds:
        (row,) = ds.catalog.episodes()
        assert row.recording_status == "interrupted" and row.n_steps >= 3
        assert not ds.unfinished()


def test_refuses_to_start_without_room_for_one_episode(tmp_path, monkeypatch):
    import shutil

    import pytest

    from collector import load_task
    from collector.record.devices.synthetic import SyntheticRobot
    from collector.record.recorder import DiskError, Session, bytes_per_second
    spec = load_task("peg_insertion")
    robot = SyntheticRobot(spec)
    rate = sum(bytes_per_second(s) for s in robot.sensors())
    assert 2e6 < rate < 2e7                      # rgb + depth + tactile at the paper's sizes: MB/s
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=int(rate * 100)))
    with Dataset(tmp_path / "ds", create=True) as ds, pytest.raises(DiskError, match="lower --max-seconds"):
        Session(ds, spec, spec.resolve_params({}), robot, "t", "keyboard", max_seconds=600)
