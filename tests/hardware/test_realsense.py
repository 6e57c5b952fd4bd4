"""The RealSense backend through pyrealsense2's own pipeline, alignment and frame queues, with no camera attached.

A software_device (a virtual camera whose frames we inject, with frame numbers and timestamps) is recorded by
librealsense's recorder into a file, which the backend plays back through rs.pipeline in real time, exactly as it
streams a D4xx. (pyrealsense2 2.59.1 cannot put the software device into a pipeline directly: its context holds
software devices by weak reference only, so query_devices never lists one.)
Colour runs at 30 Hz and depth at 15 Hz; colour frames 12 and 13 are dropped by the "camera", a 300 ms hiccup comes
after frame 25, and the file's end is the camera disappearing mid-take."""
import time

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from collector.format.dataset import Dataset  # noqa: E402
from collector.format.episode import open_episode  # noqa: E402
from collector.format.spec import load_task  # noqa: E402
from collector.record.clock import Clock  # noqa: E402
from collector.record.devices.base import DeviceError  # noqa: E402
from collector.record.devices.probe import check_streams  # noqa: E402
from collector.record.devices.realsense import RealSense  # noqa: E402
from collector.record.devices.synthetic import SyntheticRobot  # noqa: E402
from collector.record.recorder import RecorderConfig, Session  # noqa: E402

W, H, FX = 64, 48, 500.0
COLOUR_FRAMES, DROPPED, HICCUP_AFTER = 45, (12, 13), 25
STEP_COLUMN, SHIFT_M, DEPTH_MM = 32, 0.02, 1000      # depth's edge moves FX * SHIFT_M / 1 m = 10 px once aligned


def _stream(sensor, kind, uid, fps, fmt, bpp):
    intr = rs.intrinsics()
    intr.width, intr.height, intr.ppx, intr.ppy, intr.fx, intr.fy = W, H, W / 2, H / 2, FX, FX
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt, vs.intrinsics = (
        kind, 0, uid, W, H, fps, bpp, fmt, intr)
    return sensor.add_video_stream(vs)


def _frame(profile, pixels, number, t_ms):
    f = rs.software_video_frame()
    f.pixels, f.bpp, f.stride = pixels, pixels.itemsize * (3 if pixels.ndim == 3 else 1), W * pixels.strides[1]
    f.timestamp, f.domain, f.frame_number, f.profile = t_ms, rs.timestamp_domain.system_time, number, profile
    return f


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A take of the virtual camera as librealsense records it (frames paced in real time: playback follows)."""
    path = tmp_path_factory.mktemp("rs") / "virtual-d435.db3"
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "Virtual D435")
    dev.register_info(rs.camera_info.serial_number, "000000000001")
    depth_sensor, colour_sensor = dev.add_sensor("Stereo Module"), dev.add_sensor("RGB Camera")
    depth = _stream(depth_sensor, rs.stream.depth, 0, 15, rs.format.z16, 2)
    colour = _stream(colour_sensor, rs.stream.color, 1, 30, rs.format.rgb8, 3)
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    ext = rs.extrinsics()
    ext.rotation, ext.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [SHIFT_M, 0, 0]
    depth.register_extrinsics_to(colour, ext)
    recorder = rs.recorder(str(path), dev)
    sensors = recorder.query_sensors()
    for s, p in zip(sensors, (depth, colour)):
        s.open(p)
        s.start(lambda f: None)
    depth_image = np.zeros((H, W), np.uint16)
    depth_image[:, :STEP_COLUMN] = DEPTH_MM                     # near on the left, nothing on the right
    t0, start = 1_000_000.0, time.monotonic()
    for n in range(COLOUR_FRAMES):
        due = start + n / 30 + (0.3 if n > HICCUP_AFTER else 0)
        time.sleep(max(0.0, due - time.monotonic()))
        t_ms = t0 + (due - start) * 1000
        if n % 2 == 0:
            depth_sensor.on_video_frame(_frame(depth.as_video_stream_profile(), depth_image, n // 2, t_ms))
        if n not in DROPPED:
            colour_sensor.on_video_frame(_frame(colour.as_video_stream_profile(),
                                                np.full((H, W, 3), n, np.uint8), n, t_ms))
    for s in sensors:
        s.stop()
        s.close()
    del recorder, sensors          # closes the file
    return path


def camera(path, **kw):
    return RealSense(str(path), size=(W, H), fps=30, depth_fps=15, timeout_s=0.6, **kw)


def test_colour_and_aligned_depth_at_their_own_rates_until_the_camera_goes(recording):
    cam = camera(recording)
    clock = Clock()
    for s in cam.streams():
        s.connect(clock)
    depth_frames = []
    original = cam.depth.read

    def keep(read=original):
        f = read()
        depth_frames.append(f)
        return f
    cam.depth.read = keep
    try:
        colour, depth = check_streams(cam.streams(), clock, 4.0)
    finally:
        cam.color.disconnect()
    assert cam.depth_mm == pytest.approx(1.0)                      # depth units read from the device: 1 mm
    # colour: the camera's own drops counted from its frame numbers; 30 Hz with a 300 ms hiccup
    assert colour.dropped >= len(DROPPED) and 30 <= colour.frames <= COLOUR_FRAMES - len(DROPPED)
    assert 15 < colour.rate_hz < 34 and colour.longest_gap_s > 0.25
    # depth: each 15 Hz frame handed over once, though the pipeline repeats it in the 30 Hz framesets
    numbers = [f.seq for f in depth_frames]
    assert numbers == sorted(set(numbers)) and 14 <= len(numbers) <= COLOUR_FRAMES // 2 + 1
    assert 7 < depth.rate_hz < 17
    # aligned to colour through rs.align: the near/far edge moved by the extrinsic shift (10 px), in millimetres
    d = depth_frames[-1].value
    assert d.dtype == np.uint16 and d.shape == (H, W) and set(np.unique(d)) <= {0, DEPTH_MM}
    edge = int(np.argmax(d[H // 2] == 0))
    assert abs(edge - STEP_COLUMN) >= 5, edge
    # the file's end is the camera gone: one line naming it, no traceback
    assert colour.error == "RealSense " + str(recording) + ": no frames for 0.6 s (unplugged?)"


def test_recorder_keeps_the_take_when_the_camera_disappears(recording, tmp_path):
    spec = load_task("peg_insertion")
    cam = camera(recording)
    robot = SyntheticRobot(spec, realtime=True, modalities=[])     # the arm's pose only; the camera is the test
    notices = []
    with Dataset(tmp_path / "ds", create=True) as ds:
        with Session(ds, spec, spec.resolve_params({}), robot, "test", "keyboard", extra_sensors=cam.streams(),
                     config=RecorderConfig(end_wait_s=0.5), on_notice=notices.append) as s:
            take = s.begin()
            hold = spec.hold
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                take.step(hold)
                time.sleep(0.2)
            row = take.save()
        ep = open_episode(ds.path_of(row))
        rgb, depth = ep.read("rgb"), ep.read("depth")
        logs = [m.value for m in ep.read("log")]
        recording_meta = ep.recording
    assert row.recording_status == "complete-with-stalls"
    assert len(rgb) >= 25 and len(depth) >= 12 and recording_meta["dropped"]["rgb"] >= len(DROPPED)
    assert rgb[-1].value.shape == (H, W, 3) and depth[-1].value.dtype == np.uint16
    assert any("sensor rgb died" in t and "no frames for 0.6 s (unplugged?)" in t for t in logs), logs
    assert any("rgb" in n for n in notices)


def test_a_missing_recording_or_camera_is_one_line():
    with pytest.raises(DeviceError, match="RealSense recording /nonexistent.bag: no such file"):
        RealSense("/nonexistent.bag").start(Clock())
    with pytest.raises(DeviceError, match="no Intel RealSense camera found|RealSense 42 not found"):
        RealSense("42").start(Clock())
