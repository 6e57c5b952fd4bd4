"""What every stream of an episode shows at a control step, decoded only when asked and kept in an LRU cache.

Opening reads the MCAP summary and message indexes only; a frame is read (one indexed chunk) and decoded the first
time a step needs it. The frame shown at step k is the stream's latest message at or before the moment action k was
chosen: what the operator (and the policy) saw when deciding. The viewer shows a step as one composite picture of
captioned tiles, one per stream, cached per step and built from the cached tiles.

Any robot's episode reads the same way: every camera of the spec (image or depth, whatever its name and codec) and
then any other camera the file holds get a tile, in the spec's modality order; a stream the spec lists that the file
lacks (an import that skipped a missing video) gets a tile saying so. A control step is a named action or a
continuous action vector; vector streams (the state, a wrench) are sampled at the control steps for the charts.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from threading import RLock

import cv2
import numpy as np

from collector import Episode
from collector.format.codecs import VIDEO

VISUAL = ("image", "depth")
MISSING_GREY = 48   # a missing stream's tile: dark grey, so it reads as a placeholder, not as a black frame


@dataclass(frozen=True)
class MediaConfig:
    max_width: int = 480            # frames are shown at most this wide
    audio_window_s: float = 3.0     # the model's audio history
    spectrogram_size: tuple[int, int] = (480, 160)   # width, height
    n_fft: int = 1024
    db_range: tuple[float, float] = (-100.0, -20.0)  # dB re full scale, fixed so colours compare across steps
    cache_frames: int = 512
    # the current step's streams go to the browser as ONE picture of captioned tiles: the browser's cost per
    # scrub is per image (message, decode, React update), not per pixel
    tile_size: tuple[int, int] = (240, 180)          # width, height of one stream's tile
    columns: int = 2                                 # tiles per row: 2 × 240 = the streams panel's width
    max_rows: int = 4    # more tiles than columns × max_rows: more (smaller) columns, the picture as wide
    cache_composites: int = 64
    jpeg_quality: int = 80


def named_actions(ep: Episode) -> bool:
    """Whether the episode's control steps are named actions (its spec may declare both kinds): its first /action
    message says."""
    if not ep.spec.discrete:
        return False
    t = ep.times("action") if "action" in ep.streams else ()
    first = ep.read("action", int(t[0]), int(t[0]) + 1) if len(t) else []
    return not first or "action" in first[0].message


def declaration(spec, stream: str):
    """The spec's declaration of a vector stream ([action], [state] or a vector sensor's), or None."""
    if stream in ("action", "state"):
        return spec.action_vector if stream == "action" else spec.state
    return spec.sensors[stream].vector if stream in spec.sensors else None


def element_names(ep: Episode, stream: str, width: int) -> list[str]:
    """A vector's element names: the spec's, else the channel's (msbot.names), else numbered."""
    vec = declaration(ep.spec, stream)
    names = list(vec.names) if vec is not None else []
    if len(names) != width and stream in ep.streams:
        names = ep.names(stream)
    return names if len(names) == width else [f"{stream}[{k}]" for k in range(width)]


class LRU:
    def __init__(self, size: int):
        self.size, self.items = size, OrderedDict()

    def get(self, key, make):
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key]
        value = self.items[key] = make()
        if len(self.items) > self.size:
            self.items.popitem(last=False)
        return value


class EpisodeMedia:
    def __init__(self, path: str | Path, config: MediaConfig = MediaConfig()):
        self.config = config
        self.ep = Episode(path)
        self.spec = self.ep.spec
        self.meta = self.ep.meta
        self.step_ns = self.ep.times("action") if "action" in self.ep.streams else np.zeros(0, np.uint64)
        self.n_steps = len(self.step_ns)
        # named actions (MS-Bot's moves): their ids; a continuous [action]: the vector of every step
        self.discrete = named_actions(self.ep)
        self.actions = self.ep.actions() if self.n_steps and self.discrete else np.zeros(0, np.int64)
        self.action_values = self.ep.action_values() if self.n_steps and not self.discrete else \
            np.zeros((self.n_steps, 0))
        order = {m: i for i, m in enumerate(self.spec.modalities)}
        by_order = sorted(self.ep.streams.values(), key=lambda s: (order.get(s.name, len(order)), s.name))
        have = {s.name for s in by_order if s.count}
        kind_of = {m: self.spec.kind(m) for m in self.spec.modalities}
        kind_of.update({s.name: s.kind for s in by_order})
        listed = [m for m in self.spec.modalities if m not in have] + [s.name for s in by_order if s.count]
        listed = sorted(dict.fromkeys(listed), key=lambda m: (order.get(m, len(order)), m))
        # what the spec lists and the file lacks (or holds no message of): shown as such, never an error
        self.missing = [m for m in self.spec.modalities if m not in have]
        if self.spec.state is not None and "state" not in have:
            self.missing.append("state")
        self.visual = [m for m in listed if kind_of[m] in VISUAL]             # tiles, missing ones too
        self.audio = [m for m in listed if kind_of[m] == "audio"]
        self.vectors = sorted((m for m in listed if kind_of[m] == "vector" and m in have), key=lambda m: m != "state")
        self._cache = LRU(config.cache_frames)
        self._vectors: dict[str, np.ndarray] = {}
        self._composites = LRU(config.cache_composites)
        self._audio: dict[str, dict[int, np.ndarray]] = {s: {} for s in self.audio}   # message index -> pcm
        self._rate: dict[str, int] = {}
        self._depth_range: dict[str, tuple[float, float]] = {}
        self._video: dict[str, tuple[int, list]] = {}   # video stream -> (first index, the samples of its last read)
        self._lock = RLock()

    def close(self):
        self.ep.close()

    @property
    def streams(self) -> list[str]:
        return self.visual + self.audio

    def step_time(self, step: int) -> int:
        return int(self.step_ns[min(max(step, 0), self.n_steps - 1)]) if self.n_steps else self.ep.start_ns

    def action_name(self, step: int) -> str:
        """The step's action as text: a named action's name, or the action vector, compactly."""
        if not self.n_steps:
            return "-"
        step = min(max(step, 0), self.n_steps - 1)
        if not self.discrete:
            return "[" + ", ".join(f"{v:.{d}f}" for v, d in zip(self.action_values[step], self._decimals)) + "]"
        return self.spec.action(int(self.actions[step])).name

    @cached_property
    def _decimals(self) -> list[int]:
        """Decimals per action element: three significant digits of its largest value in the episode (degrees
        -45.1, radians 0.70, a gripper's percent 80), so one line holds even a humanoid's vector."""
        peak = np.nanmax(np.abs(self.action_values), axis=0) if self.n_steps else np.zeros(0)
        return [int(np.clip(2 - np.floor(np.log10(p)), 0, 4)) if np.isfinite(p) and p > 0 else 0 for p in peak]

    def vector_names(self, stream: str) -> list[str]:
        return element_names(self.ep, stream, self.vector(stream).shape[1])

    def vector_units(self, stream: str) -> list[str]:
        vec, width = declaration(self.spec, stream), self.vector(stream).shape[1]
        return list(vec.units) if vec is not None and len(vec.units) == width else [""] * width

    def vector(self, stream: str) -> np.ndarray:
        """A vector stream at every control step (n_steps, D): its latest sample at or before the step, as for
        frames (the first sample before it arrived); the action vector itself for "action"."""
        with self._lock:
            if stream not in self._vectors:
                self._vectors[stream] = self._vector(stream)
            return self._vectors[stream]

    def _vector(self, stream: str) -> np.ndarray:
        if stream == "action":
            return self.action_values
        t, values = self.ep.vectors(stream)
        if not len(t) or not self.n_steps:
            return np.zeros((self.n_steps, values.shape[1] if values.ndim == 2 else 0))
        i = np.clip(np.searchsorted(t, self.step_ns.astype(np.int64), side="right") - 1, 0, len(t) - 1)
        return values[i]

    def frame_index(self, stream: str, step: int) -> int | None:
        if stream in self.missing:
            return None
        t = self.ep.times(stream)
        i = int(np.searchsorted(t, self.step_time(step), side="right")) - 1
        return i if i >= 0 else (0 if len(t) else None)

    def view(self, stream: str, step: int, size: tuple[int, int] | None = None) -> np.ndarray:
        """The H×W×3 uint8 picture of `stream` at `step` (frame, colour-mapped depth or spectrogram), at most
        `max_width` wide, or fitted into `size` (width, height; a spectrogram fills it)."""
        with self._lock:
            if stream in self.missing:
                return self._placeholder(stream, size)
            if stream in self.audio:
                size = size or self.config.spectrogram_size
                return self._cache.get((stream, "spec", step, size), lambda: self._spectrogram(stream, step, size))
            i = self.frame_index(stream, step)
            if i is None:
                return self._blank(size)
            return self._cache.get((stream, i, size), lambda: self._frame(stream, i, size))

    def composite(self, step: int) -> np.ndarray:
        """Every stream at `step` in one picture: captioned tiles, `columns` per row; a lone last tile spans
        the row. Only the frames of this step are decoded."""
        with self._lock:
            return self._composites.get(step, lambda: self._compose(step))

    def caption(self, stream: str) -> str:
        if stream in self.missing:
            return f"{stream}: missing"
        return f"{stream}: last {self.config.audio_window_s:g} s" if stream in self.audio else stream

    def grid(self) -> tuple[int, tuple[int, int]]:
        """Columns and tile size. The picture is always `columns` tiles wide (the panel's width): one or two
        streams stack in one column of larger tiles (the panel is tall), up to `columns` × `max_rows` fill that
        many columns, more get more (smaller) columns."""
        (tw, th), cols = self.config.tile_size, self.config.columns
        n = len(self.streams)
        wanted = 1 if n <= 2 else max(cols, -(-n // self.config.max_rows))
        wide = tw * cols
        return wanted, (wide // wanted, th * wide // (wanted * tw))

    # -- rendering
    def _compose(self, step: int) -> np.ndarray:
        cols, (tw, th) = self.grid()
        streams = self.streams
        rows = [streams[k:k + cols] for k in range(0, len(streams), cols)] or [[]]
        out = np.zeros((th * len(rows), tw * cols, 3), np.uint8)
        for r, row in enumerate(rows):
            w = tw * cols // len(row) if row else 0
            for c, s in enumerate(row):
                tile = self.view(s, step, (w, th))
                y, x = r * th + (th - tile.shape[0]) // 2, c * w + (w - tile.shape[1]) // 2
                out[y:y + tile.shape[0], x:x + tile.shape[1]] = tile
                _label(out, self.caption(s), x + 3, y + 3)   # on the picture, where a tile is narrower than its cell
        return out

    def _blank(self, size: tuple[int, int] | None = None):
        w, h = size or (self.config.max_width, self.config.max_width * 3 // 4)
        return np.zeros((h, w, 3), np.uint8)

    def _placeholder(self, stream: str, size: tuple[int, int] | None) -> np.ndarray:
        """The tile of a stream the spec lists and the file lacks: grey, saying so in its middle."""
        img = self._blank(size)
        img[:] = MISSING_GREY
        h, w = img.shape[:2]
        _label(img, "not in this episode", max(w // 2 - 60, 3), h // 2 - 8)
        return img

    def _sample(self, stream: str, i: int):
        """Message i of the stream. Video is read a second ahead and kept: the next steps of playback or of
        scrubbing forward continue its decoder (one frame each) instead of decoding again from the keyframe."""
        times = self.ep.times(stream)
        if self.ep.encoding(stream).partition(":")[0] not in VIDEO:
            t = int(times[i])
            got = self.ep.read(stream, t, t + 1)
            return got[-1] if got else None
        first, run = self._video.get(stream, (0, []))
        if not first <= i < first + len(run):
            ahead = min(i + max(1, self.ep.gop(stream) or 30), len(times) - 1)
            run = self.ep.read(stream, int(times[i]), int(times[ahead]) + 1)
            first = i
            self._video[stream] = (first, run)
        return run[i - first] if i - first < len(run) else None

    def _frame(self, stream: str, i: int, size: tuple[int, int] | None) -> np.ndarray:
        sample = self._sample(stream, i)
        if sample is None:
            return self._blank(size)
        value = sample.decode()
        img = self._colour_depth(stream, value) if sample.kind == "depth" else value
        return _fit(img, size, enlarge=True) if size else _fit(img, (self.config.max_width, 1 << 30))

    def _colour_depth(self, stream: str, mm: np.ndarray) -> np.ndarray:
        """Depth in millimetres through a colour map whose range is fixed per episode (from the first frame seen),
        so the same distance has the same colour at every step. 0 (no reading) is black."""
        if stream not in self._depth_range:
            valid = mm[mm > 0]
            lo, hi = (np.percentile(valid, [2, 98]) if valid.size else (0, 1))
            self._depth_range[stream] = (float(lo), float(max(hi, lo + 1)))
        lo, hi = self._depth_range[stream]
        scaled = np.clip((mm.astype(np.float32) - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
        rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
        rgb[mm == 0] = 0
        return rgb

    def audio_window(self, stream: str, step: int) -> tuple[np.ndarray, int]:
        """The int16 samples in the window before the step (zero-padded before the episode start), and the rate."""
        t = self.step_time(step)
        chunks = self._audio_between(stream, t - int(self.config.audio_window_s * 1e9), t)
        rate = self._rate.get(stream, 44100)
        want = int(self.config.audio_window_s * rate)
        pcm = np.concatenate(chunks)[-want:] if chunks else np.zeros(0, np.int16)
        return np.concatenate([np.zeros(want - len(pcm), np.int16), pcm]), rate

    def prefetch_audio(self, step: int, stop=lambda: False, piece_s: float = 0.5):
        """Read the audio around a step ahead of need (an audio read decompresses whole mixed chunks), in short
        pieces so that `stop()` (a newer step wanted) interrupts it quickly."""
        t, w, piece = self.step_time(step), int(self.config.audio_window_s * 1e9), int(piece_s * 1e9)
        for start in list(range(t, t + w, piece)) + list(range(t - piece, t - w - piece, -piece)):
            if stop():
                return
            with self._lock:
                for s in self.audio:
                    if s not in self.missing:
                        self._audio_between(s, start, start + piece)

    def _audio_between(self, stream: str, start_ns: int, end_ns: int) -> list[np.ndarray]:
        """Audio messages with start <= t <= end, each read from the file once: scrubbing by a step reads only
        the new 0.2 s, not the whole window again."""
        times, have = self.ep.times(stream), self._audio[stream]
        i0 = int(np.searchsorted(times, start_ns, side="left"))
        i1 = int(np.searchsorted(times, end_ns, side="right"))
        missing = [i for i in range(i0, i1) if i not in have]
        if missing:
            index = {int(times[i]): i for i in missing}
            for sample in self.ep.read(stream, int(times[missing[0]]), int(times[missing[-1]]) + 1):
                i = index.get(sample.t_ns)
                if i is not None:
                    have[i] = sample.value
                    self._rate.setdefault(stream, int(sample.message.sample_rate))
        return [have[i] for i in range(i0, i1) if i in have]

    def _spectrogram(self, stream: str, step: int, size: tuple[int, int]) -> np.ndarray:
        pcm, _ = self.audio_window(stream, step)
        n = self.config.n_fft
        hop = n // 2
        x = pcm.astype(np.float32) / 32768.0
        frames = np.lib.stride_tricks.sliding_window_view(x, n)[::hop] * np.hanning(n).astype(np.float32)
        power = np.abs(np.fft.rfft(frames, axis=1)) / (n / 4)
        db = 20 * np.log10(power + 1e-9)
        lo, hi = self.config.db_range
        scaled = np.clip((db - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8).T[::-1]  # low freq at bottom
        w, h = size
        img = cv2.resize(np.ascontiguousarray(scaled), (w, h), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(cv2.applyColorMap(img, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def _fit(img: np.ndarray, box: tuple[int, int], enlarge: bool = False) -> np.ndarray:
    """Scale to fit in box (width, height), keeping the aspect ratio."""
    h, w = img.shape[:2]
    scale = min(box[0] / w, box[1] / h)
    if scale < 1 or (enlarge and scale > 1):
        img = cv2.resize(img, (max(1, round(w * scale)), max(1, round(h * scale))),
                         interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    return np.ascontiguousarray(img)


def _label(img: np.ndarray, text: str, x: int, y: int, scale: float = 0.4):
    """A small caption, white on a dark box, drawn into img at its top-left corner (x, y)."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(img, (x, y), (x + w + 6, y + h + base + 4), (0, 0, 0), cv2.FILLED)
    cv2.putText(img, text, (x + 3, y + h + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
