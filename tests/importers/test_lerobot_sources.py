"""`msbot import lerobot` on datasets nobody here wrote: a real SO-101 v3.0 dataset (AV1), v2.0/v2.1 datasets, and
what lerobot's own writer makes (v2.1 by lerobot 0.3.3, v3.0 with h264 by 0.7.1); untidy copies of them; resuming."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from collector import Dataset
from collector.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"
SO101 = DATA / "lerobot-v30-so101-nimicurtis-ros2conv"        # real arm, AV1, 6 episodes in one file
NOVIDEO = DATA / "lerobot-v30-so101-techin517-novideo"        # lerobot-record, no camera
V21 = DATA / "lerobot-v21-lerobot-0.3.3-so101"                # lerobot 0.3.3: v2.1, AV1, a file per episode
V30_H264 = DATA / "lerobot-v30-lerobot-0.7.1-so101"           # lerobot 0.7.1: h264, irregular keyframes
V20 = DATA / "lerobot-v20-kalanos-tiny-synthetic"             # v2.0, h264, no action feature
SPEC = DATA / "specs" / "so101_pick.toml"
ROOT = Path(__file__).resolve().parents[2]


def msbot(*args) -> int:
    return main([str(a) for a in args])


def source_frames(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


def episodes_of(root) -> dict:
    with Dataset(root) as ds:
        return {r.id: r for r in ds.catalog.episodes()}


def test_real_so101_dataset_is_remuxed_frame_exact(tmp_path, capsys):
    ds = tmp_path / "ds"
    assert msbot("import", "lerobot", SO101, ds) == 0
    out = capsys.readouterr().out
    assert "imported 6 episodes" in out and "x real time" in out
    data = pq.read_table(SO101 / "data/chunk-000/file-000.parquet").to_pydict()
    video = source_frames(SO101 / "videos/observation.images.wrist/chunk-000/file-000.mp4")
    rows = sorted(episodes_of(ds).values(), key=lambda r: r.id)
    assert [r.n_steps for r in rows] == [383, 386, 379, 382, 90, 162]
    with Dataset(ds) as d:
        offset = 0
        for e, row in enumerate(rows):
            with d.open(row.id) as ep:
                spec = ep.spec
                assert not spec.discrete and spec.modalities == ("wrist",)
                assert spec.action_vector.names == ("j0", "j1", "j2", "j3", "j4", "j5")   # lerobot's {"motors": [...]}
                assert spec.state.units == ("rad",) * 6 and spec.description == "pick and place"
                assert ep.encoding("wrist") == "av1" and ep.gop("wrist") == 2        # kept as encoded
                idx = [i for i, x in enumerate(data["episode_index"]) if x == e]
                assert np.allclose(ep.action_values(), np.array([data["action"][i] for i in idx]), atol=1e-6)
                t, state = ep.vectors("state")
                assert np.allclose(state, np.array([data["observation.state"][i] for i in idx]), atol=1e-6)
                stamps = np.array([data["timestamp"][i] for i in idx], np.float64)
                assert np.array_equal(ep.times("action").astype(np.int64), 10**9 + np.round(stamps * 1e9))
                frames = ep.read("wrist")
                assert len(frames) == row.n_steps
                assert all(int(f.t_ns) == int(a) - 1 for f, a in zip(frames, ep.times("action")))
                for k in (0, 1, row.n_steps // 2, row.n_steps - 1):   # bit-exact: never decoded and encoded
                    assert np.array_equal(frames[k].value, video[offset + k])
            offset += row.n_steps


@pytest.mark.parametrize("src, streams, fmt", [(V21, ("front", "wrist"), "av1"), (V30_H264, ("front", "wrist"), "h264"),
                                               (V20, ("up",), "h264")])
def test_lerobot_written_datasets_of_both_layouts(src, streams, fmt, tmp_path, capsys):
    ds = tmp_path / "ds"
    assert msbot("import", "lerobot", src, ds) == 0
    err = capsys.readouterr().err
    assert ("no `action` feature" in err) == (src == V20)
    info = json.loads((src / "meta/info.json").read_text())
    rows = sorted(episodes_of(ds).values(), key=lambda r: r.id)
    assert len(rows) == info["total_episodes"]
    with Dataset(ds) as d, d.open(rows[-1].id) as ep:
        assert ep.spec.cameras == streams
        for s in streams:
            assert ep.encoding(s) == fmt and ep.streams[s].count == rows[-1].n_steps
        files = sorted(src.rglob(f"*{streams[0]}*/*.mp4")) or sorted(src.rglob(f"*{streams[0]}*/*/*.mp4"))
        want = source_frames(files[-1])[-rows[-1].n_steps:]
        got = [s.value for s in ep.read(streams[0])]
        assert all(np.array_equal(a, b) for a, b in zip(got, want))   # the decoder's held-back frames come out too


def test_video_that_cannot_be_remuxed_is_transcoded(tmp_path, capsys):
    """MPEG-4 part 2 (no CompressedVideo format) and h264 with reordered B-frames are decoded and encoded as h264;
    --video transcode does it for every stream."""
    src = tmp_path / "src"
    shutil.copytree(V21, src)
    for f, (codec, opts) in zip(sorted(src.glob("videos/chunk-000/observation.images.front/*.mp4")),
                                [("mpeg4", {"g": "5"}), ("libx264", {"g": "12", "bf": "3"}), ("mpeg4", {})]):
        frames = source_frames(f)
        with av.open(str(f), "w") as c:
            s = c.add_stream(codec, rate=30, options=opts)
            s.width, s.height, s.pix_fmt = 96, 72, "yuv420p"
            for k, img in enumerate(frames):
                fr = av.VideoFrame.from_ndarray(img, format="rgb24")
                fr.pts = k
                for p in s.encode(fr):
                    c.mux(p)
            for p in s.encode():
                c.mux(p)
    info = json.loads((src / "meta/info.json").read_text())
    info["features"]["observation.images.front"]["info"]["video.codec"] = "mpeg4"
    (src / "meta/info.json").write_text(json.dumps(info))
    assert msbot("import", "lerobot", src, tmp_path / "ds") == 2            # episode 1 is h264, info says mpeg4
    assert "the video is h264, info.json's observation.images.front says mpeg4" in capsys.readouterr().err
    info["features"]["observation.images.front"]["info"].pop("video.codec")
    (src / "meta/info.json").write_text(json.dumps(info))
    assert msbot("import", "lerobot", src, tmp_path / "ds") == 0
    with Dataset(tmp_path / "ds") as d:
        rows = sorted(d.catalog.episodes(), key=lambda r: r.id)
        for row, f in zip(rows, sorted(src.glob("videos/chunk-000/observation.images.front/*.mp4"))):
            with d.open(row.id) as ep:
                assert ep.encoding("front").startswith("h264:") and ep.encoding("wrist") == "av1"
                got = [s.value.astype(int) for s in ep.read("front")]
                want = source_frames(f)
                assert len(got) == len(want) and max(np.abs(a - b).mean() for a, b in zip(got, want)) < 4
    assert msbot("import", "lerobot", V21, tmp_path / "all", "--video", "transcode") == 0
    with Dataset(tmp_path / "all") as d, d.open(d.catalog.episodes()[0].id) as ep:
        assert ep.encoding("front").startswith("h264:") and ep.encoding("wrist").startswith("h264:")


def test_untidy_videos_are_one_line_or_skipped(tmp_path, capsys):
    src = tmp_path / "src"
    shutil.copytree(V21, src)
    gone = src / "videos/chunk-000/observation.images.wrist/episode_000001.mp4"
    gone.unlink()
    assert msbot("import", "lerobot", src, tmp_path / "a") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{gone}: no such file" in err and "--skip-missing-video" in err
    with Dataset(tmp_path / "a") as d:                                      # episode 0 went in whole
        assert [r.id for r in d.catalog.episodes()] == ["src-000000"]
    assert msbot("import", "lerobot", src, tmp_path / "a", "--skip-missing-video") == 0
    err = capsys.readouterr().err
    assert "src-000001: without /wrist" in err
    with Dataset(tmp_path / "a") as d:
        assert len(d.catalog.episodes()) == 3
        with d.open("src-000001") as ep:
            assert "wrist" not in ep.streams and ep.meta["lacking_streams"] == ["wrist"]
            assert ep.streams["front"].count == 60
    moved = tmp_path / "moved"                                            # the video folder is not where info says
    shutil.copytree(V21, moved)
    (moved / "videos/chunk-000").rename(moved / "videos/chunk-0")
    assert msbot("import", "lerobot", moved, tmp_path / "b") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such file" in err and "lie elsewhere, e.g. videos/chunk-0/" in err
    short = tmp_path / "short"                                            # fewer frames in the video than the data
    shutil.copytree(V21, short)
    f = short / "videos/chunk-000/observation.images.front/episode_000000.mp4"
    with av.open(str(V21 / f.relative_to(short))) as i, av.open(str(f), "w") as o:
        s = o.add_stream_from_template(i.streams.video[0], opaque=True)
        for k, p in enumerate(i.demux(i.streams.video[0])):
            if p.size and k < 40:
                p.stream = s
                o.mux(p)
    assert msbot("import", "lerobot", short, tmp_path / "c") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "has 60 frames in the data but 40 in the video" in err and str(f) in err
    assert not (tmp_path / "c" / ".importing").exists() or not any((tmp_path / "c" / ".importing").iterdir())


def with_subtasks(src: Path, dst: Path, spans) -> Path:
    """A copy whose frames carry lerobot's language_persistent subtask rows (as lerobot 0.7 declares them)."""
    from collector.interchange.lerobot import _language_type
    shutil.copytree(src, dst)
    f = dst / "data/chunk-000/file-000.parquet"
    t = pq.read_table(f)
    per_frame = [[{"role": "assistant", "content": name, "style": "subtask", "timestamp": ts, "camera": None,
                   "tool_calls": None} for ts, name in spans(e)] for e in t["episode_index"].to_pylist()]
    column = pa.array(per_frame, type=_language_type(pa.string())).cast(_language_type())
    pq.write_table(t.append_column("language_persistent", column), f)
    info = json.loads((dst / "meta/info.json").read_text())
    info["features"]["language_persistent"] = {"dtype": "language", "shape": [1], "names": None}
    (dst / "meta/info.json").write_text(json.dumps(info))
    return dst


def test_subtask_rows_become_stages_and_labels(tmp_path, capsys):
    src = with_subtasks(V30_H264, tmp_path / "src", lambda e: [(0.0, "reach"), (0.5 + 0.1 * e, "grasp"),
                                                                (1.2, "place")])
    assert msbot("import", "lerobot", src, "--print-spec") == 0
    text = capsys.readouterr().out
    assert 'stages = ["reach", "grasp", "place"]' in text
    assert msbot("import", "lerobot", src, tmp_path / "ds") == 0
    with Dataset(tmp_path / "ds") as d:
        for k, row in enumerate(sorted(d.catalog.episodes(), key=lambda r: r.id)):
            rev = d.catalog.current(row.id)
            assert rev.source == "human" and rev.author == "lerobot:src"
            first = [rev.labels.index(s) for s in (1, 2)]
            assert first == [round((0.5 + 0.1 * k) * 30), 36]


def test_print_spec_edited_and_given_back(tmp_path, capsys):
    assert msbot("import", "lerobot", V30_H264, "--print-spec") == 0
    text = capsys.readouterr().out
    spec = tmp_path / "pick.toml"
    spec.write_text(text.replace('name = "lerobot_v30_lerobot_0_7_1_so101"', 'name = "pick"')
                    .replace('"stage_1", "stage_2", "stage_3"', '"reach", "grasp", "carry", "release"'))
    assert msbot("import", "lerobot", V30_H264, tmp_path / "ds", "--task", spec) == 0
    with Dataset(tmp_path / "ds") as d:
        rows = d.catalog.episodes()
        assert {r.task for r in rows} == {"pick"} and {r.num_stages for r in rows} == {4}
    assert msbot("import", "lerobot", V30_H264, tmp_path / "ds") == 2     # the same episodes, another spec
    assert "already imported with another task spec" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    head, action = text.split("[action]\n")
    lines = action.split("\n")
    lines[0] = lines[0].replace('"gripper.pos"]', '"gripper.pos", "extra"]')
    lines[1] = 'units = "unknown"'
    bad.write_text(head + "[action]\n" + "\n".join(lines))
    assert msbot("import", "lerobot", V30_H264, tmp_path / "x", "--task", bad) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "[action] names 7 elements" in err
    assert msbot("import", "lerobot", NOVIDEO, "--print-spec") == 0
    assert 'modalities = []' in capsys.readouterr().out


def test_a_killed_import_continues_where_it_stopped(tmp_path):
    """kill -9 in the middle, then the same command: every episode once, nothing half-registered."""
    ds = tmp_path / "ds"
    cmd = [sys.executable, "-m", "collector.cli", "import", "lerobot", str(SO101), str(ds)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for sig in (signal.SIGKILL, signal.SIGINT):
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and p.poll() is None:
            done = len(list((ds / "episodes").glob("*.mcap"))) if (ds / "episodes").exists() else 0
            if done >= (1 if sig == signal.SIGKILL else 3):
                break
            time.sleep(0.01)
        p.send_signal(sig)
        err = p.communicate()[1]
        if sig == signal.SIGINT and p.returncode != 0:
            assert p.returncode == 130 and "interrupted" in err
        with Dataset(ds) as d:
            registered = {r.id for r in d.catalog.episodes()}
        finished = {p.stem for p in (ds / "episodes").glob("*.mcap")}   # a kill between rename and catalog write
        assert registered <= finished                                     # leaves a file the rerun registers
        if sig == signal.SIGKILL:   # killed right after its first episode; Ctrl-C may land after the last one
            assert 1 <= len(finished) < 6
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert r.returncode == 0 and f"({len(finished)} already there)" in r.stdout, r.stdout + r.stderr
    with Dataset(ds) as d:
        rows = d.catalog.episodes()
        assert len(rows) == 6 and len({r.id for r in rows}) == 6
        assert sorted(p.name for p in (ds / "episodes").iterdir()) == sorted(f"{r.id}.mcap" for r in rows)
    assert not (ds / ".importing").exists()
    assert subprocess.run([*cmd[:3], "catalog", "rebuild", str(ds)], env=env, capture_output=True).returncode == 0
    assert len(episodes_of(ds)) == 6


def test_bad_sources_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(V21, bad)
    (bad / "meta/episodes.jsonl").write_text('{"episode_index": 0, "length": 60}\n{"episode_index": 1\n')
    assert msbot("import", "lerobot", bad, tmp_path / "ds") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "episodes.jsonl:2: not valid JSON" in err
    shutil.rmtree(bad)
    shutil.copytree(V21, bad)
    (bad / "data/chunk-000/episode_000002.parquet").write_bytes(b"not parquet")
    assert msbot("import", "lerobot", bad, tmp_path / "ds2") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "episode_000002.parquet: cannot read" in err
    with Dataset(tmp_path / "ds2") as d:
        assert len(d.catalog.episodes()) == 2
    assert msbot("import", "lerobot", V21) == 2
    assert "give the msbot dataset directory" in capsys.readouterr().err


def test_two_sources_of_one_name_are_never_taken_for_each_other(tmp_path, capsys):
    """Two datasets in folders of the same name give episodes of the same names: the second is refused in one line,
    not skipped as if an earlier run had imported it."""
    for k, sample in enumerate((V21, V30_H264)):
        shutil.copytree(sample, tmp_path / str(k) / "so101")
    assert msbot("import", "lerobot", tmp_path / "0" / "so101", tmp_path / "ds", "--task", SPEC) == 0
    capsys.readouterr()
    assert msbot("import", "lerobot", tmp_path / "1" / "so101", tmp_path / "ds", "--task", SPEC) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "was imported from" in err and "into another dataset" in err
