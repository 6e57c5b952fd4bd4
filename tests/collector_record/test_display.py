"""The live view while recording (collector/record/display.py): a real client of the Foxglove WebSocket protocol
connects to the foxglove-sdk server the recorder feeds and receives every stream within 200 ms of its capture; a
display that cannot keep up drops frames for itself, never for the file."""
import contextlib
import time

import numpy as np
import pytest

from collector import Dataset, Episode, load_task
from collector.format.codecs import is_keyframe
from collector.format.video import VideoDecoder
from collector.record.devices.sim import SimRobot
from collector.record.devices.synthetic import SyntheticRobot
from collector.record.display import FoxgloveDisplay, LiveClient
from collector.record.recorder import Session

PAPER = ("rgb", "depth", "tactile", "audio")


def record(ds, spec, robot, display, seconds):
    with Session(ds, spec, spec.resolve_params({}), robot, "t", "keyboard", check_space=False,
                 display=display) as session:
        take = session.begin()
        end = time.monotonic() + seconds
        moves = [spec.action("x+"), spec.action("hold")]
        while time.monotonic() < end:
            take.step(moves[take.steps % 2])
            time.sleep(1 / spec.control_hz)
        return take.save()


@contextlib.contextmanager
def live_view(spec, linger_s: float = 0.3, **options):
    """A display and a protocol client connected to it; after the block, the client's last messages are let in
    before both close (the tests read what the client got afterwards)."""
    display = FoxgloveDisplay(spec, port=0, **options)
    client = LiveClient(display.url, keep_payloads=True)
    try:
        yield display, client
        time.sleep(linger_s)
    finally:
        client.close()
        display.close()


def video_frames(payloads):
    """Decode a live video stream from its first keyframe on, as the Foxglove app would."""
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    units = []
    for p in payloads:
        m = CompressedVideo()
        m.ParseFromString(p)
        units.append(m.data)
    first = next(k for k, u in enumerate(units) if is_keyframe(u))
    dec = VideoDecoder()
    return [dec.decode(u) for u in units[first:]]


def test_a_client_receives_every_stream_of_the_take_live(tmp_path):
    """Every stream arrives at its rate while the take runs, not held back to its end. The 200 ms delay target is
    bench/record.py's; here a bound a loaded machine still meets (a take's stream buffered to the end shows ~3 s)."""
    spec = load_task("pouring")
    with live_view(spec) as (display, client), Dataset(tmp_path / "ds", create=True) as ds:
        row = record(ds, spec, SyntheticRobot(spec, realtime=True, modalities=PAPER), display, 3.0)
        with Episode(ds.path_of(row)) as ep:
            assert sum(ep.recording["dropped"].values()) == 0
            recorded = ep.times("rgb")
    got = client.summary()
    for topic, rate in {"/rgb": 30, "/tactile": 15, "/depth/colour": 5, "/audio/level": 20, "/pose": 5,
                        "/action": 5}.items():
        assert topic in got, (topic, sorted(got))
        assert got[topic]["rate_hz"] == pytest.approx(rate, rel=0.1), (topic, got[topic])
        assert got[topic]["delay_p95_ms"] <= 1000, (topic, got[topic])
    first = min(t for t, _, _ in client.got["/rgb"])         # frames before the client subscribed never reach it;
    assert got["/rgb"]["messages"] == int((recorded >= first).sum())   # after that, every one does
    frames = video_frames([p for _, _, p in client.got["/rgb"]])
    assert len(frames) > 30 and frames[0].shape == (480, 640, 3)


def test_the_simulator_take_shows_its_stage_so_far(tmp_path):
    spec = load_task("pouring")
    with live_view(spec) as (display, client), Dataset(tmp_path / "ds", create=True) as ds:
        robot = SimRobot(spec, spec.resolve_params({}), {"sensors": {"rgb_size": (160, 120),
                                                                      "tactile_size": (100, 75)}}, realtime=True)
        record(ds, spec, robot, display, 2.0)
    import json
    stages = [json.loads(p) for _, _, p in client.got["/stage"]]
    assert stages and all(s["name"] in spec.stages for s in stages)
    assert {"/rgb", "/tactile", "/audio/level", "/action"} <= set(client.got)


def test_a_slow_display_drops_for_itself_never_for_the_file(tmp_path, monkeypatch):
    spec = load_task("pouring")
    show = FoxgloveDisplay._show

    def slow(self, *a):
        time.sleep(0.03)           # ~33 messages a second for ~70 offered: the display's queue overflows
        return show(self, *a)

    monkeypatch.setattr(FoxgloveDisplay, "_show", slow)
    with live_view(spec, 0.5, queue_size=8) as (display, client), Dataset(tmp_path / "ds", create=True) as ds:
        row = record(ds, spec, SyntheticRobot(spec, realtime=True, modalities=("rgb", "tactile", "audio")),
                     display, 3.0)
        with Episode(ds.path_of(row)) as ep:
            assert sum(ep.recording["dropped"].values()) == 0
            assert ep.streams["rgb"].count == pytest.approx(90, abs=4)
            assert all(s.decode().shape == (480, 640, 3) for s in ep.read("rgb")[-3:])
    assert display.dropped > 20
    # the live video lost frames, and still decodes: after a loss it resumes at a keyframe
    frames = video_frames([p for _, _, p in client.got["/rgb"]])
    assert frames and all(f.shape == (480, 640, 3) for f in frames)
    assert np.isfinite(frames[-1].astype(float)).all()
