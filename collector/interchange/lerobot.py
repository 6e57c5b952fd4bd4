"""Export a curated dataset as a LeRobotDataset v3.0 directory.

Layout (episodes back to back; a data or video file is closed at the first episode boundary after it reaches
--data-file-mb (100) or --video-file-mb (500), LeRobot's sizes, and the next one is file-YYY+1, 1000 files to a
chunk; every episode's row names its files):
  meta/info.json                     codebase_version "v3.0", fps, robot_type, features, totals, path templates,
                                     splits (train episodes first: {"train": "0:k", "validation": "k:n"}), and an
                                     "msbot" block describing everything below that LeRobot has no word for
  meta/tasks.parquet                 task (index, as pandas reads it), task_index, task_name, parameters (JSON),
                                     description; one task per (task, parameter setting)
  meta/episodes/chunk-000/file-000.parquet
                                     episode_index, tasks, length, data/ and videos/<key>/ chunk and file indices,
                                     dataset_from_index/to_index, videos/<key>/from_timestamp/to_timestamp,
                                     meta/episodes/ indices, stats/<feature>/<stat>, and msbot/source_episode,
                                     msbot/label_revision, msbot/label_source, msbot/label_author, msbot/split,
                                     msbot/parameters (JSON)
  meta/stats.json                    mean, std, min, max, count of every numeric feature over all frames; for
                                     videos per channel, from sampled frames, in [0, 1] (depth: mm / 4095)
  data/chunk-XXX/file-YYY.parquet    one row per frame, one row group per episode
  videos/observation.images.<stream>/chunk-XXX/file-YYY.mp4

Frames. At the task's control rate (--fps 5) there is one frame per control step, at the step's action time.
At any other rate (--fps 30) frames lie on a regular grid from the first action to the end of the last step
(its action time plus one control period), and each frame carries the action in force (held for the step).
A frame at time T shows, per sensor stream, the latest sample captured strictly before T (what the policy had seen
when it chose the action; the preamble of every msbot model), or the stream's first sample when none precedes T.
The pose (or state) is proprioception recorded with the action, so observation.state is the latest one at or
before T.
`timestamp` is frame_index / fps as LeRobot requires; `source_time` keeps T on the recording's own clock (seconds
since the episode's first message), which LeRobot would otherwise discard.

Features (a task of named actions, MS-Bot's):
  action               float32 [dx_m, dy_m, dz_m, dphi_rad]: the chosen action's move
  action.id            int64 the action's id in the task spec (names: info.json msbot.actions)
  observation.state    float32 [x_m, y_m, z_m, phi_rad]: the gripper pose
A task whose actions are continuous vectors (any robot: joint positions, a gripper opening) has instead
  action               float32 [D]: the step's action vector whole, named by the spec's [action] (no action.id)
  observation.state    float32 [S]: the /state vector at or before T, named by the spec's [state] (absent
                       without one)
and info.json's msbot block describes both ("action", "state": names, units, gripper, mode). Every feature below
is the same for both kinds.
  observation.<stream> float32 [D]: a vector sensor of the spec (a wrench, joint efforts), its latest reading
                       strictly before T, named by its [sensors.NAME] table
  observation.stage    int64 the stage label of the frame's step (names: msbot.stages)
  observation.audio    float32 [N]: the last N = audio_window_s * 16000 samples before T, resampled from the
                       microphone's rate to 16 kHz (polyphase), scaled to [-1, 1), zero-padded before the first
                       sample. With the default window of one control period, consecutive 5 fps frames tile the
                       signal exactly; LeRobot's delta_timestamps then give a longer history (e.g. the paper's 3 s).
  language_persistent  list of {role, content, style, timestamp, camera, tool_calls}, the same on every frame of an
                       episode: one row per labelled stage segment, style "subtask", content the stage name,
                       timestamp the segment's first frame (seconds, episode time).
  observation.images.<stream>   video. RGB and tactile: yuv420p (h264, or AV1 with --vcodec av1).
                       Depth: lossless HEVC, gray12le: the decoded 12-bit value IS the depth in millimetres
                       (exact for 0..4095 mm; farther readings are clipped to 4095; 0 = no reading). Read it with
                       PyAV as frame.to_ndarray(format="gray12le"); an 8-bit RGB decoder sees mm / 16.
Output is written to OUT.tmp and renamed to OUT when complete.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from collector import DEFAULT_PREFERENCE, Dataset, Episode, UserError
from collector.interchange.mcap_copy import finish_output, prepare_output, select

CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DEPTH_MAX_MM = 4095
VIDEO_CODECS = {"h264": ("libx264", {"crf": "20", "preset": "veryfast"}),
                "av1": ("libsvtav1", {"crf": "30", "preset": "10"})}
ACTION_NAMES = ["dx_m", "dy_m", "dz_m", "dphi_rad"]
STATE_NAMES = ["x_m", "y_m", "z_m", "phi_rad"]


@dataclass
class LeRobotExportConfig:
    fps: int | None = None                 # None: the task's control rate (one frame per step)
    only_accepted: bool = False
    prefer: tuple[str, ...] = DEFAULT_PREFERENCE
    split: tuple[int, int] | None = (20, 10)
    task: str | None = None
    seed: int = 0
    vcodec: str = "h264"
    gop: int = 2                           # LeRobot's choice: cheap random access to any frame
    audio_rate: int = 16000
    audio_window_s: float | None = None    # None: one control period
    stats_frames: int = 20                 # video frames sampled per episode and stream for the stats
    language: bool = True                  # the language_persistent column (subtask spans); off for lerobot < 0.6
    data_file_mb: float = 100.0            # a file is closed at the first episode boundary past this size
    video_file_mb: float = 500.0


@dataclass
class LeRobotExportResult:
    out: Path
    episodes: int
    frames: int
    fps: int
    splits: dict


# ---------------------------------------------------------------- statistics

class RunningStats:
    """mean/std/min/max/count over the first axis (per vector element) or, for images, per channel."""

    def __init__(self):
        self.n = 0
        self.sum = self.sumsq = self.min = self.max = None

    def add(self, x: np.ndarray, axes=(0,)):
        x = np.asarray(x, np.float64)
        n = int(np.prod([x.shape[a] for a in axes]))
        s, ss = x.sum(axis=axes), (x * x).sum(axis=axes)
        lo, hi = x.min(axis=axes), x.max(axis=axes)
        if self.n == 0:
            self.sum, self.sumsq, self.min, self.max = s, ss, lo, hi
        else:
            self.sum, self.sumsq = self.sum + s, self.sumsq + ss
            self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)
        self.n += n

    def merge(self, other: "RunningStats"):
        if other.n:
            if self.n == 0:
                self.sum, self.sumsq, self.min, self.max = other.sum, other.sumsq, other.min, other.max
            else:
                self.sum, self.sumsq = self.sum + other.sum, self.sumsq + other.sumsq
                self.min, self.max = np.minimum(self.min, other.min), np.maximum(self.max, other.max)
            self.n += other.n

    def result(self, shape=None) -> dict:
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sumsq / self.n - mean * mean, 0.0))
        out = {"mean": mean, "std": std, "min": self.min, "max": self.max}
        out = {k: (np.reshape(v, shape) if shape else np.atleast_1d(v)).tolist() for k, v in out.items()}
        out["count"] = [self.n]
        return out


# ---------------------------------------------------------------- video

class FileIndex:
    """LeRobot v3's file numbering: file-YYY within chunk-XXX, CHUNKS_SIZE files to a chunk."""

    def __init__(self):
        self.chunk = self.file = 0

    def advance(self):
        self.file += 1
        if self.file == CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0


class DataFiles:
    """The frame rows: one row group per episode, a new parquet file once the current one reaches the limit."""

    def __init__(self, root: Path, schema, limit_mb: float):
        self.root, self.schema, self.limit = root, schema, limit_mb * 1e6
        self.index, self.sink, self.writer = FileIndex(), None, None

    def start_episode(self):
        if self.writer is not None and self.sink.tell() >= self.limit:
            self.close()
            self.index.advance()
        if self.writer is None:
            import pyarrow as pa
            import pyarrow.parquet as pq
            path = self.root / DATA_PATH.format(chunk_index=self.index.chunk, file_index=self.index.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.sink = pa.OSFile(str(path), "wb")
            self.writer = pq.ParquetWriter(self.sink, self.schema)

    def write(self, table):
        self.writer.write_table(table.cast(self.schema))

    def close(self):
        if self.writer is not None:
            self.writer.close()
            self.sink.close()
            self.writer = self.sink = None


class VideoFile:
    """One stream's episodes back to back in mp4 files (a new file once the current one reaches the limit); within a
    file, frame k has pts k (time base 1/fps)."""

    def __init__(self, root: Path, key: str, depth: bool, fps: int, cfg: LeRobotExportConfig):
        self.root, self.key, self.depth, self.fps, self.cfg = root, key, depth, fps, cfg
        self.index = FileIndex()
        self.container = self.stream = None
        self.frames = 0   # in the current file
        self.shape = None

    @property
    def path(self) -> Path:
        return self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.index.chunk,
                                             file_index=self.index.file)

    def start_episode(self):
        if self.container is not None and self.path.stat().st_size >= self.cfg.video_file_mb * 1e6:
            self.close()
            self.index.advance()
            self.frames = 0

    @property
    def codec(self) -> str:
        return "hevc" if self.depth else self.cfg.vcodec

    @property
    def pix_fmt(self) -> str:
        return "gray12le" if self.depth else "yuv420p"

    def _open(self, shape, where: str):
        import av
        h, w = shape[:2]
        if not self.depth and (h % 2 or w % 2):
            raise UserError(f"{where}: {w}x{h} frames; yuv420p video needs an even width and height")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.path), "w")
        if self.depth:
            # closed GOPs without B-frames: a seek to any keyframe decodes exactly that frame
            codec, opts = "libx265", {"preset": "ultrafast",
                                      "x265-params": "lossless=1:open-gop=0:bframes=0:log-level=error"}
        else:
            codec, opts = VIDEO_CODECS[self.cfg.vcodec]
            os.environ.setdefault("SVT_LOG", "1")   # SVT-AV1 prints its banner otherwise
        self.stream = self.container.add_stream(codec, rate=self.fps, options={**opts, "g": str(self.cfg.gop)})
        self.stream.width, self.stream.height, self.stream.pix_fmt = w, h, self.pix_fmt
        self.stream.time_base = Fraction(1, self.fps)
        self.shape = tuple(shape)

    def add(self, image: np.ndarray, where: str):
        import av
        if self.shape is not None and tuple(image.shape) != self.shape:
            raise UserError(f"{where}: frames of shape {image.shape}, other episodes' are {self.shape}; "
                            "one video needs one resolution")
        if self.container is None:
            self._open(image.shape, where)
        if self.depth:
            frame = av.VideoFrame.from_ndarray(np.minimum(image, DEPTH_MAX_MM).astype(np.uint16), format="gray12le")
        else:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
        frame.pts = self.frames
        self.frames += 1
        for packet in self.stream.encode(frame):
            self.container.mux(packet)

    def close(self):
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = self.stream = None

    def feature(self) -> dict:
        h, w = self.shape[:2]
        c = 1 if self.depth else 3
        info = {"video.height": h, "video.width": w, "video.codec": self.codec, "video.pix_fmt": self.pix_fmt,
                "video.is_depth_map": self.depth, "video.fps": self.fps, "video.channels": c, "has_audio": False}
        if self.depth:
            # lerobot reads depth video as codes to dequantise: linear over 0..4.095 m in 4095 steps is 1 code per
            # millimetre, so the millimetres come back exact (without these keys it assumes log codes over 0.01-10 m)
            info.update({"is_depth_map": True, "depth_unit": "mm", "video.depth_min": 0.0,
                         "video.depth_max": DEPTH_MAX_MM / 1000, "video.use_log": False, "video.shift": 0.0,
                         "video.depth_unit": "mm", "video.depth_max_mm": DEPTH_MAX_MM})
        return {"dtype": "video", "shape": [h, w, c], "names": ["height", "width", "channels"], "info": info}


# ---------------------------------------------------------------- per-episode sampling

def frame_times(actions_ns: np.ndarray, control_hz: float, fps: int) -> np.ndarray:
    """The frames' times on the recording clock (ns)."""
    if fps == control_hz:
        return actions_ns.astype(np.int64)
    t0 = int(actions_ns[0])
    end = int(actions_ns[-1]) + round(1e9 / control_hz)
    n = int(math.floor((end - t0) * fps / 1e9 + 1e-9))
    return t0 + np.round(np.arange(n) * 1e9 / fps).astype(np.int64)


def sample_index(times: np.ndarray, t: np.ndarray, strict: bool) -> np.ndarray:
    """Per frame time, the index of the latest sample before it (strict) or at or before it; 0 if none."""
    i = np.searchsorted(times.astype(np.int64), t, side="left" if strict else "right") - 1
    return np.maximum(i, 0)


def values_at(ep: Episode, stream: str, idx: np.ndarray, block: int = 64):
    """The decoded sample idx[k] for every frame k, read through the index a block of frames at a time."""
    times = ep.times(stream).astype(np.int64)
    last, value = -1, None
    for j in range(0, len(idx), block):
        part = idx[j:j + block]
        lo, hi = int(times[part[0]]), int(times[part[-1]]) + 1
        got = ep.read(stream, lo, hi)
        base = int(np.searchsorted(times, lo, side="left"))
        for i in part:
            if i != last:
                value, last = got[i - base].value, i
            yield value


def audio_track(samples, rate_out: int) -> tuple[np.ndarray, int]:
    """One continuous float signal at rate_out from the audio chunks placed at their capture times (the chunk's
    log time is its first sample's), and the time (ns) of its first sample."""
    from scipy.signal import resample_poly
    rates = {s.message.sample_rate for s in samples}
    if len(rates) != 1:
        raise UserError(f"/{samples[0].stream}: chunks at several sample rates {sorted(rates)}")
    sr = rates.pop()
    t0 = samples[0].t_ns
    offsets = [round((s.t_ns - t0) * sr / 1e9) for s in samples]
    signal = np.zeros(max(o + len(s.value) for o, s in zip(offsets, samples)), np.float32)
    for o, s in zip(offsets, samples):
        signal[o:o + len(s.value)] = s.value / 32768.0
    ratio = Fraction(rate_out, sr)
    out = resample_poly(signal, ratio.numerator, ratio.denominator).astype(np.float32)
    return out, t0


def audio_windows(signal: np.ndarray, t0_ns: int, rate: int, t: np.ndarray, n: int) -> np.ndarray:
    """Per frame time, the n samples strictly before it (zero-padded in front)."""
    end = np.clip(np.ceil((t - t0_ns) * rate / 1e9).astype(np.int64), 0, len(signal))
    padded = np.concatenate([np.zeros(n, np.float32), signal])
    return np.stack([padded[e:e + n] for e in end]) if len(end) else np.zeros((0, n), np.float32)


# ---------------------------------------------------------------- the export

@dataclass
class _Layout:
    """What every exported episode must share: the task's modalities, actions and stages."""
    spec: object
    video_streams: dict[str, str]          # stream -> kind ("image" or "depth")
    audio_stream: str | None
    fps: int
    audio_n: int
    where: str = ""
    vector_streams: tuple[str, ...] = ()   # the spec's vector sensors: observation.<stream>

    @property
    def named(self) -> bool:
        """Named actions (action = the move, action.id, the pose as state), else the spec's action vector."""
        return self.spec.discrete

    @property
    def state_stream(self) -> str | None:
        return "pose" if self.named else "state" if self.spec.state is not None else None

    def _shape(self, spec):
        vectors = tuple(v and v.names for v in (spec.action_vector, spec.state))
        return spec.name, spec.stages, [a.name for a in spec.actions], () if self.named else vectors

    def check(self, ep: Episode, where: str):
        if self._shape(ep.spec) != self._shape(self.spec):
            raise UserError(f"{where}: task spec differs from the first episode's ({self.where}); "
                            "export one task at a time with --task")
        for stream in [*self.video_streams, *([self.audio_stream] if self.audio_stream else []),
                       *([self.state_stream] if self.state_stream else []), *self.vector_streams, "action"]:
            if stream not in ep.streams or ep.streams[stream].count == 0:
                raise UserError(f"{where}: no /{stream} messages")
        for stream, kind in self.video_streams.items():
            if ep.kind(stream) != kind:
                raise UserError(f"{where}: /{stream} holds {ep.kind(stream)} messages, the first episode's {kind}")


def _absent_everywhere(ds: Dataset, chosen) -> set[str]:
    """The task's streams that none of the chosen episodes holds (an import whose source had none: the MS-Bot code
    ships a take without its audio): the export leaves them out. A stream only some episodes hold is one line, since
    every LeRobot episode has the same features."""
    have: dict[str, list[str]] = {}
    spec = None
    for s in chosen:
        with ds.open(s.episode.id) as ep:
            spec = spec or ep.spec
            for m in spec.modalities:
                if m in ep.streams and ep.streams[m].count:
                    have.setdefault(m, []).append(s.episode.id)
    partial = [m for m in spec.modalities if 0 < len(have.get(m, [])) < len(chosen)]
    if partial:
        m = partial[0]
        lacking = next(s.episode.id for s in chosen if s.episode.id not in have[m])
        raise UserError(f"{ds.root}: /{m} is in {len(have[m])} of {len(chosen)} episodes (not in {lacking}); every "
                        "LeRobot episode has the same features: reject the episodes without it "
                        "(msbot review DATASET EPISODE rejected) or export them apart")
    return {m for m in spec.modalities if m not in have}


def _layout(ep: Episode, cfg: LeRobotExportConfig, where: str, absent=frozenset()) -> _Layout:
    spec = ep.spec
    fps = cfg.fps or int(round(spec.control_hz))
    if cfg.fps is None and fps < 1:
        raise UserError(f"task {spec.name} steps at {spec.control_hz:.3g} Hz, below LeRobot's whole frames per "
                        "second: give --fps (frames then hold the step in force)")
    if fps <= 0:
        raise UserError(f"--fps {fps}: must be positive")
    video = {m: ep.kind(m) for m in spec.modalities if m in ep.streams and ep.kind(m) in ("image", "depth")
             and m not in absent}
    audio = [m for m in spec.modalities if m in ep.streams and ep.kind(m) == "audio" and m not in absent]
    missing = [m for m in spec.modalities if m not in ep.streams and m not in absent]
    if missing:
        raise UserError(f"{where}: no /{missing[0]} stream although task {spec.name} records it")
    window = cfg.audio_window_s or 1.0 / spec.control_hz
    vectors = tuple(m for m in spec.modalities if m not in absent and ep.kind(m) == "vector")
    return _Layout(spec, video, audio[0] if audio else None, fps, int(round(window * cfg.audio_rate)), where,
                   vectors)


def _task_text(spec, parameters: dict) -> str:
    params = ", ".join(f"{k}={v}" for k, v in sorted(parameters.items()))
    return f"{spec.name} ({params})" if params else spec.name


def _subtask_rows(stage: np.ndarray, names, fps: int) -> list[dict]:
    starts = [0] + [k for k in range(1, len(stage)) if stage[k] != stage[k - 1]]
    return [{"role": "assistant", "content": names[int(stage[k])], "style": "subtask",
             "timestamp": float(np.float32(k / fps)), "camera": None, "tool_calls": None} for k in starts]


def _language_type(json_type=None):
    """lerobot's `language_persistent` column exactly as it declares it (0.7): a list of rows whose `tool_calls`
    is a list of JSON values (Arrow's JSON extension type where pyarrow has it), `role` and `timestamp` required."""
    import pyarrow as pa
    if json_type is None:
        json_type = pa.json_() if hasattr(pa, "json_") else pa.string()
    return pa.list_(pa.struct([pa.field("role", pa.string(), nullable=False), ("content", pa.string()),
                               ("style", pa.string()), pa.field("timestamp", pa.float32(), nullable=False),
                               ("camera", pa.string()), ("tool_calls", pa.list_(json_type))]))


def _language_column(rows: list[dict], n: int):
    """The same rows on each of n frames. pyarrow builds extension types only by a cast from their storage."""
    import pyarrow as pa
    return pa.array([rows] * n, type=_language_type(pa.string())).cast(_language_type())


def _data_schema(audio_n: int | None, language: bool = True, layout: _Layout | None = None):
    import pyarrow as pa
    fields = [("timestamp", pa.float32()), ("frame_index", pa.int64()), ("episode_index", pa.int64()),
              ("index", pa.int64()), ("task_index", pa.int64())]
    if layout is None or layout.named:
        fields += [("action", pa.list_(pa.float32(), 4)), ("action.id", pa.int64()),
                   ("observation.state", pa.list_(pa.float32(), 4))]
    else:
        spec = layout.spec
        fields.append(("action", _vector_type(spec.action_vector.size)))
        if spec.state is not None:
            fields.append(("observation.state", _vector_type(spec.state.size)))
    for m in layout.vector_streams if layout is not None else ():
        fields.append((f"observation.{m}", _vector_type(layout.spec.sensors[m].vector.size)))
    fields.append(("observation.stage", pa.int64()))
    if audio_n:
        fields.append(("observation.audio", pa.list_(pa.float32(), audio_n)))
    fields.append(("source_time", pa.float64()))
    if language:
        fields.append(("language_persistent", _language_type()))
    return pa.schema(fields)


def _vector_type(size: int):
    """A vector feature's column: a fixed-size list, or for one element a plain value (lerobot reads a feature of
    shape [1] as a scalar column, and refuses a list there)."""
    import pyarrow as pa
    return pa.float32() if size == 1 else pa.list_(pa.float32(), size)


def _fixed(a: np.ndarray, dtype):
    import pyarrow as pa
    a = np.ascontiguousarray(a, dtype)
    return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])


def export_lerobot(ds: Dataset, out: str | Path, cfg: LeRobotExportConfig = LeRobotExportConfig()
                   ) -> LeRobotExportResult:
    from collector.progress import progress

    if cfg.vcodec not in VIDEO_CODECS:
        raise UserError(f"--vcodec {cfg.vcodec!r}: choose one of {', '.join(VIDEO_CODECS)}")
    chosen = select(ds, cfg)
    chosen = [s for s in chosen if s.split == "train"] + [s for s in chosen if s.split != "train"]
    absent = _absent_everywhere(ds, chosen)
    with ds.open(chosen[0].episode.id) as ep:
        layout = _layout(ep, cfg, str(ds.path_of(chosen[0].episode)), absent)
        robots = {ep.meta.get("robot") or "unknown"}
    spec, fps = layout.spec, layout.fps
    out, tmp = prepare_output(out)
    try:
        videos = {m: VideoFile(tmp, f"observation.images.{m}", depth=kind == "depth", fps=fps, cfg=cfg)
                  for m, kind in layout.video_streams.items()}
        data = DataFiles(tmp, _data_schema(layout.audio_n if layout.audio_stream else None, cfg.language, layout),
                         cfg.data_file_mb)
        tasks: dict[str, dict] = {}
        episodes, stats = [], {}
        index = 0
        with progress() as bar:
            ep_task = bar.add_task("exporting lerobot", total=len(chosen), status="")
            fr_task = bar.add_task("frames", status="", total=sum(
                s.episode.n_steps for s in chosen) * len(videos) * fps / spec.control_hz)
            for e_index, s in enumerate(chosen):
                where = str(ds.path_of(s.episode))
                with Episode(ds.path_of(s.episode)) as ep:
                    layout.check(ep, where)
                    robots.add(ep.meta.get("robot") or "unknown")
                    text = _task_text(spec, s.episode.parameters)
                    if text not in tasks:
                        tasks[text] = {"task_index": len(tasks), "task_name": spec.name,
                                       "parameters": json.dumps(s.episode.parameters, sort_keys=True),
                                       "description": spec.description}
                    data.start_episode()
                    row, ep_stats, table = _episode(ep, s, layout, videos, cfg, e_index, index,
                                                    tasks[text]["task_index"], where,
                                                    lambda: bar.update(fr_task, advance=1))
                row["data/chunk_index"], row["data/file_index"] = data.index.chunk, data.index.file
                data.write(table)
                row["tasks"] = [text]
                episodes.append(row)
                for k, st in ep_stats.items():
                    stats.setdefault(k, RunningStats()).merge(st)
                index += row["length"]
                bar.update(ep_task, advance=1, status=s.episode.id)
        data.close()
        for v in videos.values():
            v.close()
        splits = _splits(chosen)
        _write_meta(tmp, spec, fps, layout, videos, tasks, episodes, stats, splits, robots, ds, cfg, index,
                    chosen[0].stage_names(spec))
        finish_output(tmp, out)
    except BaseException:
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return LeRobotExportResult(out, len(episodes), index, fps, splits)


def _episode(ep, s, layout: _Layout, videos: dict, cfg, e_index: int, index0: int, task_index: int, where: str,
             tick) -> tuple[dict, dict, "object"]:
    import pyarrow as pa
    spec, fps = layout.spec, layout.fps
    actions = ep.read("action")
    labels = np.asarray(s.labels, np.int64)   # in the task's current stages
    if len(labels) != len(actions):
        raise UserError(f"{where}: label revision {s.revision.id} has {len(labels)} labels for "
                        f"{len(actions)} control steps")
    t_act = np.array([a.t_ns for a in actions], np.int64)
    T = frame_times(t_act, spec.control_hz, fps)
    n = len(T)
    step = np.maximum(np.searchsorted(t_act, T, side="right") - 1, 0)
    stage = labels[step]
    if layout.named:
        ids = np.array([a.message["action"] for a in actions], np.int64)[step]
        moves = np.array([spec.action(int(i)).move() for i in ids], np.float32).reshape(n, 4)
        pose_i = sample_index(ep.times("pose"), T, strict=False)
        pose = np.stack(list(values_at(ep, "pose", pose_i))).astype(np.float32)
        motion = {"action": moves, "action.id": ids, "observation.state": pose}
    else:
        motion = {"action": _vector(ep.action_values(), spec.action_vector, f"{where} /action")[step]}
        if spec.state is not None:
            t_state, states = ep.vectors("state")
            motion["observation.state"] = _vector(states, spec.state, f"{where} /state")[
                sample_index(t_state, T, strict=False)]
    for m in layout.vector_streams:   # a sensor: its latest reading before the frame time
        t_m, values = ep.vectors(m)
        motion[f"observation.{m}"] = _vector(values, spec.sensors[m].vector, f"{where} /{m}")[
            sample_index(t_m, T, strict=True)]
    stats = {}

    for m, video in videos.items():
        video.start_episode()
        from_ts = video.frames / fps
        every = max(1, n // cfg.stats_frames)
        st = stats.setdefault(f"observation.images.{m}", RunningStats())
        for k, img in enumerate(values_at(ep, m, sample_index(ep.times(m), T, strict=True))):
            video.add(img, f"{where} /{m}")
            if k % every == 0:
                scaled = (np.minimum(img, DEPTH_MAX_MM) / DEPTH_MAX_MM)[..., None] if video.depth else img / 255.0
                st.add(scaled, axes=(0, 1))
            tick()
        if video.frames - round(from_ts * fps) != n:
            raise UserError(f"{where} /{m}: wrote {video.frames - round(from_ts * fps)} frames for {n}")

    cols = {"timestamp": np.arange(n, dtype=np.float32) / np.float32(fps),
            "frame_index": np.arange(n, dtype=np.int64), "episode_index": np.full(n, e_index, np.int64),
            "index": index0 + np.arange(n, dtype=np.int64), "task_index": np.full(n, task_index, np.int64),
            **motion, "observation.stage": stage}
    if layout.audio_stream:
        signal, t0 = audio_track(ep.read(layout.audio_stream), cfg.audio_rate)
        cols["observation.audio"] = audio_windows(signal, t0, cfg.audio_rate, T, layout.audio_n)
    cols["source_time"] = (T - ep.start_ns) / 1e9
    for k, v in cols.items():
        stats.setdefault(k, RunningStats()).add(v.reshape(n, -1) if v.ndim == 1 else v)
    arrays = {k: (_fixed(v, v.dtype) if v.ndim == 2 and v.shape[1] > 1 else pa.array(v.reshape(n)))
              for k, v in cols.items()}
    if cfg.language:
        arrays["language_persistent"] = _language_column(_subtask_rows(stage, s.stage_names(spec), fps), n)
    table = pa.table(arrays)

    row = {"episode_index": e_index, "length": n, "dataset_from_index": index0, "dataset_to_index": index0 + n}
    for m, video in videos.items():
        key = f"videos/observation.images.{m}"
        row.update({f"{key}/chunk_index": video.index.chunk, f"{key}/file_index": video.index.file,
                    f"{key}/from_timestamp": (video.frames - n) / fps, f"{key}/to_timestamp": video.frames / fps})
    row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "msbot/source_episode": s.episode.id, "msbot/label_revision": s.revision.id,
                "msbot/label_source": s.revision.source, "msbot/label_author": s.revision.author,
                "msbot/split": s.split, "msbot/parameters": json.dumps(s.episode.parameters, sort_keys=True)})
    for k, st in stats.items():
        for name, value in _feature_stats(k, st).items():
            row[f"stats/{k}/{name}"] = value
    return row, stats, table


def _vector(values: np.ndarray, vec, where: str) -> np.ndarray:
    """A vector stream's values as float32, checked against the spec's element count."""
    if values.shape[1] != vec.size:
        raise UserError(f"{where}: vectors of {values.shape[1]} values; the task spec names {vec.size} "
                        f"({', '.join(vec.names)})")
    return values.astype(np.float32)


def _feature_stats(key: str, st: RunningStats) -> dict:
    return st.result(shape=(-1, 1, 1)) if key.startswith("observation.images.") else st.result()


def _splits(chosen) -> dict:
    k = sum(s.split == "train" for s in chosen)
    out = {}
    if k:
        out["train"] = f"0:{k}"
    if k < len(chosen):
        out["validation"] = f"{k}:{len(chosen)}"
    return out


def _write_meta(tmp: Path, spec, fps, layout, videos, tasks, episodes, stats, splits, robots, ds, cfg, total,
                stages):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from collector.format.atomic import write_text

    from ..version import __version__

    features = {"timestamp": {"dtype": "float32", "shape": [1], "names": None},
                "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                "episode_index": {"dtype": "int64", "shape": [1], "names": None},
                "index": {"dtype": "int64", "shape": [1], "names": None},
                "task_index": {"dtype": "int64", "shape": [1], "names": None}}
    if layout.named:
        features.update({"action": {"dtype": "float32", "shape": [4], "names": ACTION_NAMES},
                         "action.id": {"dtype": "int64", "shape": [1], "names": None},
                         "observation.state": {"dtype": "float32", "shape": [4], "names": STATE_NAMES}})
    else:
        for key, vec in (("action", spec.action_vector), ("observation.state", spec.state)):
            if vec is not None:
                features[key] = {"dtype": "float32", "shape": [vec.size], "names": list(vec.names)}
    for m in layout.vector_streams:
        vec = spec.sensors[m].vector
        features[f"observation.{m}"] = {"dtype": "float32", "shape": [vec.size], "names": list(vec.names)}
    features["observation.stage"] = {"dtype": "int64", "shape": [1], "names": None}
    if layout.audio_stream:
        features["observation.audio"] = {"dtype": "float32", "shape": [layout.audio_n], "names": None}
    features["source_time"] = {"dtype": "float64", "shape": [1], "names": None}
    if cfg.language:
        features["language_persistent"] = {"dtype": "language", "shape": [1], "names": None}
    for m, v in videos.items():
        features[f"observation.images.{m}"] = v.feature()
    info = {
        "codebase_version": "v3.0", "robot_type": "+".join(sorted(robots)),
        "total_episodes": len(episodes), "total_frames": total, "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": cfg.data_file_mb,
        "video_files_size_in_mb": cfg.video_file_mb,
        "fps": fps, "splits": splits, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None, "features": features,
        "msbot": {
            "software_version": __version__, "source_dataset": str(ds.root),
            "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "task": spec.name, "control_hz": spec.control_hz, "stages": list(stages),
            "actions": [a.name for a in spec.actions],
            "curation": {"only_accepted": cfg.only_accepted, "label_preference": list(cfg.prefer),
                         "split": list(cfg.split) if cfg.split else None, "seed": cfg.seed},
            "frames": ("one per control step at the action time" if fps == spec.control_hz else
                       f"{fps} per second from the first action; the action held for its step") +
                      "; sensors: latest sample strictly before the frame time; " +
                      ("pose" if layout.named else "state") + ": at or before",
            "audio": ({"stream": layout.audio_stream, "sample_rate": cfg.audio_rate, "window": layout.audio_n,
                       "scale": "int16 / 32768", "samples": "the last `window` before the frame time"}
                      if layout.audio_stream else None),
            "depth": {"codec": "hevc lossless", "pix_fmt": "gray12le", "unit": "mm", "max_mm": DEPTH_MAX_MM,
                      "decode": "frame.to_ndarray(format='gray12le')"},
            "source_time": "seconds since the source episode's first message",
        },
    }
    if layout.vector_streams:
        info["msbot"]["vectors"] = {m: {"names": list(spec.sensors[m].vector.names),
                                        "units": list(spec.sensors[m].vector.units)} for m in layout.vector_streams}
    if not layout.named:   # what the action and state vectors hold (LeRobot's features name the elements only)
        info["msbot"].update({key: None if vec is None else {
            "names": list(vec.names), "units": list(vec.units), "gripper": vec.gripper,
            **({"mode": vec.mode} if key == "action" else {})} for key, vec in
            (("action", spec.action_vector), ("state", spec.state))})
    # tasks: pandas reads the "task" column back as the index, as LeRobot expects
    names = sorted(tasks, key=lambda t: tasks[t]["task_index"])
    table = pa.table({"task_index": pa.array([tasks[t]["task_index"] for t in names], pa.int64()),
                      "task_name": [tasks[t]["task_name"] for t in names],
                      "parameters": [tasks[t]["parameters"] for t in names],
                      "description": [tasks[t]["description"] for t in names], "task": names})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "pandas_version": "2.2.0",
                   "creator": {"library": "pyarrow", "version": pa.__version__},
                   "columns": [{"name": c, "field_name": c, "pandas_type": "int64" if c == "task_index" else "unicode",
                                "numpy_type": "int64" if c == "task_index" else "object", "metadata": None}
                               for c in table.column_names]}
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    (tmp / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(table, tmp / "meta/tasks.parquet")
    pq.write_table(pa.Table.from_pylist(episodes), tmp / "meta/episodes/chunk-000/file-000.parquet")
    write_text(tmp / "meta/stats.json", json.dumps({k: _feature_stats(k, st) for k, st in stats.items()}, indent=1))
    write_text(tmp / "meta/info.json", json.dumps(info, indent=2))
