"""The viewer's parts without a browser: label editing, frames per step, the analysis format, the Rerun export,
and `msbot view` serving on loopback."""
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from collector import Dataset, UserError
from collector.format.analysis import read_analysis, write_analysis
from viewer.labels import Draft, boundaries_of, disagreements, labels_of
from viewer.media import EpisodeMedia


def test_boundaries_and_labels_round_trip():
    labels = [0, 0, 1, 1, 1, 3, 3]
    b = boundaries_of(labels, 4)
    assert b == (2, 5, 5)                       # stage 2 skipped: its boundary equals the next
    assert labels_of(b, 7) == labels
    assert boundaries_of([0, 0, 0], 3) == (3, 3)  # never reaches the later stages
    assert disagreements([[0, 1, 1], [0, 0, 1]]).tolist() == [False, True, False]


def test_draft_move_pushes_neighbours_and_undo_restores():
    d = Draft.start([0] * 5 + [1] * 5 + [2] * 5 + [3] * 5, 20, 4, base_id=7, seed_id=7)
    assert d.boundaries == (5, 10, 15) and not d.dirty
    assert d.move(0, 12)                        # past boundary 1: it is pushed along, the order kept
    assert d.boundaries == (12, 12, 15) and d.dirty
    assert d.labels[11] == 0 and d.labels[12] == 2
    assert d.set((3, 4, 19))
    assert d.undo() and d.boundaries == (12, 12, 15)
    assert d.undo() and d.boundaries == (5, 10, 15)
    assert not d.undo()


def test_drag_updates_merge_into_one_undo_step():
    d = Draft.start(None, 30, 3, None, None)
    start = d.boundaries
    for k, t in enumerate((0.0, 0.1, 0.2, 0.3)):
        d.set((11 + k, 20), now=t, merge_s=1.0)
    assert d.boundaries == (14, 20)
    assert d.undo() and d.boundaries == start


def test_rebase_keeps_my_edits_one_undo_away():
    d = Draft.start([0] * 10 + [1] * 10, 20, 2, base_id=1, seed_id=1)
    d.move(0, 4)
    d.rebase([0] * 15 + [1] * 5, base_id=2, seed_id=2)
    assert d.boundaries == (15,) and d.base_id == 2 and not d.dirty
    assert d.undo() and d.boundaries == (4,)


def test_frames_at_a_step_are_the_latest_before_the_action(dataset):
    with Dataset(dataset) as ds:
        path = ds.path_of(ds.catalog.episode("peg-0"))
    m = EpisodeMedia(path)
    try:
        assert m.visual == ["rgb", "depth", "tactile"] and m.n_steps == 35
        for step in (0, 7, 34):
            i = m.frame_index("rgb", step)
            t = m.ep.times("rgb")
            assert t[i] <= m.step_time(step) and (i + 1 == len(t) or t[i + 1] > m.step_time(step))
        depth = m.view("depth", 10)
        assert depth.dtype == np.uint8 and depth.ndim == 3 and depth.shape[2] == 3   # colour-mapped
        assert m.action_name(5) == m.spec.actions[5].name
    finally:
        m.close()
    with Dataset(dataset) as ds:
        path = ds.path_of(ds.catalog.episode("pour-0"))
    m = EpisodeMedia(path)
    try:
        spec_img = m.view("audio", 30)
        assert spec_img.shape == (160, 480, 3)
        pcm, rate = m.audio_window("audio", 30)
        assert rate == 44100 and len(pcm) == 3 * 44100 and np.any(pcm != 0)
        early, _ = m.audio_window("audio", 0)           # before the episode start: silence, same length
        assert len(early) == 3 * 44100
    finally:
        m.close()


def test_composite_tiles_every_stream_of_the_step_and_decodes_only_those(dataset):
    with Dataset(dataset) as ds:
        path = ds.path_of(ds.catalog.episode("peg-0"))
    m = EpisodeMedia(path)
    try:
        (tw, th), cols = m.config.tile_size, m.config.columns
        img = m.composite(10)
        assert img.shape == (2 * th, cols * tw, 3) and img.dtype == np.uint8      # rgb, depth / tactile
        decoded = {k for k in m._cache.items}
        assert {(k[0], k[1]) for k in decoded} == {(s, m.frame_index(s, 10)) for s in ("rgb", "depth", "tactile")}
        depth_tile = m.view("depth", 10, (tw, th))
        assert np.array_equal(img[th // 2, tw + tw // 2], depth_tile[th // 2, tw // 2])   # the depth tile, top right
        caption = img[3:15, 3:30]
        assert caption.max() > 200 and caption.min() < 30                        # white text on a dark box
        assert not np.array_equal(m.composite(30), img)
        assert m.composite(10) is img                                            # cached
    finally:
        m.close()


def test_analysis_round_trip_and_validation(tmp_path):
    write_analysis(tmp_path, "ep", [0, 1, 2], ["rgb", "audio"], np.full((3, 2), 0.5), ["a", "b", "c"],
                   np.eye(3), model="m1")
    a = read_analysis(tmp_path, "ep")
    assert a.modalities == ("rgb", "audio") and a.stages == ("a", "b", "c") and a.model == "m1"
    assert a.attention.shape == (3, 2) and a.gate[1].tolist() == [0, 1, 0]
    assert read_analysis(tmp_path, "other") is None
    with pytest.raises(UserError, match="attention has shape"):
        write_analysis(tmp_path, "bad", [0, 1], ["rgb"], np.zeros((3, 1)), ["a"], np.zeros((2, 1)))
    (tmp_path / "analysis" / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="junk.npz"):
        read_analysis(tmp_path, "junk")


def test_rrd_export_reads_back_with_rerun(dataset, tmp_path):
    from rerun.chunk import RrdReader

    from collector.cli import main
    out = tmp_path / "pour-0.rrd"
    assert main(["export", "rrd", str(dataset), str(out), "--episode", "pour-0"]) == 0
    reader = RrdReader(out)
    assert [r.recording_id for r in reader.recordings()] == ["pour-0"]
    assert reader.blueprints(), "the recording carries its blueprint"
    lines = reader.store().summary().splitlines()
    entities = {line.split()[0] for line in lines}
    for e in ("/streams/rgb", "/streams/tactile", "/streams/audio", "/actions", "/labels/rule", "/labels/truth",
              "/attention/rgb", "/attention/tactile", "/gate/aligning"):
        assert e in entities, e
    rgb_rows = sum(int(line.split("rows=")[1].split()[0]) for line in lines
                   if line.startswith("/streams/rgb ") and "static=False" in line)
    with Dataset(dataset) as ds, ds.open("pour-0") as ep:
        assert rgb_rows == ep.streams["rgb"].count
    assert any("StateChange:state" in line for line in lines if line.startswith("/labels/rule "))
    assert main(["export", "rrd", str(dataset), str(tmp_path / "x.rrd")]) == 2      # a dataset needs --episode


def test_view_serves_on_loopback_and_prints_the_url(dataset):
    proc = subprocess.Popen([sys.executable, "-m", "collector.cli", "view", str(dataset), "--port", "0",
                             "--annotator", "ci"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end, url = time.time() + 30, None
        while time.time() < end and url is None:
            line = proc.stdout.readline()
            if "open http://" in line:
                url = line.split("open ")[1].split()[0]
        assert url and url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_bridge_runs_each_well_formed_message_once():
    import json

    from viewer.workbench import Bridge
    b = Bridge()

    def value(*messages, nonce=None):
        return json.dumps({"nonce": nonce or b.nonce, "messages": list(messages)})
    assert b.take(value({"seq": 1, "cmd": "open", "id": "pour-0"})) == [{"seq": 1, "cmd": "open", "id": "pour-0"}]
    # the value carries recent messages again (Viser keeps the last update): only the new one runs
    got = b.take(value({"seq": 1, "cmd": "open", "id": "pour-0"}, {"seq": 2, "cmd": "move", "k": 1, "step": 30}))
    assert [m["seq"] for m in got] == [2]
    assert b.take(value({"seq": 3, "cmd": "move", "k": "1", "step": 30})) == []        # a field of the wrong type
    assert b.take(value({"seq": 4, "cmd": "move", "k": True, "step": 30})) == []       # bools are not steps
    assert b.take(value({"seq": 5, "cmd": "rm -rf"})) == []                           # unknown command
    assert b.take(value({"seq": 6, "cmd": "seek", "step": 3}, nonce="another page")) == []
    assert b.take("not json") == [] and b.take(json.dumps([1, 2])) == []
    assert [m["cmd"] for m in b.take(value({"seq": 7, "cmd": "seek", "step": 3}))] == ["seek"]


def test_panels_fill_the_window_from_a_laptop_to_a_wide_screen():
    from viewer.workbench import layout
    for w, h in ((1280, 800), (1600, 1000), (2560, 1440)):
        lay = layout(w, h)
        x, y, tw, th = lay.timeline
        assert lay.control + 8 + tw + 8 + lay.streams == w          # no empty band
        assert th == h - 16 and tw >= 0.4 * w - 50 and lay.streams >= 300


def test_changes_before_saving_name_each_moved_boundary():
    from viewer.labels import describe_changes
    stages = ("a", "b", "c", "d")
    lines = describe_changes((5, 10, 15), (5, 12, 14), stages, 20)
    assert lines == ["boundary 2 (b > c): step 10 → 12 (+2)", "boundary 3 (c > d): step 15 → 14 (-1)",
                     "3 of 20 steps change stage"]
    assert describe_changes((5, 10, 15), (5, 10, 15), stages, 20) == []
