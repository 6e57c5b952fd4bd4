"""Per-stream encodings (collector/format/codecs.py) through the whole episode path: the recorder writes each image
and depth stream as configured, every reader decodes every encoding (window reads from the keyframe before them,
whole-stream reads in order, nearest-frame reads), frames stay within their fidelity bound, and a bad choice is one
line."""
import numpy as np
import pytest

import sim
from collector import Dataset, Episode, load_task
from collector.errors import UserError
from collector.format.codecs import choose, is_keyframe, parse_encoding, StoredLook
from collector.format.episode import EpisodeWriter
from collector.format.codecs import StreamEncoder
from collector.record.scripted import record_scripted

SMALL = {"rgb_size": (160, 120), "depth_size": (160, 120), "tactile_size": (100, 75)}   # odd tactile height


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return 10 * np.log10(255 ** 2 / max(mse, 1e-9))


def test_encodings_parse_and_bad_ones_name_the_field():
    e = parse_encoding("h264:crf=18", "image")
    assert (e.codec, e.opt("crf"), e.opt("gop_s")) == ("h264", 18, 1.0) and str(e) == "h264:crf=18,gop_s=1"
    assert parse_encoding("delta:step_mm=3").opt("step_mm") == 3 and str(parse_encoding("raw")) == "raw"
    chosen = choose({"rgb": "image", "tactile": "image", "depth": "depth", "audio": "audio"}, {"rgb": "jpeg"})
    assert {k: str(v) for k, v in chosen.items()} == {
        "rgb": "jpeg:quality=90", "tactile": "h264:crf=12,gop_s=1", "depth": "delta:step_mm=5"}
    for text, kind, needle in [("h265", None, "unknown encoding 'h265'"), ("h264:crf=60", None, "crf=60 is outside"),
                               ("h264:crf=2.5", None, "whole number"), ("h264:fast=1", None, "takes crf=, gop_s="),
                               ("h264:crf=x", None, "is not a number"), ("raw", "image", "encodes depth streams")]:
        with pytest.raises(UserError, match=needle) as e:
            parse_encoding(text, kind, "--encode rgb")
        assert str(e.value).startswith("--encode rgb: ") and "\n" not in str(e.value)
    with pytest.raises(UserError, match="no such stream"):
        choose({"rgb": "image"}, {"depth": "raw"})


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A scripted peg episode (rgb, depth, tactile) in the default encodings and one in today's JPEG/raw."""
    root = tmp_path_factory.mktemp("enc")
    spec = load_task("peg_insertion")
    out = {}
    with Dataset(root / "ds", create=True) as ds:
        for name, enc in [("new", None), ("old", {"rgb": "jpeg", "tactile": "jpeg", "depth": "raw"})]:
            row = record_scripted(ds, spec, spec.resolve_params({}), seed=3, sim_params={"sensors": SMALL},
                                  max_seconds=4, encodings=enc)
            out[name] = ds.path_of(row)
    return out


def test_recorder_writes_each_stream_as_configured(recorded):
    with Episode(recorded["new"]) as ep:
        assert ep.encoding("rgb") == "h264:crf=23,gop_s=1" and ep.encoding("tactile") == "h264:crf=12,gop_s=1"
        assert ep.encoding("depth") == "delta:step_mm=5"
        assert ep.streams["rgb"].schema == "foxglove.CompressedVideo"
        assert ep.streams["depth"].schema == "msbot.CompressedDepth"
        assert ep.meta["sensors"]["rgb"]["encoding"] == "h264:crf=23,gop_s=1"
        rgb = ep.read("rgb")
        keys = [k for k, s in enumerate(rgb) if is_keyframe(s.message.data)]
        assert keys == list(range(0, len(rgb), 30))          # a closed GOP every second (30 Hz)
        assert ep.read("tactile")[0].decode().shape == (75, 100, 3)   # padded to even sides, cropped back
    with Episode(recorded["old"]) as ep:
        assert (ep.encoding("rgb"), ep.encoding("depth")) == ("jpeg:quality=90", "raw")
        assert ep.streams["rgb"].schema == "foxglove.CompressedImage"
    new, old = (p.stat().st_size for p in (recorded["new"], recorded["old"]))
    assert new < old / 1.5, (new, old)   # small frames: depth, most of the bytes, gains least here


def test_window_and_nearest_reads_decode_from_the_keyframe_before_them(recorded):
    with Episode(recorded["new"]) as ep:
        whole = [s.decode() for s in ep.read("rgb")]          # in order: each frame decoded once
        times = ep.times("rgb")
        for i in (0, 29, 30, 47, 61, len(times) - 1):
            win = ep.read("rgb", int(times[i]), int(times[i]) + 500_000_000)
            assert win[0].t_ns == int(times[i])
            assert win[0].run.samples[0].t_ns == int(times[i - i % 30])   # read back to the keyframe, no further
            assert np.array_equal(win[0].value, whole[i]) and np.array_equal(win[-1].value, whole[i + len(win) - 1])
            near = ep.nearest("rgb", int(times[i]) + 1000)
            assert np.array_equal(near.value, whole[i])
        # backwards and skipping: every access still gives the frame the sequential decode gave
        run = ep.read("rgb", int(times[10]), int(times[-1]) + 1)
        for k in (50, 12, 44, 43, 70, 0):
            assert np.array_equal(run[k].decode(), whole[10 + k])


def test_frames_stay_within_their_fidelity_bound(tmp_path):
    env = sim.make("peg_insertion")   # full-size frames: the bound is stated for the cameras recorded
    obs, info, expert = env.reset(1), env.info(), env.expert(1)
    raw = {"rgb": [], "depth": []}
    while len(raw["rgb"]) < 60:
        for name in raw:
            raw[name] += [np.ascontiguousarray(x) for _, x in obs["samples"].get(name, [])]
        obs, _, term, trunc, info = env.step(env.move_for(expert.act(obs, info)))
    w = EpisodeWriter(tmp_path / "e.mcap", {"episode_id": "e", "task": "peg_insertion"})
    encs = {"rgb": StreamEncoder(parse_encoding("h264"), 30),
            "depth": StreamEncoder(parse_encoding("delta:step_mm=3"), 30),
            "exact": StreamEncoder(parse_encoding("delta"), 30)}
    for name, e in encs.items():
        w.declare(name, e)
    for k in range(60):
        t = k * 33_333_333
        w.write("rgb", t, encs["rgb"].encode(raw["rgb"][k], t, "rgb"), t, "image")
        for name in ("depth", "exact"):
            w.write(name, t, encs[name].encode(raw["depth"][k], t, name), t, "depth")
    w.close()
    look = StoredLook(parse_encoding("h264"))
    with Episode(tmp_path / "e.mcap") as ep:
        got = ep.read_many(["rgb", "depth", "exact"])
        assert min(psnr(s.value, r) for s, r in zip(got["rgb"], raw["rgb"])) >= 40.0
        err = max(int(np.abs(s.value.astype(int) - r).max()) for s, r in zip(got["depth"], raw["depth"]))
        assert err <= 1
        assert all(np.array_equal(s.value, r) for s, r in zip(got["exact"], raw["depth"]))
        # what a live policy sees stands for what it was trained on: the same codec, within a dB or two
        live = psnr(look(raw["rgb"][45]), raw["rgb"][45])
        assert abs(live - psnr(got["rgb"][45].value, raw["rgb"][45])) < 3.0 and live >= 40.0


def test_every_reader_reads_every_encoding(recorded, tmp_path):
    """Change points, the training set, the LeRobot frames and the Rerun export read new files as old ones."""
    from labeler.changepoint import sensor_features
    from viewer.rrd import export_rrd
    feats = {}
    for name, path in recorded.items():
        with Episode(path) as ep:
            x, cols = sensor_features(ep, ep.spec)
            feats[name] = (x, cols)
            assert x.shape[0] == len(ep.actions()) and np.isfinite(x).all()
        out = export_rrd(path, tmp_path / f"{name}.rrd")
        assert out["frames"] > 0
    assert feats["new"][1] == feats["old"][1]
    # the frame-change features agree between encodings (same scene, different codec noise)
    a, b = feats["new"][0], feats["old"][0]
    for j, c in enumerate(feats["new"][1]):
        if a[:, j].std() > 0 and b[:, j].std() > 0:
            assert np.corrcoef(a[:, j], b[:, j])[0, 1] > 0.6, c   # video smooths the static noise away


def test_live_frames_are_dropped_before_encoding_so_the_video_stays_whole(tmp_path, monkeypatch):
    """A writer slower than the camera: frames are dropped (counted), and every frame that reached the file
    decodes, because a frame is dropped before the encoder sees it, never after (a lost P-frame would break the
    rest of its GOP)."""
    import time
    from collector.record.devices.synthetic import SyntheticRobot
    from collector.record.recorder import RecorderConfig, Session
    spec = load_task("pouring")
    slow = EpisodeWriter.write

    def write(self, stream, *a, **k):
        if stream == "rgb":
            time.sleep(0.05)   # 20 frames/s of rgb at most, from a 30 Hz camera
        return slow(self, stream, *a, **k)

    monkeypatch.setattr(EpisodeWriter, "write", write)
    with Dataset(tmp_path / "ds", create=True) as ds:
        robot = SyntheticRobot(spec, realtime=True, modalities=("rgb",))
        with Session(ds, spec, spec.resolve_params({}), robot, "t", "t", check_space=False,
                     config=RecorderConfig(queue_seconds=0.2)) as session:
            take = session.begin()
            end = time.monotonic() + 2.5
            while time.monotonic() < end:
                take.step(spec.action("hold"))
                time.sleep(0.2)
            row = take.save()
        with Episode(ds.path_of(row)) as ep:
            assert ep.recording["dropped"]["rgb"] > 5
            frames = ep.read("rgb")
            assert len(frames) == ep.recording["frames"]["rgb"] > 20
            assert all(f.decode().shape == (480, 640, 3) for f in frames)


def test_rerun_shows_the_video_as_video(recorded, tmp_path):
    """Our Rerun export passes the h264 access units through as VideoStream samples (one per frame, verified by
    `rerun rrd verify`), and Rerun's own MCAP reader maps the episode's video channels to VideoStream too."""
    import subprocess
    import sys
    from pathlib import Path

    from rerun.chunk import McapReader, RrdReader

    from viewer.rrd import export_rrd
    out = tmp_path / "new.rrd"
    export_rrd(recorded["new"], out)
    lines = RrdReader(out).store().summary().splitlines()
    with Episode(recorded["new"]) as ep:
        for name in ("rgb", "tactile"):
            rows = sum(int(line.split("rows=")[1].split()[0]) for line in lines
                       if line.startswith(f"/streams/{name} ") and "static=False" in line)
            assert rows == ep.streams[name].count
            assert any("VideoStream:sample" in line for line in lines if line.startswith(f"/streams/{name} "))
    rerun = Path(sys.executable).with_name("rerun")
    v = subprocess.run([str(rerun), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stderr[-500:]
    components: dict[str, set] = {}
    for chunk in McapReader(recorded["new"]).stream():
        components.setdefault(str(chunk.entity_path), set()).update(f.name for f in chunk.to_record_batch().schema)
    assert {"VideoStream:sample", "VideoStream:codec"} <= components["/rgb"]
    assert "VideoStream:sample" in components["/tactile"]


def test_recovered_video_with_a_chunk_lost_decodes_again_from_the_next_keyframe(recorded, tmp_path):
    """A chunk damaged inside is skipped by `recover`: the video loses those frames, the GOP arithmetic no longer
    holds, and reads fall back to decoding from the stream's start; from the first keyframe after the gap every
    frame equals the original's."""
    from test_durability import damaged_copy

    from collector.format.episode import recover
    bad = tmp_path / "bad.mcap"
    damaged_copy(recorded["new"], bad, must_decompress=False, inner=True)   # a gap: frames kept on both sides
    rec = recover(bad, tmp_path / "fixed.mcap")
    assert rec.damaged_chunks == 1
    with Episode(recorded["new"]) as a, Episode(tmp_path / "fixed.mcap") as b:
        orig = {s.t_ns: s.decode() for s in a.read("rgb")}
        kept = b.read("rgb")
        assert 0 < len(kept) < len(orig)
        times = [s.t_ns for s in kept]
        gap = next(k for k in range(1, len(times)) if times[k] - times[k - 1] > 40_000_000)
        key = next(k for k in range(gap, len(kept)) if is_keyframe(kept[k].message.data))
        for s in kept[key:]:
            assert np.array_equal(s.decode(), orig[s.t_ns])
        # a window read after the gap, where i - i % gop is no longer a keyframe, still gives the right frames
        mid = kept[min(key + 7, len(kept) - 1)]
        win = b.read("rgb", mid.t_ns, mid.t_ns + 1)
        assert np.array_equal(win[0].value, orig[mid.t_ns])
        for s in kept[:gap]:
            s.decode()                     # before the gap: intact


def test_viewer_frames_of_a_video_episode_match_a_direct_decode(recorded):
    """The viewer keeps a second of video read ahead and continues its decoder; forward, backward and jumping, the
    frame it shows for a step is the frame a fresh read decodes."""
    from viewer.media import EpisodeMedia
    media = EpisodeMedia(recorded["new"])
    try:
        with Episode(recorded["new"]) as ep:
            whole = [s.decode() for s in ep.read("rgb")]
        for step in [0, 1, 2, 3, 9, 8, 4, 15, 16, 2, len(media.step_ns) - 1, 5]:
            i = media.frame_index("rgb", step)
            assert np.array_equal(media._frame("rgb", i, None), whole[i]), step
    finally:
        media.close()


def test_the_stored_look_of_imported_encodings():
    """A policy trained on imported episodes sees live frames as those episodes stored them: PNG (the MS-Bot code's
    frames) and video kept as encoded elsewhere pass unchanged; encodings of our own are imitated."""
    from collector.format.codecs import stored_look
    frame = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    for text in ("png", "av1", "h265", "vp9"):
        assert stored_look(text)(frame) is frame
    for text in ("jpeg", "h264", "h264:crf=23,gop_s=1"):
        out = stored_look(text)(frame)
        assert out.shape == frame.shape and not np.array_equal(out, frame)
