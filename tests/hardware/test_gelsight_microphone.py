"""GelSight Mini through OpenCV's VideoCapture on a video file (no UVC camera here), and the microphone through
sounddevice/PortAudio: streamed where PortAudio offers an input, else the one-line answer a lab would get."""
import cv2
import numpy as np
import pytest

from collector.record.clock import Clock
from collector.record.devices.base import DeviceError
from collector.record.devices.gelsight import GelSight
from collector.record.devices.probe import audio_inputs, check_streams

FRAMES = 30


@pytest.fixture(scope="module")
def gel_video(tmp_path_factory):
    """A GelSight-like clip at a size other than 400x300: marker dots on a grey gel, frame k shifted k px."""
    path = tmp_path_factory.mktemp("gel") / "gel.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (320, 240))
    assert out.isOpened()
    for k in range(FRAMES):
        bgr = np.full((240, 320, 3), (40, 120, 200), np.uint8)        # BGR: a blue-ish channel order check
        for y in range(20, 240, 40):
            for x in range(20, 320, 40):
                cv2.circle(bgr, (x + k % 10, y), 4, (0, 0, 0), -1)
        out.write(bgr)
    out.release()
    return path


def test_gelsight_frames_through_opencv_until_the_source_ends(gel_video):
    gel = GelSight(str(gel_video))
    clock = Clock()
    gel.connect(clock)
    frames = []
    try:
        while True:
            try:
                frames.append(gel.read())
            except DeviceError as e:
                end = str(e)
                break
    finally:
        gel.disconnect()
    assert len(frames) == FRAMES
    img = frames[0].value
    assert img.shape == (300, 400, 3) and img.dtype == np.uint8          # resized to the paper's 400x300
    r, g, b = np.median(img.reshape(-1, 3), axis=0)
    assert r > 150 and b < 90                                            # BGR from OpenCV -> RGB for the episode
    assert not np.array_equal(frames[0].value, frames[5].value)          # the markers moved
    assert all(a.t_ns <= b.t_ns for a, b in zip(frames, frames[1:]))
    assert end == f"GelSight {str(gel_video)!r}: the camera stopped delivering frames"


def test_gelsight_missing_camera_is_one_line(capfd):
    with pytest.raises(DeviceError, match=r"GelSight: no camera at 7 \(see --tactile-device"):
        GelSight("7").connect(Clock())
    assert "WARN" not in capfd.readouterr().err                          # OpenCV's backend warnings kept quiet


def test_microphone_streams_or_says_why_not():
    pytest.importorskip("sounddevice")
    from collector.record.devices.microphone import Microphone
    mic = Microphone()
    inputs = audio_inputs()
    clock = Clock()
    if not inputs:   # this machine: PortAudio loads, but lists no input (no sound card in a container)
        with pytest.raises(DeviceError, match="microphone: PortAudio lists no audio input on this machine"):
            mic.connect(clock)
        return
    mic.connect(clock)
    try:
        (audio,) = check_streams([mic], clock, 1.5)
    finally:
        mic.disconnect()
    assert audio.ok and 30000 < audio.rate_hz < 60000, audio.as_dict()
