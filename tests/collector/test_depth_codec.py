"""Predicted depth (collector/format/depth_codec.py): exact without steps, within step/2 mm with them, and smaller
than plain zstd on the synthetic source's noisy depth; damage is one clear error."""
import numpy as np
import pytest
import zstandard

from collector.errors import EpisodeError
from collector.format.depth_codec import max_error_mm, pack, unpack
from collector.record.synthetic import SyntheticSource


def test_round_trips_and_ratio():
    rng = np.random.default_rng(0)
    frames = [f for f in SyntheticSource().depth[:4]]
    frames += [rng.integers(0, 65536, (48, 64), dtype=np.uint16),                  # edges: the whole range
               np.full((5, 7), 65535, np.uint16), np.zeros((1, 1), np.uint16)]
    for d in frames:
        assert np.array_equal(unpack(pack(d), d.shape), d)
        for step in (2, 3, 5):
            err = np.abs(unpack(pack(d, step), d.shape, step).astype(np.int64) - d)
            assert err.max() <= max_error_mm(step) + (1 if d.max() == 65535 else 0)   # the top clips at 65535
    syn = frames[:4]
    plain = sum(len(zstandard.ZstdCompressor(level=1).compress(d.tobytes())) for d in syn)
    assert sum(len(pack(d)) for d in syn) < plain / 2
    assert sum(len(pack(d, 3)) for d in syn) < sum(len(pack(d)) for d in syn) / 1.4


def test_bad_frames_are_one_clear_error():
    d = SyntheticSource().depth[0]
    with pytest.raises(EpisodeError):
        pack(d.astype(np.float32))
    with pytest.raises(EpisodeError):
        unpack(pack(d)[:-10], d.shape)
    with pytest.raises(EpisodeError):
        unpack(pack(d), (d.shape[0] - 1, d.shape[1]))
