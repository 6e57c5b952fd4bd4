"""The viewer's parts on other robots' episodes: a joint-space arm (continuous action and state), cameras by any name
in any codec (h265, AV1, VP9 passed through as imported, JPEG), a vector sensor, a stream the spec lists but the file
lacks; and the Rerun export of such an episode."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from collector import Dataset, load_task
from collector.format.spec import parse_task
from collector.record.synthetic import BANDS, make_episode
from viewer.media import EpisodeMedia
from viewer.timelines import vector_chart
from viewer_testkit import JOINT_STEPS, SO101, joint_moves

FOUR_CAMERAS = ("front", "wrist", "cam_high", "cam_low")


def four_camera_spec():
    """SO-101 with four cameras, a wrench and a microphone."""
    text = load_task(SO101).source.replace('modalities = ["front", "wrist"]',
                                           f"modalities = {json.dumps([*FOUR_CAMERAS, 'wrench', 'audio'])}")
    text += "".join(f'\n[sensors.{c}]\nkind = "image"\n' for c in FOUR_CAMERAS[2:])
    text += '\n[sensors.wrench]\nkind = "vector"\nnames = ["fx", "fy", "fz", "tx", "ty", "tz"]\n' \
            'units = ["N", "N", "N", "Nm", "Nm", "Nm"]\n'
    return parse_task(text, "four_cameras.toml")


@pytest.fixture(scope="module")
def four_cameras(tmp_path_factory):
    """One episode: front h265, wrist AV1, cam_high VP9 (all passed through; keyframes at frames 0 and 30),
    cam_low JPEG; 40 steps."""
    ds = Dataset(tmp_path_factory.mktemp("four") / "ds", create=True)
    row = make_episode(ds, four_camera_spec(), joint_moves(40), episode_id="four-0",
                       encodings={"front": "h265", "wrist": "av1", "cam_high": "vp9"})
    path = ds.path_of(row)
    ds.close()
    return path


def test_missing_audio_and_vector_sensor_are_placeholders_not_errors(tmp_path):
    with Dataset(tmp_path / "ds", create=True) as ds:
        row = make_episode(ds, four_camera_spec(), joint_moves(10), leave_out=("cam_high", "wrench", "audio"))
        m = EpisodeMedia(ds.path_of(row))
    try:
        assert m.missing == ["cam_high", "wrench", "audio"] and m.vectors == ["state"]
        assert m.streams == [*FOUR_CAMERAS, "audio"]                 # every tile the spec lists, in its order
        m.prefetch_audio(5)
        img = m.composite(5)
        _, (tw, th) = m.grid()
        assert np.median(img[th:2 * th, :tw]) == 48 and np.median(img[2 * th:]) == 48   # cam_high, audio: grey
        assert m.caption("audio") == "audio: missing"
    finally:
        m.close()


def episode_path(dataset, episode_id):
    with Dataset(dataset) as ds:
        return ds.path_of(ds.catalog.episode(episode_id))


def test_a_joint_space_episode_reads_its_vectors_and_every_camera(joint_dataset):
    m = EpisodeMedia(episode_path(joint_dataset, "so101-0"))
    try:
        spec = m.spec
        assert m.visual == ["front", "wrist"] and m.vectors == ["state"] and not m.missing and not m.discrete
        assert m.n_steps == JOINT_STEPS and m.actions.size == 0
        moves = joint_moves()
        assert np.allclose(m.vector("action"), moves) and np.allclose(m.vector("state"), moves)
        assert m.vector_names("action") == list(spec.action_vector.names) == m.vector_names("state")
        assert m.vector_units("state")[-1] == "percent"
        assert m.action_name(0) == "[-20.0, 0.0, 90.0, 10.0, 0.00, 80.0]"   # the vector, 3 digits, not a name
        cols, (tw, th) = m.grid()
        img = m.composite(3)
        assert cols == 1 and img.shape == (2 * th, tw, 3)             # two cameras: stacked, larger tiles
        for k in range(2):                                            # each tile shows its camera's own frame
            band = img[k * th + th // 2, tw // 8].astype(int)
            assert np.abs(band - BANDS[k]).max() < 30, (k, band)
    finally:
        m.close()


def test_a_stream_the_file_lacks_gets_a_tile_saying_so(joint_dataset):
    m = EpisodeMedia(episode_path(joint_dataset, "so101-1"))
    try:
        assert m.missing == ["wrist"] and m.visual == ["front", "wrist"]
        assert m.frame_index("wrist", 5) is None and m.caption("wrist") == "wrist: missing"
        img = m.composite(5)
        _, (tw, th) = m.grid()
        wrist = img[th:]
        assert np.median(wrist) == 48 and (wrist > 200).any()         # grey, with white words
        assert np.abs(img[th // 2, tw // 8].astype(int) - BANDS[0]).max() < 30   # front still shows
    finally:
        m.close()


def test_four_cameras_in_every_codec_tile_in_the_spec_order(four_cameras):
    m = EpisodeMedia(four_cameras)
    try:
        assert m.visual == list(FOUR_CAMERAS) and m.audio == ["audio"] and m.vectors == ["state", "wrench"]
        assert [m.ep.encoding(c).partition(":")[0] for c in FOUR_CAMERAS] == ["h265", "av1", "vp9", "jpeg"]
        cols, (tw, th) = m.grid()
        assert cols == 2 and (tw, th) == m.config.tile_size           # 2 x 2 cameras, the spectrogram below
        img = m.composite(12)
        assert img.shape == (3 * th, 2 * tw, 3)
        for k in range(4):
            r, c = divmod(k, 2)
            tile = img[r * th:(r + 1) * th, c * tw:(c + 1) * tw].astype(int)
            assert np.abs(tile[th // 2, tw // 8] - BANDS[k]).max() < 30, FOUR_CAMERAS[k]   # its own frame
        assert m.vector_names("wrench") == ["fx", "fy", "fz", "tx", "ty", "tz"]
        assert m.vector("wrench").shape == (40, 6)
        for c in FOUR_CAMERAS[:3]:     # a frame read on its own decodes from its keyframe as a whole-stream read does
            whole, times = [s.value for s in m.ep.read(c)], m.ep.times(c)
            assert m.ep.gop(c) == 30 and len(whole) == 41
            for i in (29, 31, 40):
                alone = m.ep.read(c, int(times[i]), int(times[i]) + 1)
                assert len(alone) == 1 and np.array_equal(alone[0].value, whole[i]), (c, i)
    finally:
        m.close()


def test_many_cameras_get_more_columns(tmp_path):
    names = [f"cam{k}" for k in range(9)]
    text = load_task(SO101).source.replace('modalities = ["front", "wrist"]', f"modalities = {json.dumps(names)}")
    text = text.replace("[sensors.front]", "[sensors.cam0]").replace("[sensors.wrist]", "[sensors.cam1]")
    text += "".join(f'\n[sensors.{c}]\nkind = "image"\n' for c in names[2:])
    with Dataset(tmp_path / "ds", create=True) as ds:
        row = make_episode(ds, parse_task(text, "nine.toml"), joint_moves(3), size=(32, 24))
        m = EpisodeMedia(ds.path_of(row))
    try:
        cols, (tw, th) = m.grid()
        assert cols == 3 and tw * cols == 2 * m.config.tile_size[0] and tw * 3 == th * 4
        assert m.composite(1).shape == (3 * th, 3 * tw, 3)
    finally:
        m.close()


def test_vector_chart_scales_each_element_to_its_range_and_names_it():
    values = np.stack([np.linspace(-90, 90, 50), np.full(50, 3.0), np.linspace(0, 0.5, 50)], 1)
    c = vector_chart(values, ["a", "b", "grip"], ["deg", "N", "unknown"], "state", 10, highlight="grip")
    x, a, b, grip, now = c["data"]
    assert a.min() == 0 and a.max() == 1 and np.all(b == 0.5) and grip.max() == 1   # each to its own range
    labels = [s["label"] for s in c["series"]]
    assert labels == ["step", "a (-90..90 deg)", "b (3 N)", "grip (0..0.5)", "now"]
    assert c["series"][3]["width"] > c["series"][1]["width"]                           # the gripper stands out
    assert now.argmax() == 10
    long = vector_chart(np.random.default_rng(0).normal(size=(5000, 2)), ["p", "q"], ["m", "m"], "t", 4321)
    assert len(long["data"][0]) == 1000 and long["data"][0][-1] == 4999                # a long episode, subsampled
    x, now = long["data"][0], long["data"][-1]
    on = x[now == now.max()]
    assert abs(on.mean() - 4321) <= 3 and 20 <= np.ptp(on) <= 30         # the marker: around its step, visible


def test_rrd_export_of_a_joint_space_episode_passes_rerun_verify(four_cameras, tmp_path, capsys):
    import rerun as rr
    from rerun.chunk import RrdReader

    from collector.cli import main
    out = tmp_path / "four.rrd"
    assert main(["export", "rrd", str(four_cameras), str(out)]) == 0                   # the episode's file
    lines = RrdReader(out).store().summary().splitlines()

    def line(entity, column):
        return next(x for x in lines if x.startswith(f"/{entity} ") and column in x)
    for c in FOUR_CAMERAS[:3]:                                    # h265, av1, vp9: video, passed through
        assert "VideoStream:sample" in line(f"streams/{c}", "rows=41")
    assert "EncodedImage" in line("streams/cam_low", "static=False")
    assert "rows=40" in line("action", "Scalars:scalars") and "SeriesLines:names" in line("action", "static=True")
    names, codecs = {}, {}
    for chunk in RrdReader(out).store().stream().to_chunks():                # the series carry the element names
        batch = chunk.to_record_batch()
        columns = {n: batch.column(i).to_pylist()[0] for i, n in enumerate(batch.schema.names)} if chunk.is_static \
            else {}
        if "SeriesLines:names" in columns:
            names[chunk.entity_path] = columns["SeriesLines:names"]
        if "VideoStream:codec" in columns:
            codecs[chunk.entity_path] = columns["VideoStream:codec"][0]
    assert codecs == {"/streams/front": rr.VideoCodec.H265.value, "/streams/wrist": rr.VideoCodec.AV1.value,
                      "/streams/cam_high": rr.VideoCodec.VP9.value}
    assert names["/action"] == names["/streams/state"] == list(load_task(SO101).action_vector.names)
    assert names["/streams/wrench"] == ["fx", "fy", "fz", "tx", "ty", "tz"]
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run([str(rerun), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr[-2000:]
    printed = capsys.readouterr().out
    assert all(e in printed for e in ("streams/cam_high", "streams/wrench", "action"))
