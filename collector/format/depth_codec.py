"""Depth (uint16 millimetres) predicted before zstd: the "delta" encoding of collector.format.codecs.

Each pixel is stored as its difference from its left neighbour (the first column: from the pixel above), plus 128
so that small differences leave the high byte 0; the low bytes and then the high bytes go to zstd as two planes.
On sensor noise that halves the bytes of plain zstd (bench/encoding_study.py: 4.9x vs 1.9x on the synthetic source).
`step_mm` > 1 stores depth in steps of that size, rounded: with 3 mm steps every pixel is within 1 mm of the
original and the ratio rises to 7.8x. Frames stay independent (no keyframes needed).
"""
from __future__ import annotations

import numpy as np
import zstandard

from ..errors import EpisodeError

# zstd-1 for exact depth; on steps zstd-3 packs 6 % smaller at the same speed (measured on simulator and synthetic
# depth), while on exact depth level 3 is both slower and larger
_C = {1: zstandard.ZstdCompressor(level=1), 3: zstandard.ZstdCompressor(level=3)}
_D = zstandard.ZstdDecompressor()


def max_error_mm(step_mm: int) -> int:
    return step_mm // 2


def pack(depth_mm: np.ndarray, step_mm: int = 1) -> bytes:
    d = np.asarray(depth_mm)
    if d.dtype != np.uint16 or d.ndim != 2:
        raise EpisodeError(f"depth frame {d.shape} {d.dtype}: expected H x W uint16 millimetres")
    if step_mm > 1:   # nearest step (d + step//2) // step, which still fits uint16 once multiplied back
        d = ((d.astype(np.uint32) + step_mm // 2) // step_mm).astype(np.uint16)
    r = d.copy()
    r[:, 1:] -= d[:, :-1]           # uint16 arithmetic wraps, and unwraps the same way on decoding
    r[1:, 0] -= d[:-1, 0]
    planes = (r + np.uint16(128)).astype("<u2").view(np.uint8).reshape(-1, 2).T
    return _C[3 if step_mm > 1 else 1].compress(np.ascontiguousarray(planes).tobytes())


def unpack(data: bytes, shape: tuple[int, int], step_mm: int = 1) -> np.ndarray:
    h, w = shape
    try:
        raw = _D.decompress(data, max_output_size=2 * h * w)
    except zstandard.ZstdError as e:
        raise EpisodeError(f"depth frame does not decompress ({e})") from None
    if len(raw) != 2 * h * w:
        raise EpisodeError(f"depth frame holds {len(raw)} bytes, not {2 * h * w} for {w}x{h}")
    r = np.ascontiguousarray(np.frombuffer(raw, np.uint8).reshape(2, -1).T).view("<u2").reshape(h, w)
    r = r - np.uint16(128)
    r[:, 0] = np.cumsum(r[:, 0], dtype=np.uint16)
    d = np.cumsum(r, axis=1, dtype=np.uint16)
    if step_mm > 1:
        d = np.minimum(d.astype(np.uint32) * step_mm, 65535).astype(np.uint16)
    return d
