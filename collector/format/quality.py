"""Quality flags: which episodes an annotator should look at first (issue 17).

Per episode file, computed once and stored in the catalog (`Catalog.set_quality`, journaled like every write):

  dropped      {stream: frames}            frames lost: the recorder's count (full queues, the device's own frame
                                           counter), or the periods the stream's timestamps skip (short of a
                                           stall), whichever is larger
  stall        {stream: {s, at_s, n}}      the longest time a stream had no frame, where longer than
                                           max(3 periods, 0.5 s) (also a gap at the start or end, a sensor that
                                           never delivered, and the stalls the recorder logged); n: how many
  frozen       {stream: {frames, s, at_s}} an image or depth stream (any camera) repeating the identical frame
                                           for >= 1 s
  interrupted  true                        the recording was cut short (Ctrl-C, a failure) and kept
  recovered    {damaged_chunks}            the file was salvaged by `msbot recover` from one whose writer died
  idle         {s, at_s, steps}            the longest idle stretch, where >= IDLE_S: a run of the spec's idle
                                           action (its one action that does not move, "hold" in the shipped
                                           specs); for a spec whose actions are continuous vectors, a stretch in
                                           which no element of the action vector moves by more than IDLE_TOLERANCE
                                           of its range over the episode (at least IDLE_FLOOR of its unit) from
                                           where the stretch began -- for a delta or velocity vector, in which
                                           every element stays that close to 0
  missing      {stream: {frames, of}}      a stream the task's spec names that the episode lacks, or lacks frames
                                           of: an import without a video the source had not (`--skip-missing-video`),
                                           a take whose index lists frames its folder does not hold; `of` is how
                                           many the source listed (0: the whole stream); such a stream is no stall
  unreadable   "message"                   the file is missing or cannot be read (retried when the file changes)

Stored with them: "version" (flags of an older version are computed again) and, for unreadable files, "file"
(its size and mtime). Two flags depend on the other episodes and change as they do, so they are computed when read,
never stored:

  length       {z, duration_s, median_s}   duration unusual for its task: robust z = (x - median) / (1.4826 MAD)
                                           among the task's episodes (at least MIN_GROUP of them; the scale is at
                                           least 5 % of the median), |z| > 3
  labels       {steps, sources}            the newest revisions of two label sources place a stage boundary more
                                           than LABEL_STEPS steps apart (boundary k: the first step whose stage > k)

`quality_table` joins both into a `Quality` per episode: the flags, a short text per raised flag and a score
(0: nothing raised; higher: look sooner). It reads only the catalog, so the viewer's episode list stays fast.

Frozen frames. JPEG and depth frames, and video this toolkit encoded (x264 at zerolatency: an unchanged frame is a
P-frame whose every macroblock is skipped), are compared as bytes, never decoded. Video encoded elsewhere (an import
remuxed as it was: h264, h265, av1 or vp9) is decoded: other encoders spread their bits so that sizes say nothing
(measured with lerobot's settings: frozen frames of up to 150 bytes, moving ones of 3, keyframes of an unchanged
image growing by 1 % a frame), so a frame repeats when its luma, every fourth pixel each way, differs from the run's
first frame by at most FROZEN_LEVEL grey levels on average (the frames of a live camera in a still scene, in an
SO-101 dataset's AV1 video, differ by 0.14 or more; an unchanged image re-encoded, by 0.02 or less with x265, SVT-AV1
and libvpx; x264 with lookahead re-encodes one with up to 1 level of difference, so those freezes are missed).
"""
from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass, field

import numpy as np
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from google.protobuf.message import DecodeError

from ..errors import EpisodeError, UserError
from .codecs import VIDEO, is_keyframe
from .episode import Episode
from .stages import boundaries_from_labels

VERSION = 3   # 2: idle for continuous action vectors, frozen frames of video encoded elsewhere; 3: missing
STALL_PERIODS, STALL_S = 3.0, 0.5   # a gap longer than max(3 periods, 0.5 s) is a stall
FROZEN_S, FROZEN_FRAMES = 1.0, 5    # identical consecutive frames for this long (and at least this many)
IDLE_S = 5.0                        # the longest idle stretch raised
IDLE_TOLERANCE = 0.02               # a continuous action element "does not move": within 2 % of its range
IDLE_FLOOR = {"deg": 0.5, "rad": 0.01, "mm": 0.5, "cm": 0.05, "m": 0.0005, "percent": 0.5}   # ... or of this
FROZEN_LEVEL = 0.05                 # decoded video: mean luma difference (grey levels) of a repeated frame
LENGTH_Z, MIN_GROUP, MIN_SCALE = 3.0, 5, 0.05
LABEL_STEPS = 3
STORE_EVERY = 200                   # ensure_quality stores this many episodes per catalog write

# Every flag's name (for `msbot info --flag`), in the order their texts are listed.
FLAGS = {
    "unreadable": "the episode file is missing or cannot be read",
    "interrupted": "the recording was interrupted (Ctrl-C or a failure) and kept as far as it got",
    "missing": "a stream of the task, or frames of it, the episode lacks (an import from an incomplete source)",
    "recovered": "salvaged by msbot recover from a file whose writer died",
    "stall": f"a stream had no frame for longer than max({STALL_PERIODS:g} periods, {STALL_S:g} s)",
    "frozen": f"an image or depth stream repeated the identical frame for {FROZEN_S:g} s or more",
    "dropped": "frames lost (the recorder's count or gaps in the stream's timestamps)",
    "idle": f"the robot was idle (the hold action, or an action vector that did not move) for {IDLE_S:g} s or more",
    "length": f"duration unusual for its task (robust z-score beyond {LENGTH_Z:g})",
    "labels": f"label sources place a stage boundary more than {LABEL_STEPS} steps apart",
}


@dataclass
class Quality:
    flags: dict                 # stored flags plus the dataset-relative ones ("length", "labels")
    issues: list[str]           # one short text per raised flag
    score: float                # 0: nothing raised; higher: needs a look sooner
    checked: bool = True        # False: no stored flags yet (ensure_quality computes them)
    raised: list[str] = field(default_factory=list)   # the raised flags' names


def raised(flags: dict) -> list[str]:
    return [k for k in FLAGS if flags.get(k)]


# ---------------------------------------------------------------- per file

def compute_flags(episode: Episode, spec=None) -> dict:
    """The stored flags of one episode file: its timestamps (from the index), recording record and one pass over
    its actions (and, for frozen frames, the image and depth payloads, compared as bytes, never decoded)."""
    spec = spec if spec is not None else episode.spec
    meta, rec = episode.meta, episode.recording
    flags: dict = {"version": VERSION}
    status = str(rec.get("status") or "")
    if status.startswith("interrupted"):
        flags["interrupted"] = True
    if status.startswith("recovered"):
        flags["recovered"] = {"damaged_chunks": _int(rec.get("damaged_chunks_skipped"))}

    streams = episode.streams
    start, end = episode.start_ns, episode.end_ns
    control_hz = float(meta.get("control_hz") or spec.control_hz)
    sensors = meta.get("sensors") if isinstance(meta.get("sensors"), dict) else {}
    dropped: dict[str, int] = {}
    stalls: dict[str, dict] = {}
    missing = _missing(episode, spec)
    steps = episode.times("action").astype(np.int64) if "action" in streams and streams["action"].count else None

    def stall(name, seconds, at_ns, n=1):
        if seconds <= 0:
            return
        have = stalls.get(name)
        at_s = round(max(at_ns - start, 0) / 1e9, 3)
        if have is None:
            stalls[name] = {"s": round(seconds, 3), "at_s": at_s, "n": n}
        else:
            have["n"] = max(have["n"], n)
            if seconds > have["s"]:
                have.update(s=round(seconds, 3), at_s=at_s)

    for name in sorted(set(streams) | set(sensors)):
        period = _period_ns(name, streams.get(name), sensors.get(name), control_hz)
        if period is None or name in missing:   # said as missing, not as a stall
            continue
        limit = max(STALL_PERIODS * period, STALL_S * 1e9)
        if name not in streams or streams[name].count == 0:   # a configured sensor that never delivered
            if end - start > limit:
                stall(name, (end - start) / 1e9, start)
            continue
        t = episode.times(name).astype(np.int64)
        gaps = np.diff(np.concatenate([[start], t, [end]]))
        if steps is not None and len(t) == len(steps) and t[0] == steps[0]:
            gaps[0] = 0   # a stream of the control steps: frames before the first step are a source's pre-roll
        at = np.concatenate([[start], t])
        edge = np.zeros(len(gaps), bool)
        edge[[0, -1]] = True
        # Frames lost: each interval short of a stall counts the periods it spans, less one. A late frame's long
        # interval and the short one after it count two periods together (jitter is not a loss), and a sensor a
        # little off its nominal rate rounds to one period per frame (no drift). The gaps before the first frame
        # and after the last are stalls or nothing.
        inner = gaps[~edge & (gaps <= limit)]
        n_lost = max(int(np.sum(np.rint(inner / period))) - len(inner), 0) if len(inner) else 0
        if n_lost:
            dropped[name] = n_lost
        long = np.flatnonzero(gaps > limit)
        if len(long):
            k = long[np.argmax(gaps[long])]
            stall(name, float(gaps[k]) / 1e9, int(at[k]), len(long))

    logged = rec.get("dropped") if isinstance(rec.get("dropped"), dict) else {}
    for name, n in logged.items():   # what the recorder counted: queue overflows and the device's own losses
        if _int(n) > dropped.get(name, 0):
            dropped[name] = _int(n)
    for s in rec.get("stalls") if isinstance(rec.get("stalls"), list) else ():   # what the recorder logged
        if isinstance(s, dict) and s.get("stream") and s.get("start_ns") is not None:
            stop = s.get("end_ns") if s.get("end_ns") is not None else end
            stall(str(s["stream"]), (_int(stop) - _int(s["start_ns"])) / 1e9, _int(s["start_ns"]))
    if dropped:
        flags["dropped"] = dict(sorted(dropped.items()))
    if stalls:
        flags["stall"] = dict(sorted(stalls.items()))

    if missing:
        flags["missing"] = missing
    frozen, idle = _one_pass(episode, spec, control_hz)
    if frozen:
        flags["frozen"] = frozen
    if idle and idle["s"] >= IDLE_S:
        flags["idle"] = idle
    return flags


def _missing(episode: Episode, spec) -> dict:
    """The spec's streams the episode lacks (whole, or frames an importer's source listed but did not hold)."""
    meta, out = episode.meta, {}
    sensors = meta.get("sensors") if isinstance(meta.get("sensors"), dict) else {}
    imported = episode.recording.get("status") == "imported"   # (a recording runs the sensors asked for; one that
    for name in spec.modalities if imported else ():               # never delivered is a stall, not missing)
        if name not in sensors and (name not in episode.streams or episode.streams[name].count == 0):
            out[name] = {"frames": 0, "of": 0}
    for name in meta.get("lacking_streams") or ():
        out.setdefault(str(name), {"frames": 0, "of": 0})
    for name, m in (meta.get("missing") or {}).items() if isinstance(meta.get("missing"), dict) else ():
        if isinstance(m, dict) and _int(m.get("missing")) + _int(m.get("unreadable")) > 0:
            out[str(name)] = {"frames": _int(m.get("missing")) + _int(m.get("unreadable")), "of": _int(m.get("listed"))}
    return dict(sorted(out.items()))


def _int(v) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        return 0


def _period_ns(name: str, info, sensor, control_hz: float) -> float | None:
    """A stream's nominal period: the sensor's configured rate (audio: its chunks per second); the control rate
    for the action stream and an unconfigured pose; None for streams without a rate (log, truth, stage)."""
    rate = None
    if isinstance(sensor, dict):
        rate = sensor.get("chunks_per_s") or sensor.get("rate_hz")
        kind = sensor.get("kind") or (info.kind if info else None)
        if kind == "audio" and not sensor.get("chunks_per_s") and rate and float(rate) > 1000:
            rate = None   # a sample rate, not a chunk rate: take the stream's own typical interval
            if info is not None and info.count > 2:
                return (info.last_ns - info.first_ns) / (info.count - 1)
    elif name in ("action", "pose", "state"):
        rate = control_hz
    try:
        rate = float(rate)
    except (TypeError, ValueError):
        return None
    return 1e9 / rate if rate > 0 else None


def _one_pass(episode: Episode, spec, control_hz: float):
    """One pass over the chunks that hold the actions (what reading the actions decompresses anyway): the actions
    give the longest idle stretch, the image and depth frames in the same chunks give frozen streams (compared as
    bytes). Where other data fills chunks of its own (depth between control steps), the frames compared are those
    near each step, so a freeze is measured to within a step; those chunks stay compressed. Video encoded elsewhere
    is decoded, so its every frame is read."""
    streams = episode.streams
    holds = {a.id for a in spec.actions if a.is_hold}   # a spec names exactly one (the parser checks)
    images = [n for n, s in streams.items() if s.kind in ("image", "depth") and s.count > 1]
    want = set(images) | ({"action"} & set(streams))
    if not want:
        return {}, None
    start = episode.start_ns
    runs = {n: _run_of(episode.encoding(n)) for n in images}
    decoded = any(isinstance(r, _DecodedRun) for r in runs.values())
    best: dict[str, dict] = {}
    actions, action_t = [], []
    for name, t, data in episode.scan(want, "action" if "action" in streams and not decoded else None):
        if name == "action":
            try:
                m = json.loads(bytes(data))
            except ValueError:
                m = None
            m = m if isinstance(m, dict) else {}
            actions.append(_int(m.get("action", -1)) if holds else m.get("values"))
            action_t.append(t)
        else:
            runs[name].see(name, t, _payload(data), best, start)
    for n in images:
        runs[n].close(n, best, start)

    idle = None
    t = np.array(action_t, np.int64)
    if holds and actions:
        idle = _longest(np.isin(np.array(actions), list(holds)), t, 1.0 / control_hz, start)
    elif spec.action_vector is not None and actions:
        values = _vectors(actions, spec.action_vector.size)
        if values is not None:
            idle = _longest_still(values, spec.action_vector, t, 1.0 / control_hz, start)
    return dict(sorted(best.items())), idle


def _vectors(rows: list, width: int) -> np.ndarray | None:
    """The action vectors as (n, width), None where a message lacks one or has another length."""
    if any(not isinstance(r, list) or len(r) != width for r in rows):
        return None
    try:
        return np.array(rows, np.float64)
    except (TypeError, ValueError):
        return None


def _run_of(encoding: str) -> "_Run":
    """How a stream's frames are compared: video encoded here (its encoding carries our options, "h264:crf=...")
    by its units' bytes, video encoded elsewhere by decoding it, every other stream by its bytes."""
    codec = encoding.partition(":")[0]
    if codec in VIDEO:
        return _Run(video=True) if codec == "h264" and ":" in encoding else _DecodedRun(codec)
    return _Run()


class _Run:
    """The current run of identical frames of one stream. In a video stream a frame that repeats the previous one
    is a P-frame whose every macroblock is skipped (x264: 9-15 bytes at any size; the faintest sensor noise costs
    over a hundred), and a keyframe inside a run carries it on (a frozen image is still frozen at the GOP's start)."""
    def __init__(self, video: bool = False):
        self.video = video
        self.prev = None
        self.first_ns = self.last_ns = 0
        self.count = 0   # frames seen equal to the run's first

    def see(self, name, t, body, best, start):
        if self.video:
            unit = _video_unit(body)
            key = is_keyframe(unit)
            if (not key and len(unit) <= REPEAT_BYTES) or (key and self.count > 1):
                self.count += 1
                self.last_ns = t
                return
            self.close(name, best, start)
            self.first_ns, self.count, self.prev, self.last_ns = t, 1, body, t
            return
        if self.prev is not None and _same(body, self.prev):
            self.count += 1
        else:
            self.close(name, best, start)
            self.first_ns, self.count = t, 1
        self.prev, self.last_ns = body, t

    def close(self, name, best, start):
        if self.prev is None or self.count < FROZEN_FRAMES:
            return
        seconds = (self.last_ns - self.first_ns) / 1e9
        if seconds >= FROZEN_S and seconds > best.get(name, {}).get("s", 0):
            best[name] = {"frames": self.count, "s": round(seconds, 3),
                          "at_s": round((self.first_ns - start) / 1e9, 3)}


class _DecodedRun(_Run):
    """The current run of repeated frames of a video stream encoded elsewhere, by decoding it (see the module's
    docstring): a frame repeats the run's first when their luma differs by at most FROZEN_LEVEL on average. Frames
    a decoder holds back come out with the times of the units in order. A unit that does not decode ends the run;
    decoding starts again at the next keyframe."""
    def __init__(self, fmt: str):
        super().__init__()
        self.fmt, self.decoder, self.times = fmt, None, []

    def see(self, name, t, body, best, start):
        from .video import VideoDecoder, luma
        unit = _video_unit(body)
        try:
            if self.decoder is None:
                if not is_keyframe(unit, self.fmt):
                    return
                self.decoder, self.times = VideoDecoder(self.fmt), []
            self.times.append(t)
            frames = self.decoder.send(unit)
        except EpisodeError:   # a damaged unit, or no decoder for the format in this PyAV build
            self.close(name, best, start)
            self.decoder = self.prev = None
            return
        for frame in frames:
            self._frame(name, self.times.pop(0), luma(frame)[::4, ::4].astype(np.int16), best, start)

    def _frame(self, name, t, y, best, start):
        if self.prev is not None and y.shape == self.prev.shape and \
                float(np.abs(y - self.prev).mean()) <= FROZEN_LEVEL:
            self.count += 1
        else:
            self.close(name, best, start)
            self.first_ns, self.count, self.prev = t, 1, y
        self.last_ns = t


def _same(a: memoryview, b: memoryview) -> bool:
    """Byte equality without copying: lengths, then a sparse sample (different frames differ there at once), then
    every byte."""
    if len(a) != len(b):
        return False
    x, y = np.frombuffer(a, np.uint8), np.frombuffer(b, np.uint8)
    stride = max(len(x) // 64, 1)
    return bool(np.array_equal(x[::stride], y[::stride]) and np.array_equal(x, y))


REPEAT_BYTES = 32   # a video frame this small repeats the one before it


def _video_unit(body) -> bytes:
    """The access unit of a foxglove.CompressedVideo message given without its timestamp (see _payload)."""
    msg = CompressedVideo()
    try:
        msg.ParseFromString(bytes(body))
    except DecodeError:
        return b""
    return msg.data


def _payload(data) -> memoryview:
    """A protobuf image message without its leading timestamp field (which differs in every frame): the rest is
    the frame's content, to compare as bytes. Messages that do not start with it are compared whole."""
    view = memoryview(data)
    if len(view) > 2 and view[0] == 0x0A and view[1] < 0x80:
        return view[2 + view[1]:]
    return view


def _longest_still(values: np.ndarray, vector, t: np.ndarray, step_s: float, start: int) -> dict | None:
    """The longest stretch of control steps in which the continuous action vector does not move (see the module's
    docstring): each element within its tolerance of its value at the stretch's first step or, for a delta or
    velocity vector, of 0."""
    span = values.max(axis=0) - values.min(axis=0)
    floor = np.array([IDLE_FLOOR.get(u, 0.0) for u in vector.units])
    tol = np.maximum(IDLE_TOLERANCE * span, floor)
    if vector.mode in ("delta", "velocity"):
        return _longest((np.abs(values) <= tol).all(axis=1), t, step_s, start)
    n, i, mask = len(values), 0, np.zeros(len(values), bool)
    best = (0, 0)
    while i < n:   # greedy: a stretch ends at the first step that leaves its first step's tolerance
        j = i + 1
        while j < n:
            block = values[j:j + 256]
            out = np.flatnonzero((np.abs(block - values[i]) > tol).any(axis=1))
            if len(out):
                j += int(out[0])
                break
            j += len(block)
        if j - i > best[1]:
            best = (i, j - i)
        i = j
    mask[best[0]:best[0] + best[1]] = True
    return _longest(mask, t, step_s, start)


def _longest(mask: np.ndarray, t: np.ndarray, step_s: float, start: int) -> dict | None:
    """The longest run of True in mask (one per control step, at times t): {s, at_s, steps}; a step lasts
    step_s."""
    if not mask.any():
        return None
    padded = np.r_[False, mask, False].astype(np.int8)
    d = np.diff(padded)
    begins, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    lengths = ends - begins
    k = int(np.argmax(lengths))
    b = int(begins[k])
    return {"s": round(float(lengths[k]) * step_s, 3), "at_s": round((int(t[b]) - start) / 1e9, 3),
            "steps": int(lengths[k])}


# ---------------------------------------------------------------- per dataset, stored

def _file_sig(path) -> list | None:
    try:
        st = os.stat(path)
        return [st.st_size, st.st_mtime_ns]
    except OSError:
        return None


def flags_of_file(ds, row) -> dict:
    """compute_flags for a catalog row's file; a missing or unreadable file gives {"unreadable": "..."}."""
    path = ds.path_of(row)
    try:
        with Episode(path) as ep:
            return compute_flags(ep, ep.spec)
    except UserError as e:
        return {"version": VERSION, "unreadable": str(e), "file": _file_sig(path)}
    except Exception as e:   # anything else the file's bytes provoke: one line, never a crash
        return {"version": VERSION, "unreadable": f"{path}: {type(e).__name__}: {e}", "file": _file_sig(path)}


def store_flags(ds, row) -> dict | None:
    """The recorder's hook at registration: compute and store one new episode's flags. Never raises (the episode
    is already registered; flags left out here are computed by the next ensure_quality)."""
    try:
        flags = flags_of_file(ds, row)
        if "unreadable" in flags:
            return None
        ds.catalog.set_quality({row.id: flags})
        return flags
    except Exception:
        return None


def _needs(ds, row, flags: dict | None) -> bool:
    if not flags or flags.get("version", 0) < VERSION:
        return True
    if "unreadable" in flags:   # retried only once the file is back or changed
        return _file_sig(ds.path_of(row)) != flags.get("file")
    return False


def ensure_quality(ds, progress=True) -> dict[str, dict]:
    """Compute and store the flags of the episodes that have none (or an older version's), then return every
    episode's stored flags. Stores STORE_EVERY episodes per catalog write (so an interrupted run keeps what it
    did); a read-only dataset gets them computed but not stored. `progress`: show a bar (collector.progress), or
    the rich Progress to show it in."""
    from ..progress import progress as bar
    stored = ds.catalog.quality()
    todo = [r for r in ds.catalog.episodes() if _needs(ds, r, stored.get(r.id))]
    if not todo:
        return stored
    new: dict[str, dict] = {}
    pending: dict[str, dict] = {}

    def flush():
        if pending and not ds.catalog.read_only:
            ds.catalog.set_quality(dict(pending))
        pending.clear()

    try:
        with progress if hasattr(progress, "add_task") else bar(enabled=bool(progress)) as p:
            task = p.add_task("quality flags", total=len(todo), status="")
            for r in todo:
                new[r.id] = pending[r.id] = flags_of_file(ds, r)
                p.update(task, advance=1, status=r.id)
                if len(pending) >= STORE_EVERY:
                    flush()
    finally:
        flush()
    return {**stored, **new}


# ---------------------------------------------------------------- per dataset, when read

# (dataset, its task's stage vocabulary version, revision id) -> the revision's stage boundaries in that version's
# stages (rows never change)
_BOUNDS: dict[tuple[str, int, int], np.ndarray] = {}
_BOUNDS_LOCK = threading.Lock()


def _label_disagreement(ds, rows) -> dict[str, dict]:
    """Per episode: the largest boundary difference between the newest revisions of any two sources, where it is
    more than LABEL_STEPS."""
    from .stage_vocabulary import readable_from, stage_map
    cat = ds.catalog
    newest = cat.newest_revision_ids()
    task_of = {r.id: r.task for r in rows}
    chains = {t: cat.stage_chain(t) for t in set(task_of.values())}
    now = {t: max(c, default=0) for t, c in chains.items()}   # boundaries are compared in the current stages
    stages = {r.id: chains[r.task][now[r.task]].size if chains[r.task] else r.num_stages for r in rows}
    key = {t: (str(ds.root.resolve()), now[t]) for t in chains}

    def bounds(eid: str, labels: str, vocab: int):
        task = task_of.get(eid)
        if task is None:
            return None
        if vocab != now[task]:
            m = stage_map(chains[task], vocab, now[task]) if vocab >= readable_from(chains[task]) else None
            if m is None:
                return np.zeros(0, np.int64)   # written under stages a proposal replaced: compared with nothing
            return np.asarray(boundaries_from_labels(m[np.asarray(json.loads(labels), np.int64)], stages[eid]))
        return np.asarray(boundaries_from_labels(json.loads(labels), stages[eid]))

    with _BOUNDS_LOCK:
        missing = [rid for eid, _, rid in newest if eid in task_of and (*key[task_of[eid]], rid) not in _BOUNDS]
    for i in range(0, len(missing), 500):
        part = missing[i:i + 500]
        computed = {(*key[task_of[eid]], rid): bounds(eid, labels, vocab)
                    for rid, eid, labels, vocab in cat.labels_of(part)}
        with _BOUNDS_LOCK:
            _BOUNDS.update(computed)
    per: dict[str, dict[str, np.ndarray]] = {}
    with _BOUNDS_LOCK:
        for eid, source, rid in newest:
            b = _BOUNDS.get((*key[task_of[eid]], rid)) if eid in task_of else None
            if b is not None and len(b):
                per.setdefault(eid, {})[source] = b
    out = {}
    for eid, by_source in per.items():
        names = sorted(by_source)
        worst, pair = 0, None
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                x, y = by_source[a], by_source[b]
                if len(x) and len(x) == len(y):
                    d = int(np.max(np.abs(x - y)))
                    if d > worst:
                        worst, pair = d, [a, b]
        if worst > LABEL_STEPS:
            out[eid] = {"steps": worst, "sources": pair}
    return out


def _length_outliers(rows) -> dict[str, dict]:
    by_task: dict[str, list] = {}
    for r in rows:
        by_task.setdefault(r.task, []).append(r)
    out = {}
    for group in by_task.values():
        if len(group) < MIN_GROUP:
            continue
        d = np.array([r.duration_s for r in group], float)
        med = float(np.median(d))
        scale = max(1.4826 * float(np.median(np.abs(d - med))), MIN_SCALE * abs(med), 1e-9)
        for r, x in zip(group, d):
            z = (x - med) / scale
            if abs(z) > LENGTH_Z:
                out[r.id] = {"z": round(float(z), 1), "duration_s": round(float(x), 3), "median_s": round(med, 3)}
    return out


def issues(flags: dict) -> list[str]:
    """One short text per raised flag (in the order of FLAGS)."""
    out = []
    if flags.get("unreadable"):
        out.append(f"unreadable: {flags['unreadable']}")
    if flags.get("interrupted"):
        out.append("interrupted")
    if flags.get("recovered"):
        n = _int(flags["recovered"].get("damaged_chunks")) if isinstance(flags["recovered"], dict) else 0
        out.append("recovered" + (f" ({n} damaged chunk{'s' * (n != 1)} skipped)" if n else ""))
    for name, m in (flags.get("missing") or {}).items():
        out.append(f"no {name}" if not m.get("of") else f"{name} lacks {m['frames']} of {m['of']} frames")
    for name, s in (flags.get("stall") or {}).items():
        out.append(f"stall {s['s']:.1f} s in {name}" + (f" ({s['n']} stalls)" if s.get("n", 1) > 1 else ""))
    for name, f in (flags.get("frozen") or {}).items():
        out.append(f"{name} frozen {f['s']:.1f} s")
    for name, n in (flags.get("dropped") or {}).items():
        out.append(f"{n} dropped {name} frame{'s' * (n != 1)}")
    if flags.get("idle"):
        out.append(f"idle {flags['idle']['s']:.1f} s")
    if flags.get("length"):
        z = flags["length"]["z"]
        out.append(f"{'long' if z > 0 else 'short'} for its task (z={z:.1f})")
    if flags.get("labels"):
        lab = flags["labels"]
        out.append(f"labels disagree by {lab['steps']} steps ({' vs '.join(lab['sources'])})")
    return out


def score(flags: dict) -> float:
    """Higher: look sooner. A file that cannot be read comes first, then cut-short recordings, missing data,
    disagreeing labels, unusual lengths and idle stretches."""
    s = 0.0
    if flags.get("unreadable"):
        s += 100
    if flags.get("interrupted"):
        s += 20
    if flags.get("recovered"):
        s += 15
    for v in (flags.get("missing") or {}).values():
        s += 12 if not v.get("of") else 4 + min(8 * v["frames"] / max(v["of"], 1), 8)
    for v in (flags.get("stall") or {}).values():
        s += 10 + min(float(v["s"]), 20)
    for v in (flags.get("frozen") or {}).values():
        s += 8 + min(float(v["s"]), 20)
    dropped = sum((flags.get("dropped") or {}).values())
    if dropped:
        s += 2 + min(dropped / 5, 8)
    if flags.get("labels"):
        s += 3 + min(flags["labels"]["steps"] / 3, 10)
    if flags.get("length"):
        s += min(abs(float(flags["length"]["z"])), 10)
    if flags.get("idle"):
        s += 1 + min(float(flags["idle"]["s"]) / 5, 5)
    return round(s, 2)


def quality_table(ds, stored: dict[str, dict] | None = None) -> dict[str, Quality]:
    """Every episode's Quality, worst first (ties: in recording order). Reads the catalog only (`stored`: the
    flags ensure_quality returned, to skip reading them again); episodes without stored flags come with
    checked=False and only the dataset-relative flags."""
    rows = ds.catalog.episodes()
    stored = ds.catalog.quality() if stored is None else stored
    lengths = _length_outliers(rows)
    labels = _label_disagreement(ds, rows)
    table = []
    for k, r in enumerate(rows):
        have = stored.get(r.id)
        flags = dict(have or {})
        if r.id in lengths:
            flags["length"] = lengths[r.id]
        if r.id in labels:
            flags["labels"] = labels[r.id]
        table.append((r.id, Quality(flags, issues(flags), score(flags), have is not None, raised(flags)), k))
    table.sort(key=lambda x: (-x[1].score, x[2]))
    return {eid: q for eid, q, _ in table}
