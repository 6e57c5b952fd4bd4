"""Colour as h264 (collector/format/video.py): simulator frames round-trip at >= 40 dB, one access unit per frame in
Foxglove's layout (Annex B, SPS and PPS with every keyframe, a keyframe every second), and any frame decodes from the
nearest keyframe before it with a fresh decoder."""
import numpy as np
import pytest

import sim
from collector.errors import EpisodeError
from collector.format.video import START_CODE, VideoDecoder, VideoEncoder, decode_at, nal_types


@pytest.fixture(scope="module")
def frames():
    """45 rgb frames (1.5 s at 30 Hz) from the middle of a scripted peg insertion."""
    env = sim.make("peg_insertion")
    obs, info, expert = env.reset(0), env.info(), env.expert(0)
    out = []
    while len(out) < 45:
        if obs["t"] > 4.0:
            out += [np.ascontiguousarray(x) for _, x in obs["samples"].get("rgb", [])]
        signs = expert.act(obs, info)
        assert signs is not None
        obs, _, term, trunc, info = env.step(env.move_for(signs))
        assert not (term or trunc)
    return out[:45]


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return 10 * np.log10(255 ** 2 / max(mse, 1e-9))


def test_h264_round_trip_keyframes_and_seeking(frames):
    h, w = frames[0].shape[:2]
    enc = VideoEncoder(w, h, 30.0, crf=23)
    units, keys = zip(*(enc.encode(f) for f in frames))
    assert [k for k, key in enumerate(keys) if key] == [0, 30]               # one closed GOP a second
    for unit, key in zip(units, keys):
        assert unit.startswith(START_CODE)                                   # Annex B
        types = nal_types(unit)
        assert ({7, 8, 5} <= set(types)) if key else (5 not in types and 7 not in types)
    raw = sum(f.nbytes for f in frames)
    assert sum(map(len, units)) < raw / 100                                  # a still scene costs next to nothing
    dec = VideoDecoder()
    decoded = [dec.decode(u) for u in units]
    assert min(psnr(d, f) for d, f in zip(decoded, frames)) >= 40.0
    for k in (0, 17, 29, 30, 44):                                            # from the nearest keyframe only
        assert np.array_equal(decode_at(list(units), list(keys), k), decoded[k])
    with pytest.raises(EpisodeError):                                        # a P-frame alone: one clear error
        VideoDecoder().decode(units[5])
    with pytest.raises(EpisodeError):
        enc.encode(frames[0][:, :-2])
