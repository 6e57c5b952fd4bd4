"""`msbot import lerobot`: our exports and a plain LeRobot v3.0 dataset (continuous actions, subtask rows only)
come back as episodes that label and export again to the same data."""
import json
import shutil

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
from test_export_lerobot import export, peg5, pour5, read  # noqa: F401  (module fixtures)

from collector import Dataset, load_task

COLUMNS = ("timestamp", "frame_index", "episode_index", "action", "action.id", "observation.state",
           "observation.stage")


def by_source_episode(data: dict, episodes: list[dict]) -> dict[str, dict]:
    """Each exported episode's frame rows, keyed by the msbot episode it came from."""
    name = {e["episode_index"]: e["msbot/source_episode"] for e in episodes}
    out = {}
    for i, e in enumerate(data["episode_index"]):
        rows = out.setdefault(name[e], {c: [] for c in data})
        for c in data:
            rows[c].append(data[c][i])
    return out


def a_slice(frames_all: list, episodes: list[dict], eid: str) -> list:
    e = next(e for e in episodes if e["msbot/source_episode"] == eid)
    return frames_all[e["dataset_from_index"]:e["dataset_to_index"]]


def frames(out, key):
    out_frames = []
    for f in sorted((out / "videos" / key).rglob("*.mp4")):
        with av.open(str(f)) as c:
            s = c.streams.video[0]
            gray = s.codec_context.pix_fmt.startswith("gray")
            out_frames += [fr.to_ndarray(format="gray12le" if gray else "rgb24").astype(np.int32)
                           for fr in c.decode(s)]
    return out_frames


@pytest.mark.parametrize("fixture", ["pour5", "peg5"])
def test_export_import_export_round_trip(fixture, msbot, request, tmp_path, capsys):
    first = request.getfixturevalue(fixture)
    ds = tmp_path / "imported"
    assert msbot(["import", "lerobot", first, ds]) == 0
    assert "imported 2 episodes" in capsys.readouterr().out if fixture == "peg5" else True
    second = export(msbot, ds, tmp_path / "again", "--split", "1/0")
    (info1, d1, e1, _, _), (_, d2, e2, _, _) = read(first), read(second)
    one, two = by_source_episode(d1, e1), by_source_episode(d2, e2)
    assert one.keys() == two.keys()
    for eid in one:
        for c in COLUMNS[:2] + COLUMNS[3:]:
            assert one[eid][c] == two[eid][c], (eid, c)           # actions, state, stamps, labels
        gaps = [np.diff(np.array(d[eid]["source_time"])) for d in (one, two)]
        assert np.allclose(gaps[0], gaps[1], atol=1e-6)           # real capture times kept
        assert [r["content"] for r in one[eid]["language_persistent"][0]] == \
            [r["content"] for r in two[eid]["language_persistent"][0]]
    for key in (k for k, f in info1["features"].items() if f["dtype"] == "video"):
        order = [e["msbot/source_episode"] for e in e2]
        a = frames(first, key)
        a = [x for eid in order for x in a_slice(a, e1, eid)]   # the first export's frames in the second's order
        b = frames(second, key)
        assert len(a) == len(b)
        if info1["features"][key]["info"].get("is_depth_map"):
            assert all(np.array_equal(x, y) for x, y in zip(a, b))    # depth: exact millimetres
        else:
            assert max(np.abs(x - y).mean() for x, y in zip(a, b)) < 3.0   # h264 -> JPEG -> h264
    with Dataset(ds) as d:
        rows = d.catalog.episodes()
        assert {r.recording_status for r in rows} == {"imported"}
        src = {e["msbot/source_episode"]: e for e in e1}
        for r in rows:
            rev = d.catalog.current(r.id)
            assert rev.source == src[r.id]["msbot/label_source"] and rev.info["imported_from"] == str(first)


def plain_lerobot(src, dst):
    """Our export made to look like any LeRobot v3.0 dataset: no action ids, no stage column, no msbot keys;
    the stages live only in the subtask rows, the actions are continuous vectors."""
    shutil.copytree(src, dst)
    info = json.loads((dst / "meta/info.json").read_text())
    info.pop("msbot")
    for k in ("action.id", "observation.stage", "source_time"):
        info["features"].pop(k)
    (dst / "meta/info.json").write_text(json.dumps(info))
    for f in (dst / "data").rglob("*.parquet"):
        t = pq.read_table(f)
        pq.write_table(t.drop_columns(["action.id", "observation.stage", "source_time"]), f)
    for f in (dst / "meta/episodes").rglob("*.parquet"):
        t = pq.read_table(f)
        pq.write_table(t.drop_columns([c for c in t.column_names if c.startswith("msbot/")]), f)
    return dst


def test_a_plain_lerobot_dataset_imports_through_a_spec_mapping(pour5, msbot, tmp_path, capsys):
    src = plain_lerobot(pour5, tmp_path / "plain")
    capsys.readouterr()
    assert msbot(["import", "lerobot", src, tmp_path / "a"]) == 0          # its own vectors, a starting spec
    with Dataset(tmp_path / "a") as d:
        row = d.catalog.episodes()[0]
        with d.open(row.id) as ep:
            assert not ep.spec.discrete and ep.spec.action_vector.names == ("dx_m", "dy_m", "dz_m", "dphi_rad")
            assert ep.action_values().shape == (row.n_steps, 4)
    capsys.readouterr()
    assert msbot(["import", "lerobot", src, tmp_path / "b", "--task", "pouring"]) == 2
    assert "[continuous_actions]" in capsys.readouterr().err
    spec = tmp_path / "pouring_continuous.toml"                            # a spec change, no code change
    spec.write_text(load_task("pouring").source + "\n[continuous_actions]\nfeature = \"action\"\n"
                    "axes = [0, 1, 2, 3]\nscale = [1000.0, 1000.0, 1000.0, 57.29577951308232]\n")
    ds = tmp_path / "c"
    assert msbot(["import", "lerobot", src, ds, "--task", spec]) == 0
    _, data, episodes, _, _ = read(pour5)
    with Dataset(ds) as d:
        rows = d.catalog.episodes()
        assert len(rows) == len(episodes)
        for e, row in enumerate(sorted(rows, key=lambda r: r.id)):
            idx = [i for i, x in enumerate(data["episode_index"]) if x == e]
            with d.open(row.id) as ep:
                assert ep.actions().tolist() == [data["action.id"][i] for i in idx]      # mapped back exactly
            rev = d.catalog.current(row.id)
            assert rev.labels == [data["observation.stage"][i] for i in idx]          # from the subtask rows
            assert rev.source == "human" and rev.author.startswith("lerobot:")
    assert msbot(["label", "rules", ds]) == 0
    assert msbot(["label", "changepoint", ds]) == 0
    assert msbot(["label", "changepoint", ds, "--moves"]) == 0        # on the continuous moves themselves
    with Dataset(ds) as d:
        assert all(set(d.catalog.sources(r.id)) >= {"human", "rule", "changepoint"} for r in d.catalog.episodes())
    again = export(msbot, ds, tmp_path / "again", "--split", "1/0", "--labels", "human")   # and back out
    _, d2, e2, _, _ = read(again)
    for c in ("timestamp", "frame_index", "action", "action.id", "observation.state", "observation.stage"):
        assert np.allclose(np.array(d2[c], dtype=float), np.array(data[c], dtype=float), atol=1e-6), c


def test_bad_lerobot_input_is_one_line(msbot, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    capsys.readouterr()
    assert msbot(["import", "lerobot", tmp_path / "empty", tmp_path / "ds"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a LeRobot dataset" in err
    (tmp_path / "v2" / "meta").mkdir(parents=True)
    (tmp_path / "v2" / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v1.6"}))
    assert msbot(["import", "lerobot", tmp_path / "v2", tmp_path / "ds"]) == 2
    assert "codebase_version 'v1.6'" in capsys.readouterr().err
