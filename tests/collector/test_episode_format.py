"""The MCAP episode format: round trips, indexed window reads, recovery of files whose writer died."""
import json
import subprocess
import sys

import numpy as np
import pytest

from collector import Episode, EpisodeError, EpisodeWriter, recover
from collector.format.episode import PARTIAL, encode_audio, encode_depth, encode_image, encode_log, encode_pose
from collector.record.synthetic import SyntheticSource, write_synthetic

MSBOT = [sys.executable, "-m", "collector.cli"]


def run_msbot(*args):
    return subprocess.run([*MSBOT, *map(str, args)], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    path = tmp_path_factory.mktemp("io") / "ep.mcap"
    w = EpisodeWriter(path, {"episode_id": "syn", "task": "synthetic"})
    write_synthetic(w, 6.0, source=SyntheticSource(pool=3))
    w.close({"steps": 30})
    return path


def test_every_stream_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:48, 0:64]
    rgb = np.stack([xx * 4, yy * 5, 255 - xx * 3], -1).astype(np.uint8)    # smooth content, as cameras see
    rgb[:, :32] = (200, 30, 90)
    depth = rng.integers(0, 65535, (48, 64), dtype=np.uint16)     # values far above 255: no uint8 wrap (fault 2.2)
    pcm = rng.integers(-32768, 32767, 2205, dtype=np.int16)
    pose = np.array([0.1234, -0.5, 0.75, 0.3])
    path = tmp_path / "rt.mcap"
    w = EpisodeWriter(path, {"episode_id": "rt", "task": "t", "parameters": {"a": 1}})
    w.write("rgb", 1_000, encode_image(rgb, 900), 900)
    w.write("depth", 2_000, encode_depth(depth, 1_900), 1_900)
    w.write("audio", 3_000, encode_audio(pcm, 2_900, 44100), 2_900)
    w.write("pose", 4_000, encode_pose(pose, 3_900), 3_900)
    w.write_json("action", 5_000, {"step": 0, "action": 3, "name": "phi+", "key": "up"})
    w.write("log", 6_000, encode_log("hello", 6_000))
    w.close({"steps": 1})
    with Episode(path) as ep:
        assert ep.meta["parameters"] == {"a": 1} and ep.recording["status"] == "complete"
        got = {s: ep.read(s)[0] for s in ("rgb", "depth", "audio", "pose", "action", "log")}
        assert np.array_equal(got["depth"].value, depth) and got["depth"].value.dtype == np.uint16
        assert np.array_equal(got["audio"].value, pcm) and got["audio"].message.sample_rate == 44100
        assert np.allclose(got["pose"].value, pose)
        assert got["action"].value == {"step": 0, "action": 3, "name": "phi+", "key": "up"}
        assert got["log"].value == "hello"
        err = np.abs(got["rgb"].value.astype(int) - rgb.astype(int))
        assert got["rgb"].value.shape == rgb.shape and err[:, :24].max() <= 8 and err.mean() < 4   # JPEG tolerance
        assert (got["rgb"].t_ns, got["rgb"].stamp_ns) == (1_000, 900)    # capture time and the sensor's stamp
        assert {s.name: s.kind for s in ep.streams.values()}["depth"] == "depth"


def test_streams_counts_and_rates(synthetic):
    with Episode(synthetic) as ep:
        st = ep.streams
        assert st["rgb"].count == 180 and st["tactile"].count == 90 and st["action"].count == 30
        assert st["rgb"].rate_hz == pytest.approx(30, rel=1e-3) and st["pose"].rate_hz == pytest.approx(5, rel=1e-3)
        assert st["rgb"].schema == "foxglove.CompressedImage" and st["depth"].schema == "foxglove.RawImage"
        assert st["audio"].schema == "foxglove.RawAudio" and st["pose"].schema == "foxglove.PoseInFrame"
        t = ep.times("rgb")
        assert len(t) == 180 and np.all(np.diff(t.astype(np.int64)) > 0)


def test_window_read_touches_only_needed_chunks(synthetic, monkeypatch):
    with Episode(synthetic) as ep:
        chunks = ep._summary.chunk_indexes
        assert len(chunks) > 20, "the episode should span many chunks"
        touched = []
        real = Episode._chunk_records
        monkeypatch.setattr(Episode, "_chunk_records", lambda self, ci: touched.append(ci) or real(self, ci))
        start = ep.start_ns + 2_000_000_000
        win = ep.read_many(list(ep.streams), start, start + 1_000_000_000)
        needed = [c for c in chunks if c.message_end_time >= start and c.message_start_time < start + 1_000_000_000]
        assert len(touched) == len(needed) < len(chunks) / 3
        assert len(win["rgb"]) == 30 and len(win["tactile"]) == 15 and len(win["action"]) == 5
        assert all(start <= s.t_ns < start + 1_000_000_000 for v in win.values() for s in v)
        # the indexed read equals a full scan restricted to the window
        full = [s.t_ns for s in ep.read("rgb") if start <= s.t_ns < start + 1_000_000_000]
        assert [s.t_ns for s in win["rgb"]] == full


def test_control_step_view(synthetic):
    with Episode(synthetic) as ep:
        steps = list(ep.steps(window_s=1.0))
        assert len(steps) == 30
        s = steps[10]
        assert s.action["step"] == 10
        assert all(s.t_ns - 1_000_000_000 <= x.t_ns < s.t_ns for v in s.window.values() for x in v)
        assert len(s.window["rgb"]) == 30 and len(s.window["tactile"]) == 15


def test_cut_file_recovers_every_complete_chunk(synthetic, tmp_path):
    data = synthetic.read_bytes()
    with Episode(synthetic) as ep:
        chunks = ep._summary.chunk_indexes
        cut_chunk = chunks[len(chunks) // 2]
        cut = cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2     # in the middle of a chunk
        before = sum(1 for c in chunks if c.chunk_start_offset + c.chunk_length <= cut)
        expected = [s.t_ns for s in ep.read("rgb") if s.t_ns < cut_chunk.message_start_time]
    broken = tmp_path / f"ep.mcap{PARTIAL}"
    broken.write_bytes(data[:cut])
    with pytest.raises(EpisodeError, match="recover"):
        Episode(broken)
    r = recover(broken)
    assert broken.read_bytes() == data[:cut]          # the original is never modified
    assert r.output == tmp_path / "ep.mcap" and r.damaged_tail and r.chunks == before
    with Episode(r.output) as ep:
        assert [s.t_ns for s in ep.read("rgb")][:len(expected)] == expected
        assert ep.recording["status"] == "recovered" and ep.meta["episode_id"] == "syn"


def test_recover_file_of_another_writer(tmp_path):
    """A plain mcap-library file (not ours, unchunked, no metadata) cut short still recovers its messages."""
    from mcap.writer import Writer
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        sid = w.register_schema("S", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        for i in range(100):
            w.add_message(cid, i * 1000, json.dumps({"i": i}).encode(), i * 1000)
        w.finish()
    data = path.read_bytes()
    cut = tmp_path / "other-cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    r = run_msbot("recover", cut, "-o", tmp_path / "fixed.mcap")
    assert r.returncode == 0, r.stderr
    n = int(r.stdout.split()[1])
    assert 50 < n < 100
    with Episode(tmp_path / "fixed.mcap") as ep:
        assert [s.value["i"] for s in ep.read("x")] == list(range(n))


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n" + b"\x00" * 40, "truncated"])
def test_bad_files_give_one_line_and_exit_2(tmp_path, synthetic, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(synthetic.read_bytes()[:5000] if content == "truncated" else content)
    for args in (["info", bad], ["info", bad, "--json"], ["recover", bad, "-o", tmp_path / "out.mcap"]):
        r = run_msbot(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr and str(bad) in r.stderr
    (tmp_path / "out.mcap").unlink(missing_ok=True)


def test_missing_path_and_bad_dataset(tmp_path):
    r = run_msbot("info", tmp_path / "nope")
    assert r.returncode == 2 and "no such file" in r.stderr
    (tmp_path / "plain").mkdir()
    r = run_msbot("info", tmp_path / "plain")
    assert r.returncode == 2 and "not a dataset" in r.stderr


def test_info_describes_a_joint_space_robot(tmp_path, capsys):
    """Any robot's episode: its action and state vectors (sizes, names, units), cameras by any name with their
    encodings and frame sizes, a vector sensor; the dataset listing names each task's robot once."""
    from pathlib import Path

    from collector import Dataset, parse_task
    from collector.cli.app import main
    from collector.record.synthetic import make_episode
    text = Path("tests/data/specs/so101_pick.toml").read_text().replace(
        'modalities = ["front", "wrist"]', 'modalities = ["front", "wrist", "wrench"]') + \
        '\n[sensors.wrench]\nkind = "vector"\nnames = ["fx", "fy", "fz"]\nunits = "N"\n'
    spec = parse_task(text, "so101_wrench.toml")
    with Dataset(tmp_path / "ds", create=True) as ds:
        row = make_episode(ds, spec, np.zeros((12, 6)), size=(32, 24), encodings={"front": "h264"},
                           episode_id="arm-0")
        path = ds.path_of(row)
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    joints = list(spec.action_vector.names)
    assert info["streams"]["action"]["size"] == 6 and info["streams"]["action"]["names"] == joints
    assert info["streams"]["wrench"]["size"] == 3 and info["streams"]["wrench"]["names"] == ["fx", "fy", "fz"]
    assert info["action"] == {"kind": "vector", "size": 6, "names": joints, "units": ["deg"] * 5 + ["percent"],
                              "gripper": "gripper.pos", "mode": "position"}
    assert info["state"]["size"] == 6 and info["state"]["names"] == joints
    assert info["cameras"]["front"]["encoding"].startswith("h264") and info["cameras"]["wrist"]["encoding"].startswith("jpeg")
    assert info["cameras"]["front"]["size"] == [32, 24] == info["cameras"]["wrist"]["size"]
    assert main(["info", str(path)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "action: a vector of 6 (position): shoulder_pan.pos," in out and "gripper.pos [percent]" in out
    assert "cameras: front (image, h264" in out and "wrist (image, jpeg:quality=90, 32x24)" in out
    assert "wrench: a vector of 3: fx, fy, fz" in out
    assert main(["info", str(tmp_path / "ds"), "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert listing["tasks"]["so101_pick"]["action"]["names"] == joints
    assert listing["episodes"][0]["streams"]["state"]["names"] == joints
    assert main(["info", str(tmp_path / "ds")]) == 0
    listing_text = " ".join(capsys.readouterr().out.split())
    assert "task so101_pick:" in listing_text and "action: a vector of 6" in listing_text
