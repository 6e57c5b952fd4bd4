"""`msbot export lerobot`: the directory read back with pyarrow and PyAV and checked against the source episodes."""
import json
from fractions import Fraction

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.signal import resample_poly

from collector import Dataset

PREFER = ("human", "llm", "rule")


def export(msbot, src, out, *args):
    assert msbot(["export", "lerobot", src, out, "--labels", ",".join(PREFER), *args]) == 0
    return out


@pytest.fixture(scope="module")
def pour5(msbot, pouring_ds, tmp_path_factory):
    return export(msbot, pouring_ds, tmp_path_factory.mktemp("lr") / "pour5", "--split", "20/10")


@pytest.fixture(scope="module")
def pour30(msbot, pouring_ds, tmp_path_factory):
    return export(msbot, pouring_ds, tmp_path_factory.mktemp("lr") / "pour30", "--fps", "30", "--only-accepted")


@pytest.fixture(scope="module")
def peg5(msbot, peg_ds, tmp_path_factory):
    return export(msbot, peg_ds, tmp_path_factory.mktemp("lr") / "peg5", "--split", "1/0")


@pytest.fixture(scope="module")
def pour5_files(msbot, pouring_ds, tmp_path_factory):
    """The same export as pour5 with files so small that every episode starts new ones."""
    return export(msbot, pouring_ds, tmp_path_factory.mktemp("lr") / "pour5f", "--split", "20/10",
                  "--data-file-mb", "1e-6", "--video-file-mb", "1e-6")


def read(out):
    info = json.loads((out / "meta/info.json").read_text())
    files = sorted((out / "data").rglob("*.parquet"))   # chunk-XXX/file-YYY: path order is file order
    data = pa.concat_tables([pq.read_table(f) for f in files]).to_pydict()
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pylist()
    stats = json.loads((out / "meta/stats.json").read_text())
    return info, data, episodes, tasks, stats


def decode(path) -> dict[Fraction, np.ndarray]:
    """Every frame of a video by its presentation time (s)."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        gray = s.codec_context.pix_fmt == "gray12le"
        return {f.pts * s.time_base: f.to_ndarray(format="gray12le" if gray else "rgb24") for f in c.decode(s)}


def frame_times(ep, fps):
    t_act = ep.times("action").astype(np.int64)
    if fps == ep.spec.control_hz:
        return t_act
    end = t_act[-1] + 200_000_000
    return t_act[0] + np.round(np.arange(int((end - t_act[0]) * fps // 10**9)) * 1e9 / fps).astype(np.int64)


def before(samples, t, strict=True):
    """The latest sample strictly before t (at or before when not strict), else the first."""
    got = [s for s in samples if (s.t_ns < t if strict else s.t_ns <= t)]
    return got[-1] if got else samples[0]


def check_layout(out, src_root, fps, video_keys):
    info, data, episodes, tasks, stats = read(out)
    assert info["codebase_version"] == "v3.0" and info["fps"] == fps
    n = len(data["index"])
    assert info["total_frames"] == n == sum(e["length"] for e in episodes)
    assert info["total_episodes"] == len(episodes) and info["total_tasks"] == len(tasks)
    assert data["index"] == list(range(n))
    assert [e["episode_index"] for e in episodes] == list(range(len(episodes)))
    assert sorted({t["task_index"] for t in tasks}) == list(range(len(tasks)))
    assert set(data["task_index"]) <= {t["task_index"] for t in tasks}
    for k in video_keys:
        assert info["features"][k]["dtype"] == "video" and info["features"][k]["info"]["video.fps"] == fps
    for key in ("observation.stage", "action", "index"):
        assert stats[key]["count"] == [n]
    assert stats["index"]["max"] == [n - 1]
    # splits are ranges of episode indices agreeing with each episode's recorded split
    for name, rng in info["splits"].items():
        a, b = map(int, rng.split(":"))
        assert {e["msbot/split"] for e in episodes[a:b]} == {"train" if name == "train" else "val"}
    assert sum(int(r.split(":")[1]) - int(r.split(":")[0]) for r in info["splits"].values()) == len(episodes)

    videos = {}   # (key, chunk, file) -> decoded frames
    with Dataset(src_root) as ds:
        for e in episodes:
            # the episode's rows are in the data file its row names
            own = pq.read_table(out / info["data_path"].format(chunk_index=e["data/chunk_index"],
                                                               file_index=e["data/file_index"]))
            assert e["episode_index"] in set(own.column("episode_index").to_pylist())
            lo, hi = e["dataset_from_index"], e["dataset_to_index"]
            assert hi - lo == e["length"] and (lo == 0 or lo == episodes[e["episode_index"] - 1]["dataset_to_index"])
            rows = slice(lo, hi)
            assert set(data["episode_index"][rows]) == {e["episode_index"]}
            assert data["frame_index"][rows] == list(range(e["length"]))
            assert np.allclose(data["timestamp"][rows], np.arange(e["length"], dtype=np.float32) / fps)
            rev = ds.catalog.current(e["msbot/source_episode"], PREFER)
            assert e["msbot/label_revision"] == rev.id
            with ds.open(e["msbot/source_episode"]) as ep:
                T = frame_times(ep, fps)
                assert len(T) == e["length"]
                t_act = ep.times("action").astype(np.int64)
                step = np.searchsorted(t_act, T, side="right") - 1
                stage = np.asarray(rev.labels)[step]
                assert data["observation.stage"][rows] == stage.tolist()
                assert data["action.id"][rows] == ep.actions()[step].tolist()
                moves = np.array([ep.spec.action(int(i)).move() for i in ep.actions()[step]], np.float32)
                assert np.array_equal(np.array(data["action"][rows], np.float32), moves)
                poses = ep.read("pose")
                assert np.allclose(data["observation.state"][rows],
                                   [before(poses, t, strict=False).value for t in T], atol=1e-6)
                # the stage as subtask rows: one per segment, at its first frame's timestamp
                starts = [0] + [k for k in range(1, len(stage)) if stage[k] != stage[k - 1]]
                expect = [(ep.spec.stages[stage[k]], np.float32(k / fps)) for k in starts]
                for lang in data["language_persistent"][rows]:
                    assert [(r["content"], np.float32(r["timestamp"])) for r in lang] == expect
                    assert {r["style"] for r in lang} == {"subtask"}
                for k in video_keys:
                    stream = k.removeprefix("observation.images.")
                    t0, t1 = e[f"videos/{k}/from_timestamp"], e[f"videos/{k}/to_timestamp"]
                    assert t1 - t0 == pytest.approx(e["length"] / fps)
                    where = (k, e[f"videos/{k}/chunk_index"], e[f"videos/{k}/file_index"])
                    if where not in videos:
                        videos[where] = decode(out / info["video_path"].format(
                            video_key=k, chunk_index=where[1], file_index=where[2]))
                    samples = ep.read(stream)
                    for j, t in enumerate(T):
                        got = videos[where][Fraction(t0).limit_denominator(10**6) + Fraction(j, fps)]
                        src = before(samples, t).value
                        if src.ndim == 2:   # depth: lossless, millimetres
                            assert np.array_equal(got, src), (k, j)
                        else:
                            assert np.abs(got.astype(int) - src).mean() < 4, (k, j)
    return info, data, episodes


def test_lerobot_at_control_rate(pour5, pouring_ds):
    info, data, episodes = check_layout(pour5, pouring_ds, 5, ["observation.images.rgb",
                                                               "observation.images.tactile"])
    with Dataset(pouring_ds) as ds:
        rejected = {e.id for e in ds.catalog.episodes(status="rejected")}
    assert len(episodes) == 3 and not rejected & {e["msbot/source_episode"] for e in episodes}
    assert info["splits"] == {"train": "0:2", "validation": "2:3"}
    # the human revision wins over the rule one where it exists
    assert sorted(e["msbot/label_source"] for e in episodes) == ["human", "rule", "rule"]
    tasks = pq.read_table(pour5 / "meta/tasks.parquet")
    assert tasks.to_pylist()[0]["task"] == "pouring (initial_mass_g=90, target_mass_g=40)"
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]


def test_audio_windows_tile_the_resampled_signal(pour5, pouring_ds):
    info, data, episodes, _, _ = read(pour5)
    n = info["features"]["observation.audio"]["shape"][0]
    assert n == 3200 and info["msbot"]["audio"]["sample_rate"] == 16000
    with Dataset(pouring_ds) as ds, ds.open(episodes[0]["msbot/source_episode"]) as ep:
        chunks = ep.read("audio")
        assert chunks[0].t_ns == ep.times("action")[0]
        signal = resample_poly(np.concatenate([c.value for c in chunks]) / 32768.0, 160, 441)
    audio = np.array(data["observation.audio"][:episodes[0]["length"]])
    assert not audio[0].any()                          # nothing is heard before the first step
    for k in range(1, len(audio)):                     # step k hears the 0.2 s before its action, no more
        assert np.allclose(audio[k], signal[(k - 1) * n:k * n], atol=1e-5)


def test_lerobot_at_camera_rate_holds_the_action(pour30, pouring_ds):
    info, data, episodes = check_layout(pour30, pouring_ds, 30, ["observation.images.rgb",
                                                                 "observation.images.tactile"])
    assert len(episodes) == 2 and {e["msbot/split"] for e in episodes} <= {"train", "val"}
    for e in episodes:
        assert e["length"] == 6 * (e["length"] // 6)   # six camera frames per control step
        ids = data["action.id"][e["dataset_from_index"]:e["dataset_to_index"]]
        assert all(len(set(ids[k:k + 6])) == 1 for k in range(0, len(ids), 6))


def test_lerobot_depth_is_lossless_millimetres(peg5, peg_ds):
    info, _, episodes = check_layout(peg5, peg_ds, 5, ["observation.images.rgb", "observation.images.depth",
                                                       "observation.images.tactile"])
    depth = info["features"]["observation.images.depth"]
    assert depth["info"]["video.pix_fmt"] == "gray12le" and depth["info"]["video.is_depth_map"]
    assert "observation.audio" not in info["features"]
    assert info["splits"] == {"train": "0:2"}


def test_bad_input_exits_2_with_one_line(msbot, pour5, pouring_ds, tmp_path, capsys):
    capsys.readouterr()
    for argv in (["export", "lerobot", pouring_ds, pour5],                        # never overwrites
                 ["export", "lerobot", tmp_path / "nope", tmp_path / "o"],
                 ["export", "lerobot", pouring_ds, tmp_path / "o", "--labels", "gut"],
                 ["export", "lerobot", pouring_ds, tmp_path / "o", "--split", "2-1"],
                 ["export", "lerobot", pouring_ds, tmp_path / "o", "--fps", "0"],
                 ["export", "lerobot", pouring_ds, tmp_path / "o", "--video-file-mb", "0"],
                 ["export", "lerobot", pouring_ds, tmp_path / "o", "--task", "peg_insertion"]):
        assert msbot(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("msbot: error: ") and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.tmp").exists()


def test_lerobot_starts_new_files_at_episode_boundaries(pour5, pour5_files, pouring_ds):
    keys = ["observation.images.rgb", "observation.images.tactile"]
    info, data, episodes = check_layout(pour5_files, pouring_ds, 5, keys)
    n = len(episodes)
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in episodes] == [(0, i) for i in range(n)]
    for k in keys:
        assert [e[f"videos/{k}/file_index"] for e in episodes] == list(range(n))
        assert all(e[f"videos/{k}/from_timestamp"] == 0 for e in episodes)
        assert len(list((pour5_files / "videos" / k).rglob("*.mp4"))) == n
    assert info["data_files_size_in_mb"] == 1e-6
    _, whole, *_ = read(pour5)
    assert whole == data   # the same frames, only split into more files


# ---------------------------------------------------------------- what lerobot itself reads (fast checks of the
# facts bench/lerobot_check.py confirms with the real lerobot)

def test_language_column_as_lerobot_declares_it(pour5, msbot, pouring_ds, tmp_path):
    schema = pq.read_schema(sorted((pour5 / "data").rglob("*.parquet"))[0])
    row = schema.field("language_persistent").type.value_type
    assert not row.field("role").nullable and not row.field("timestamp").nullable
    assert row.field("timestamp").type == pa.float32()
    assert str(row.field("tool_calls").type.value_type) == "extension<arrow.json>"   # lerobot's list<json>
    plain = export(msbot, pouring_ds, tmp_path / "plain", "--no-language")           # for lerobot < 0.6
    info = json.loads((plain / "meta/info.json").read_text())
    data = pq.read_schema(sorted((plain / "data").rglob("*.parquet"))[0])
    assert "language_persistent" not in info["features"] and "language_persistent" not in data.names


def test_depth_video_is_what_lerobot_dequantises_exactly(peg5):
    info = json.loads((peg5 / "meta/info.json").read_text())["features"]["observation.images.depth"]["info"]
    assert info["is_depth_map"] and info["depth_unit"] == "mm" and info["video.use_log"] is False
    # lerobot's linear decoding: depth_min + code * (depth_max - depth_min) / 4095 metres = code millimetres
    assert (info["video.depth_max"] - info["video.depth_min"]) / 4095 == pytest.approx(0.001)
    path = next((peg5 / "videos" / "observation.images.depth").rglob("*.mp4"))
    frames = decode(path)
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        kinds = [(f.pts, f.key_frame, av.video.frame.PictureType(f.pict_type).name) for f in c.decode(s)]
        assert "B" not in {k for *_, k in kinds}                            # no B-frames
        keys = [pts for pts, key, _ in kinds if key]
        assert len(keys) >= len(kinds) // 2                                 # a keyframe every 2 frames
        for pts in keys:                                                    # closed GOPs: every seek is exact
            c.seek(pts, stream=s, backward=True, any_frame=False)
            first = next(c.decode(s))
            assert first.pts == pts
            assert np.array_equal(first.to_ndarray(format="gray12le"), frames[pts * s.time_base])


# ---------------------------------------------------------------- any robot: continuous action and state vectors

def test_lerobot_of_a_joint_space_robot(msbot, arm_ds, arm_spec, tmp_path):
    """At the control rate (30 Hz here) one frame per step: the action vector whole, the state, a vector sensor and
    every camera by its own name (depth lossless), named by the spec; stage and subtask rows as for any task."""
    spec = arm_spec
    out = export(msbot, arm_ds, tmp_path / "arm", "--split", "2/1")
    info, data, episodes, _, stats = read(out)
    f = info["features"]
    assert info["fps"] == 30 and "action.id" not in f and "action.id" not in data
    assert f["action"] == {"dtype": "float32", "shape": [6], "names": list(spec.action_vector.names)}
    assert f["observation.state"] == {"dtype": "float32", "shape": [6], "names": list(spec.state.names)}
    assert f["observation.wrench"] == {"dtype": "float32", "shape": [3], "names": ["fx", "fy", "fz"]}
    keys = ["observation.images.front", "observation.images.wrist", "observation.images.gripper_depth"]
    assert [k for k in f if k.startswith("observation.images.")] == keys
    assert f["observation.images.gripper_depth"]["info"]["video.is_depth_map"]
    m = info["msbot"]
    assert m["action"] == {"names": list(spec.action_vector.names), "units": ["deg"] * 5 + ["percent"],
                           "gripper": "gripper.pos", "mode": "position"}
    assert m["state"]["names"] == list(spec.state.names) and m["vectors"]["wrench"]["units"] == ["N"] * 3
    assert stats["action"]["count"] == [len(data["index"])] and len(stats["observation.state"]["mean"]) == 6
    with Dataset(arm_ds) as ds:
        for e in episodes:
            rows = slice(e["dataset_from_index"], e["dataset_to_index"])
            rev = ds.catalog.current(e["msbot/source_episode"], PREFER)
            with ds.open(e["msbot/source_episode"]) as ep:
                T = ep.times("action").astype(np.int64)
                assert e["length"] == len(T) == len(rev.labels)                     # one frame per step
                assert np.array_equal(np.array(data["action"][rows], np.float32),
                                      ep.action_values().astype(np.float32))
                assert np.array_equal(np.array(data["observation.state"][rows], np.float32),
                                      ep.vectors("state")[1].astype(np.float32))   # recorded with each step
                wrench = ep.read("wrench")
                assert np.allclose(data["observation.wrench"][rows], [before(wrench, t).value for t in T], atol=1e-6)
                assert data["observation.stage"][rows] == rev.labels
                first = [k for k in range(len(rev.labels)) if k == 0 or rev.labels[k] != rev.labels[k - 1]]
                assert [r["content"] for r in data["language_persistent"][rows][0]] == \
                    [spec.stages[rev.labels[k]] for k in first]
                for k in keys:
                    frames = decode(out / info["video_path"].format(video_key=k, chunk_index=0, file_index=0))
                    t0 = Fraction(e[f"videos/{k}/from_timestamp"]).limit_denominator(10**6)
                    samples = ep.read(k.removeprefix("observation.images."))
                    for j, t in enumerate(T):
                        got, src = frames[t0 + Fraction(j, 30)], before(samples, t).value
                        if src.ndim == 2:
                            assert np.array_equal(got, src), (k, j)
                        else:
                            assert np.abs(got.astype(int) - src).mean() < 4, (k, j)


def test_a_stream_no_episode_holds_is_left_out_one_some_hold_is_one_line(msbot, tmp_path, capsys):
    """Imports may lack a stream of their task (the MS-Bot code's sample take has no audio.wav): a stream none of
    the exported episodes holds is left out; one that only some hold is one line (LeRobot's features are fixed)."""
    from pathlib import Path

    from collector import load_task
    from collector.record.synthetic import make_episode
    spec = load_task(Path(__file__).resolve().parents[1] / "data" / "specs" / "so101_pick.toml")
    moves = np.linspace(0, 1, 40)[:, None] * np.arange(1, 7)
    for name, gone in (("none", (("wrist",), ("wrist",))), ("some", (("wrist",), ()))):
        with Dataset(tmp_path / name, create=True) as ds:
            for k, leave in enumerate(gone):
                row = make_episode(ds, spec, moves + k, episode_id=f"{name}-{k}", leave_out=leave)
                ds.catalog.add_revision(row.id, [0] * 10 + [1] * 10 + [2] * 10 + [3] * 10, "human", "ann")
    assert msbot(["export", "lerobot", tmp_path / "none", tmp_path / "out", "--split", "1/0"]) == 0
    info = json.loads((tmp_path / "out/meta/info.json").read_text())
    assert "observation.images.front" in info["features"] and "observation.images.wrist" not in info["features"]
    capsys.readouterr()
    assert msbot(["export", "lerobot", tmp_path / "some", tmp_path / "out2", "--split", "1/0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "/wrist is in 1 of 2 episodes (not in some-0)" in err
    assert not (tmp_path / "out2").exists()
