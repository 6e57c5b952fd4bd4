"""Training sets: curated episodes preprocessed once into memory-mapped arrays.

A sample is one control step. Its inputs follow REFERENCE §1, with two choices made explicit here:

* Frames. For every step j and visual modality we keep ONE frame: the last one captured strictly before the action
  of step j (or the stream's first frame when none precedes it). A sample at step i sees the frames of the steps
  i - (T-1-k)·stride, k = 0..T-1 (clamped at 0), stride = round(window_s · control_hz / (T-1)) = 3 at 5 Hz: six
  frames 0.6 s apart covering the 3 s before the action. Each episode's frames are stored once (one per step) and
  a sample holds only indices into them. Because every frame of a stack was the newest frame at some earlier step,
  streaming inference encodes one new frame per modality per step (trainer/infer.py).
* Audio. The 3 s of audio strictly before the action, resampled to 16 kHz, cut into T pieces of 0.5 s, each a log-mel
  spectrogram (n_fft 400, hop 160, 64 mels, no centring, log(x + 1e-8)) -> 64×48, stored as float16 per step. The
  same function runs at inference, so the policy sees exactly what it was trained on.
* History. The ids of up to 200 STRICTLY earlier actions, newest last, -1 in front (one-hot is taken in the model).

Files in a training set directory (all .npy memory-mapped for reading):
  frames_<modality>.npy  uint8 [steps, 105, 140, 3] (images) or uint16 mm [steps, 105, 140] (depth)
  audio_<modality>.npy   float16 [steps, T, 64, 48] (audio_mode window) or [steps, 64, 48] (anchored, like frames)
  frame_t_<modality>.npy int64 [steps]      capture time of each stored frame (ns)
  pose.npy               float32 [steps, pose_dim] proprioception per step (same anchor rule as frames)
  frame_index.npy        int32 [samples, T]  global step indices of the sample's frame stack
  history.npy            int16 [samples, H]  earlier action ids, -1 padded in front
  action.npy, stage.npy  int16 [samples]     label action and stage
  stage_prev/next.npy    int16 [samples]     stage of the previous / next label run (-1: none)
  since_start.npy        int32 [samples]     steps since the sample's stage run began
  until_next.npy         int32 [samples]     steps until the next run begins (large: none)
  params.npy             int16 [samples, P]  index of each conditioned parameter's value among its allowed values
  split.npy              uint8 [samples]     0 train, 1 validation
  episode.npy, step.npy  int32 [samples];  t_ns.npy int64 [samples] the action's time
  manifest.json          source episodes (checksums, label revision ids, split), preprocessing, array checksums
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from collector import Dataset, UserError, parse_task
from collector.format.atomic import write_text
from collector.format.catalog import DEFAULT_PREFERENCE
from collector.format.spec import MAX_FRAMES
from collector.progress import progress

from .metrics import stop_flags

FORMAT = "msbot-trainset/1"
KINDS = {"image": "image", "depth": "depth", "audio": "audio"}


@dataclass(frozen=True)
class Preprocess:
    """How raw sensor data becomes model input; stored in the manifest and reused verbatim at inference."""
    image_size: tuple = (140, 105)       # (width, height) after resizing
    crop: tuple = (128, 96)              # (width, height) random crop in training, centre crop at test
    frames: int = 6                      # T
    window_s: float = 3.0
    history: int = 200
    audio_rate: int = 16000
    n_fft: int = 400
    hop: int = 160
    n_mels: int = 64
    audio_mode: str = "window"           # window: T pieces cut from the 3 s before the action (paper);
    #   anchored: piece k is the 0.5 s before the action of the stack's k-th step, like the frames, so streaming
    #   inference encodes one new piece per step (pieces 0.6 s apart at 5 Hz: 0.1 s gaps, 3.5 s span)
    downsample: int = 1                  # the crop average-pooled by this factor before the encoder; set by the
    #   run's model configuration (the small one: 2, a 64x48 input), so one training set serves every configuration
    stored_as: tuple = ()                # ("rgb=h264:crf=23,gop_s=1", ...): how the episodes stored each image and
    #   depth stream (the first episode's), so that live frames at inference pass through the same codec

    def stride(self, control_hz: float) -> int:
        return max(1, round(self.window_s * control_hz / max(1, self.frames - 1)))

    def anchors(self, step: int, control_hz: float) -> np.ndarray:
        """The steps whose frames form step `step`'s stack, oldest first."""
        s = self.stride(control_hz)
        return np.maximum(step - s * np.arange(self.frames - 1, -1, -1), 0)


# ---------------------------------------------------------------- preprocessing shared with inference

def resize_image(img: np.ndarray, pre: Preprocess) -> np.ndarray:
    return cv2.resize(img, pre.image_size, interpolation=cv2.INTER_AREA)


def frame_before(times_ns: np.ndarray, t_ns) -> np.ndarray:
    """Index of the last frame strictly before t_ns (the first frame when none precedes it)."""
    return np.maximum(np.searchsorted(times_ns, t_ns, side="left") - 1, 0)


def mel_filterbank(n_fft: int, n_mels: int, rate: int) -> np.ndarray:
    """Triangular filters on the HTK mel scale, 0 Hz to Nyquist, unnormalised: [n_fft//2 + 1, n_mels]."""
    def mel(f):
        return 2595.0 * np.log10(1.0 + f / 700.0)

    def hz(m):
        return 700.0 * (10.0 ** (m / 2595.0) - 1.0)
    freqs = np.linspace(0, rate / 2, n_fft // 2 + 1)
    edges = hz(np.linspace(mel(0.0), mel(rate / 2), n_mels + 2))
    lo, mid, hi = edges[:-2], edges[1:-1], edges[2:]
    up = (freqs[:, None] - lo) / (mid - lo)
    down = (hi - freqs[:, None]) / (hi - mid)
    return np.maximum(0, np.minimum(up, down)).astype(np.float32)


_MEL: dict = {}


@functools.cache
def _blas():
    from threadpoolctl import ThreadpoolController
    return ThreadpoolController()


def one_blas_thread():
    """A context in which numpy's BLAS runs on one thread. OpenBLAS splits even a log-mel piece's 48x201x64
    product over every core, and its threads spin on after it, slowing what follows: a piece cost 1.6 ms instead
    of 0.14, a closed-loop pouring step 2.2-2.4x as long (bench/eval_speed.py)."""
    return _blas().limit(limits=1, user_api="blas")


def log_mel(x: np.ndarray, pre: Preprocess) -> np.ndarray:
    """Power log-mel spectrogram of a 1-D signal without centring: [n_mels, frames]."""
    key = (pre.n_fft, pre.n_mels, pre.audio_rate)
    if key not in _MEL:
        _MEL[key] = (mel_filterbank(*key), np.hanning(pre.n_fft + 1)[:-1].astype(np.float32))   # periodic Hann
    fb, window = _MEL[key]
    n = 1 + (len(x) - pre.n_fft) // pre.hop
    idx = np.arange(pre.n_fft)[None, :] + pre.hop * np.arange(n)[:, None]
    power = np.abs(np.fft.rfft(x[idx] * window, axis=1)) ** 2
    return np.log(power.astype(np.float32) @ fb + 1e-8).T


def audio_window(chunks, rate: int, t_ns: int, seconds: float) -> np.ndarray:
    """The `seconds` of audio strictly before t_ns as float in [-1, 1], zeros where nothing was heard.

    chunks: [(t_ns of the chunk's first sample, int16 samples)], in any order; only those overlapping matter.
    """
    n = int(round(seconds * rate))
    out = np.zeros(n, np.float32)
    start_ns = t_ns - int(round(seconds * 1e9))
    for tc, pcm in chunks:
        off = int(round((int(tc) - start_ns) * rate / 1e9))
        a, b = max(0, off), min(n, off + len(pcm))
        if a < b:
            out[a:b] = pcm[a - off:b - off] / 32768.0
    return out


def audio_pieces(chunks, rate: int, t_ns: int, pre: Preprocess) -> np.ndarray:
    """T log-mel pieces of the window before t_ns: float16 [T, n_mels, frames] (float16 is what training stores)."""
    x = audio_window(chunks, rate, t_ns, pre.window_s)
    n_out = int(round(pre.window_s * pre.audio_rate))
    if rate != pre.audio_rate:   # band-limited resampling by FFT (the window is fixed, so this is deterministic)
        spec = np.fft.rfft(x)[: n_out // 2 + 1]
        x = (np.fft.irfft(spec, n_out) * (n_out / len(x))).astype(np.float32)
    pieces = np.split(x[: n_out - n_out % pre.frames], pre.frames)
    with one_blas_thread():
        return np.stack([log_mel(p, pre) for p in pieces]).astype(np.float16)


def audio_piece(chunks, rate: int, t_ns: int, pre: Preprocess) -> np.ndarray:
    """One log-mel piece of the window_s / T seconds before t_ns (audio_mode "anchored"): float16 [n_mels, frames]."""
    seconds = pre.window_s / pre.frames
    x = audio_window(chunks, rate, t_ns, seconds)
    n_out = int(round(seconds * pre.audio_rate))
    if rate != pre.audio_rate:
        x = (np.fft.irfft(np.fft.rfft(x)[: n_out // 2 + 1], n_out) * (n_out / len(x))).astype(np.float32)
    with one_blas_thread():
        return log_mel(x, pre).astype(np.float16)


DEPTH_MOVING_MM = 20      # a depth pixel this much nearer than the farthest it reads in an episode shows a mover


def depth_extent(frames: np.ndarray) -> tuple:
    """(whole-frame 99th percentile, 0.5th and 99.5th percentiles of the moving foreground or None) of one episode's
    depth frames [n, H, W] in mm. The foreground is every pixel value nearer than the farthest that pixel reads over
    the episode (its static background), away from the mover's edges: the arm and what it holds."""
    frames = np.asarray(frames)
    hi = float(np.percentile(frames, 99))
    if len(frames) < 2:
        return hi, None
    sub = frames[:: max(1, len(frames) // 64)].astype(np.int32)     # a few dozen frames say where things move
    mask = (sub < sub.max(axis=0) - DEPTH_MOVING_MM).astype(np.uint8)
    # interior pixels only: an edge pixel blends the mover with what is behind it (resizing averages them)
    mask = np.stack([cv2.erode(m, np.ones((3, 3), np.uint8)) for m in mask]).astype(bool)
    moving = sub[mask]
    if moving.size < 16:
        return hi, None
    return hi, (float(np.percentile(moving, 0.5)), float(np.percentile(moving, 99.5)))


def depth_window(extents: list) -> list:
    """The depth normalisation window [lo, hi] mm: the moving foreground's range over every episode with a 25 %
    margin each side. The whole frame's range (0 to the far background, ~1.5 m) would squeeze what matters, such
    as a peg's lateral offset (3.75 mm a step), into a few thousandths of the model's input; without any
    foreground, 0 to the frames' 99th percentile."""
    fg = [e[1] for e in extents if e[1] is not None]
    if not fg:
        return [0.0, float(max(1.0, max(e[0] for e in extents)))]
    lo, hi = min(f[0] for f in fg), max(f[1] for f in fg)
    pad = 0.25 * max(hi - lo, 10.0)
    return [float(max(0.0, lo - pad)), float(hi + pad)]


def pose_value(sample) -> np.ndarray:
    return np.asarray(sample.value, np.float32)


# ---------------------------------------------------------------- the task's shape, shared with model and policy

@dataclass
class TaskInfo:
    """What a model needs to know about the task; built from the spec, saved with every run."""
    name: str
    modalities: list            # [[name, kind, channels]] kind: image | depth | audio
    num_actions: int
    num_stages: int
    conditioned: list           # [[parameter name, [allowed values]]]
    control_hz: float
    pose_dim: int = 4
    pose_mean: list = field(default_factory=lambda: [0.0] * 4)
    pose_std: list = field(default_factory=lambda: [1.0] * 4)
    depth_range_mm: list = field(default_factory=lambda: [0.0, 2000.0])
    audio_shape: list = field(default_factory=lambda: [64, 48])
    fixed_cameras: list = field(default_factory=list)   # the spec's: trained without random crop

    @classmethod
    def from_spec(cls, spec, kinds: dict[str, str], pre: Preprocess) -> "TaskInfo":
        mods = []
        for m in spec.modalities:
            kind = KINDS.get(kinds.get(m, ""))
            if kind is None:
                raise UserError(f"task {spec.name}: modality {m!r} has stream kind {kinds.get(m)!r}; "
                                "a model input must be image, depth or audio")
            mods.append([m, kind, {"image": 3, "depth": 1, "audio": 1}[kind]])
        cond = [[p.name, list(p.values)] for p in spec.parameters.values() if p.condition]
        frames = 1 + (int(round(pre.window_s * pre.audio_rate / pre.frames)) - pre.n_fft) // pre.hop
        return cls(spec.name, mods, spec.num_actions, spec.num_stages, cond, float(spec.control_hz),
                   audio_shape=[pre.n_mels, frames], fixed_cameras=list(spec.fixed_cameras))

    def param_indices(self, params: dict) -> list[int]:
        out = []
        for name, values in self.conditioned:
            if name not in params:
                raise UserError(f"task parameter {name!r} is missing (the model is conditioned on it)")
            v = params[name]
            match = [i for i, a in enumerate(values) if a == v or str(a) == str(v)]
            if not match:
                raise UserError(f"task parameter {name}={v!r}: the model knows only {values}")
            out.append(match[0])
        return out


# ---------------------------------------------------------------- building

def stage_runs(labels: np.ndarray):
    """Per step: previous run's stage, steps since the run began, next run's stage, steps until it begins."""
    n = len(labels)
    prev = np.full(n, -1, np.int16)
    nxt = np.full(n, -1, np.int16)
    since = np.zeros(n, np.int32)
    until = np.full(n, 1 << 30, np.int32)
    starts = [0] + [i for i in range(1, n) if labels[i] != labels[i - 1]] + [n]
    for r in range(len(starts) - 1):
        a, b = starts[r], starts[r + 1]
        idx = np.arange(a, b)
        since[a:b] = idx - a
        if r > 0:
            prev[a:b] = labels[a - 1]
        if b < n:
            nxt[a:b] = labels[b]
            until[a:b] = b - idx
    return prev, since, nxt, until


def history_ids(actions: np.ndarray, length: int) -> np.ndarray:
    """Row i: the actions of steps < i (never step i itself), newest last, -1 in front."""
    n = len(actions)
    padded = np.concatenate([np.full(length, -1, np.int64), actions.astype(np.int64)])
    rows = np.arange(n)[:, None] + np.arange(length)[None, :]   # row i covers padded[i : i+length] = steps i-L .. i-1
    return padded[rows].astype(np.int16)


AUDIO_MODES = ("window", "anchored")


@dataclass
class BuildOptions:
    split: tuple | None = (20, 10)
    only_accepted: bool = False
    labels: tuple = DEFAULT_PREFERENCE
    task: str | None = None
    seed: int = 0
    pre: Preprocess = field(default_factory=Preprocess)
    frames: int | None = None            # T; None: the task spec's `frames`, else pre.frames (the paper's 6)


def needs_named_actions(spec):
    """MS-Bot and its baselines choose among a task's named actions: a task of continuous action vectors is refused
    in one line."""
    if not spec.discrete:
        names = ", ".join(spec.action_vector.names) if spec.action_vector else ""
        raise UserError(f"msbot train needs named discrete actions: task {spec.name}'s actions are continuous "
                        f"vectors ({names})")


def check_trainable(ds: Dataset, task: str | None = None):
    """needs_named_actions for each task of the dataset (or the one chosen): one episode file of each is read."""
    firsts = {}
    for row in ds.catalog.episodes(task=task):
        firsts.setdefault(row.task, row)
    for row in firsts.values():
        try:
            with ds.open(row.id) as ep:
                spec = ep.spec
        except UserError:
            continue   # an unreadable file is reported where it is read
        needs_named_actions(spec)


def build(dataset: str | Path, out: str | Path, opts: BuildOptions | None = None) -> dict:
    """Preprocess the curated episodes of a dataset into a training set directory; returns the manifest."""
    opts = opts or BuildOptions()
    pre = opts.pre
    if pre.audio_mode not in AUDIO_MODES:
        raise UserError(f"--audio {pre.audio_mode!r}: choose one of {', '.join(AUDIO_MODES)}")
    if opts.frames is not None and not 1 <= opts.frames <= MAX_FRAMES:
        raise UserError(f"--frames {opts.frames}: must be between 1 and {MAX_FRAMES}")
    out = Path(out)
    if out.exists():
        raise UserError(f"{out}: already exists; choose a new output directory")
    ds = Dataset(dataset)
    try:
        check_trainable(ds, opts.task)
        chosen = [s for s in ds.select(only_accepted=opts.only_accepted, prefer=opts.labels, task=opts.task,
                                       split=opts.split, seed=opts.seed) if s.episode.n_steps > 0]
        if not chosen:
            raise UserError(f"{dataset}: no episodes with labels from {','.join(opts.labels)}"
                            + (" that are accepted" if opts.only_accepted else "")
                            + (f" for task {opts.task}" if opts.task else ""))
        tasks = sorted({s.episode.task for s in chosen})
        if len(tasks) > 1:
            raise UserError(f"{dataset}: holds tasks {', '.join(tasks)}; choose one with --task")
        chosen.sort(key=lambda s: s.episode.id)
        with ds.open(chosen[0].episode.id) as ep:
            spec = ep.spec
            kinds = {m: ep.kind(m) for m in spec.modalities if m in ep.streams}
            pre = replace(pre, frames=opts.frames or spec.frames or pre.frames,
                          stored_as=tuple(f"{m}={ep.encoding(m)}" for m, k in kinds.items() if k in ("image", "depth")))
        recorded, spec = spec, ds.current_spec(spec)   # stored with the dataset's current stage names
        info = TaskInfo.from_spec(spec, kinds, pre)
        tmp = out.with_name(out.name + ".tmp")
        if tmp.exists():
            shutil.rmtree(tmp)   # a previous build that died; it never became a training set
        tmp.mkdir(parents=True)
        try:
            manifest = _write(ds, chosen, spec, info, pre, tmp, opts, recorded)
            os.replace(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return manifest
    finally:
        ds.close()


def _write(ds, chosen, spec, info: TaskInfo, pre: Preprocess, tmp: Path, opts: BuildOptions, recorded) -> dict:
    """`spec`: the task's spec with the dataset's current stages; `recorded`: the one in the first episode file, which
    every other file must match."""
    n_total = sum(s.episode.n_steps for s in chosen)
    W, H = pre.image_size
    T, P = pre.frames, len(info.conditioned)
    arrays = {}

    def alloc(name, dtype, shape):
        arrays[name] = np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=dtype, shape=shape)
        return arrays[name]

    for m, kind, _ in info.modalities:
        if kind == "image":
            alloc(f"frames_{m}", np.uint8, (n_total, H, W, 3))
        elif kind == "depth":
            alloc(f"frames_{m}", np.uint16, (n_total, H, W))
        if kind != "audio":
            alloc(f"frame_t_{m}", np.int64, (n_total,))
        else:
            per_step = (T,) if pre.audio_mode == "window" else ()
            alloc(f"audio_{m}", np.float16, (n_total, *per_step, *info.audio_shape))
    alloc("pose", np.float32, (n_total, info.pose_dim))
    cols = {"frame_index": (np.int32, (T,)), "history": (np.int16, (pre.history,)), "action": (np.int16, ()),
            "stage": (np.int16, ()), "stage_prev": (np.int16, ()), "stage_next": (np.int16, ()),
            "since_start": (np.int32, ()), "until_next": (np.int32, ()), "params": (np.int16, (P,)),
            "split": (np.uint8, ()), "episode": (np.int32, ()), "step": (np.int32, ()), "t_ns": (np.int64, ())}
    for name, (dtype, shape) in cols.items():
        alloc(name, dtype, (n_total, *shape))

    episodes, at, depth_hi = [], 0, []
    with progress() as bar:
        task = bar.add_task("building training set", total=n_total, status="")
        for e_idx, sel in enumerate(chosen):
            row = sel.episode
            with ds.open(row.id) as ep:
                if (ep.spec.actions, ep.spec.stages, ep.spec.modalities) != (recorded.actions, recorded.stages,
                                                                             recorded.modalities):
                    raise UserError(f"{ds.path_of(row)}: recorded with a different {spec.name} spec "
                                    "(actions, stages or modalities differ)")
                acts = ep.read("action")
                n = len(acts)
                if n != row.n_steps:
                    raise UserError(f"{ds.path_of(row)}: has {n} steps, the catalog says {row.n_steps}")
                labels = np.asarray(sel.labels, np.int64)   # in the current stages
                if len(labels) != n:
                    raise UserError(f"episode {row.id}: label revision {sel.revision.id} has {len(labels)} "
                                    f"labels for {n} steps")
                if n and (labels.min() < 0 or labels.max() >= info.num_stages):
                    raise UserError(f"episode {row.id}: label revision {sel.revision.id} has stages outside "
                                    f"0..{info.num_stages - 1}")
                t = np.array([a.t_ns for a in acts], np.int64)
                ids = np.array([a.message["action"] for a in acts], np.int64)
                sl = slice(at, at + n)
                for m, kind, _ in info.modalities:
                    if m not in ep.streams:
                        raise UserError(f"{ds.path_of(row)}: no {m} stream (the task needs {', '.join(spec.modalities)})")
                    samples = ep.read(m)
                    if kind == "audio":
                        chunks = [(s.t_ns, s.value) for s in samples]
                        rate = samples[0].message.sample_rate if samples else pre.audio_rate
                        piece = audio_pieces if pre.audio_mode == "window" else audio_piece
                        arrays[f"audio_{m}"][sl] = np.stack([piece(chunks, rate, int(tj), pre) for tj in t])
                        continue
                    if not samples:
                        raise UserError(f"{ds.path_of(row)}: the {m} stream is empty")
                    times = np.array([s.t_ns for s in samples], np.int64)
                    pick = frame_before(times, t)
                    arrays[f"frame_t_{m}"][sl] = times[pick]
                    decoded = {}
                    for j, k in enumerate(pick):
                        if k not in decoded:
                            decoded[k] = resize_image(samples[k].value, pre)
                        arrays[f"frames_{m}"][at + j] = decoded[k]
                    if kind == "depth":
                        depth_hi.append(depth_extent(arrays[f"frames_{m}"][sl]))
                if "pose" in ep.streams:
                    poses = ep.read("pose")
                    if poses:
                        pick = frame_before(np.array([s.t_ns for s in poses], np.int64), t)
                        vals = np.stack([pose_value(s) for s in poses])[:, : info.pose_dim]
                        arrays["pose"][sl] = vals[pick]
                steps = np.arange(n)
                arrays["frame_index"][sl] = at + np.stack([pre.anchors(i, info.control_hz) for i in steps]) \
                    if n else np.zeros((0, T), np.int32)
                arrays["history"][sl] = history_ids(ids, pre.history)
                arrays["action"][sl] = ids
                arrays["stage"][sl] = labels
                prev, since, nxt, until = stage_runs(labels)
                arrays["stage_prev"][sl], arrays["since_start"][sl] = prev, since
                arrays["stage_next"][sl], arrays["until_next"][sl] = nxt, until
                arrays["params"][sl] = np.array(info.param_indices(spec.resolve_params(
                    {k: str(v) for k, v in row.parameters.items()})) if P else np.zeros(0), np.int16)
                arrays["split"][sl] = 0 if sel.split == "train" else 1
                arrays["episode"][sl] = e_idx
                arrays["step"][sl] = steps
                arrays["t_ns"][sl] = t
            episodes.append({"id": row.id, "path": row.path, "checksum": row.checksum, "split": sel.split,
                             "parameters": row.parameters, "status": row.status, "n_steps": n, "first_sample": at,
                             "label_revision": sel.revision.id, "label_source": sel.revision.source,
                             "label_author": sel.revision.author})
            at += n
            bar.update(task, advance=n, status=row.id)
    for a in arrays.values():
        a.flush()
    arrays.clear()

    pose = np.load(tmp / "pose.npy", mmap_mode="r")
    split = np.load(tmp / "split.npy", mmap_mode="r")
    train_rows = pose[np.asarray(split) == 0]
    if len(train_rows):
        info.pose_mean = [float(v) for v in train_rows.mean(0)]
        info.pose_std = [float(v) if v > 1e-6 else 1.0 for v in train_rows.std(0)]   # constant axes stay unscaled
    if depth_hi:
        info.depth_range_mm = depth_window(depth_hi)
    files = {}
    for f in sorted(tmp.glob("*.npy")):
        a = np.load(f, mmap_mode="r")
        with open(f, "rb") as fh:
            files[f.stem] = {"dtype": str(a.dtype), "shape": list(a.shape),
                             "sha256": hashlib.file_digest(fh, "sha256").hexdigest()}
    manifest = {"format": FORMAT, "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "dataset": str(Path(ds.root).resolve()), "task": spec.name, "spec": spec.source,
                "selection": {"split": list(opts.split) if opts.split else None, "seed": opts.seed,
                              "only_accepted": opts.only_accepted, "labels": list(opts.labels)},
                "preprocess": asdict(pre), "info": asdict(info), "samples": at,
                "counts": {"train": int((np.asarray(split) == 0).sum()), "val": int((np.asarray(split) == 1).sum())},
                "episodes": episodes, "arrays": files}
    write_text(tmp / "manifest.json", json.dumps(manifest, indent=1))
    return manifest


# ---------------------------------------------------------------- reading

class TrainSet:
    """A built training set, memory-mapped. `batch(indices)` gathers samples as CPU tensors (no decoding)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        mf = self.root / "manifest.json"
        if not mf.exists():
            raise UserError(f"{self.root}: not a training set (no manifest.json); build one with "
                            "'msbot trainset build DATASET OUT'")
        try:
            self.manifest = json.loads(mf.read_text())
        except json.JSONDecodeError:
            raise UserError(f"{mf}: not valid JSON") from None
        if self.manifest.get("format") != FORMAT:
            raise UserError(f"{mf}: format {self.manifest.get('format')!r}, expected {FORMAT}")
        p = self.manifest["preprocess"]
        self.pre = Preprocess(**{k: tuple(v) if isinstance(v, list) else v for k, v in p.items()})
        self.info = TaskInfo(**self.manifest["info"])
        self.spec = parse_task(self.manifest["spec"], f"{mf}#spec")
        needs_named_actions(self.spec)
        self.a = {}
        for name in self.manifest["arrays"]:
            try:
                self.a[name] = np.load(self.root / f"{name}.npy", mmap_mode="r")
            except (OSError, ValueError) as e:
                raise UserError(f"{self.root / (name + '.npy')}: unreadable ({e})") from None

    def __len__(self):
        return int(self.manifest["samples"])

    @functools.cached_property
    def stop(self) -> np.ndarray:
        """Per sample: where the demonstrator stops a move on purpose (LossConfig.stop_weight); derived, not stored."""
        return stop_flags(self.a["action"], self.a["episode"], self.a["step"], self.spec.hold.id)

    def indices(self, split: str) -> np.ndarray:
        return np.flatnonzero(np.asarray(self.a["split"]) == {"train": 0, "val": 1}[split])

    def batch(self, idx) -> dict:
        import torch
        idx = np.sort(np.asarray(idx, np.int64))
        fi = np.asarray(self.a["frame_index"][idx], np.int64)
        out = {}
        for m, kind, _ in self.info.modalities:
            if kind == "audio":
                a = self.a[f"audio_{m}"]
                a = np.asarray(a[idx] if self.pre.audio_mode == "window" else a[fi.reshape(-1)], np.float32)
                out[m] = torch.from_numpy(a.reshape(len(idx), fi.shape[1], *a.shape[-2:]))
            else:
                arr = np.asarray(self.a[f"frames_{m}"][fi.reshape(-1)])
                arr = arr.reshape(*fi.shape, *arr.shape[1:])
                out[m] = torch.from_numpy(arr.astype(np.int32) if arr.dtype == np.uint16 else arr)
        out["pose"] = torch.from_numpy(np.asarray(self.a["pose"][fi.reshape(-1)]).reshape(*fi.shape, -1))
        for name in ("history", "action", "stage", "stage_prev", "stage_next", "since_start", "until_next",
                     "params"):
            out[name] = torch.from_numpy(np.asarray(self.a[name][idx], np.int64))
        out["stop"] = torch.from_numpy(self.stop[idx])
        out["index"] = torch.from_numpy(idx)
        return out
