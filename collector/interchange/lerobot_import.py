"""`msbot import lerobot`: LeRobot datasets (v2.0, v2.1 and v3.0; any robot, any feature names) as msbot episodes.

Every LeRobot episode becomes one episode file:
  cameras     each video or image feature its own stream, named after its key (observation.images.front -> /front).
              Video is remuxed, not re-encoded: every packet of h264, HEVC, AV1 or VP9 becomes one
              foxglove.CompressedVideo message (h264 and HEVC rewritten from MP4's length-prefixed form to Annex B,
              AV1 given its sequence header on every keyframe). A stream that cannot be stored so (MPEG-4 part 2,
              reordered B-frames, an episode that starts between keyframes) is decoded and encoded as h264, and
              `--video transcode` does that for every stream. Depth videos (`is_depth_map`) are decoded to
              millimetres as lerobot dequantises them and stored losslessly; image features (PNG in the parquet
              files) pass through as they are.
  /action     one message per frame: the `action` vector whole (the spec's [action]), or for a spec of named
              actions (an msbot export, or a spec with [continuous_actions]) the named action of each control step
  /state      `observation.state` whole (the spec's [state]); an msbot export's 4-D state is its /pose
  vectors     every other numeric observation.* feature (velocity, effort, ...) as a vector stream
  labels      `observation.stage` (an msbot export), the subtask rows of `language_persistent`, or `subtask_index`,
              as a revision (source "human", author "lerobot:<dataset>"; an msbot export's rows name their own)
Times: a frame's `timestamp` (an msbot export's `source_time`, the real capture time) on a clock starting at 1 s;
camera frames 1 ns before their step's action, since a frame shows what was seen when the action was chosen.

Without `--task`, the spec is written from the dataset's own metadata (`starting_spec`): fps, cameras, the action
and state names, the task text, stage names from its subtask annotations (else placeholders to rename).
`--print-spec` shows it for editing; the edited file is then given as `--task FILE`.

Untidy datasets: a missing video file, a video folder that is not where info.json says, a video whose codec differs
from info.json, or one with fewer frames than the data is one line naming the file; with `--skip-missing-video` the
episode is imported without that stream and its metadata lists the streams it lacks.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..format.codecs import PassThrough, StreamEncoder, is_keyframe, parse_encoding
from ..format.episode import encode_audio, encode_pose
from ..format.spec import RESERVED_STREAMS, Sensor, TaskSpec, Vector, load_task, parse_task, spec_text
from .importing import ImportReport, ImportRun, labels_record

VERSIONS = ("v2.0", "v2.1", "v3.0")
BASE_NS = 1_000_000_000          # episode clocks start at 1 s: room for the frames and audio before step 0
# container codec names -> the stored format (collector.format.codecs.VIDEO); the rest are transcoded
REMUXABLE = {"h264": "h264", "hevc": "h265", "av1": "av1", "libdav1d": "av1", "libaom-av1": "av1", "vp9": "vp9",
             "libvpx-vp9": "vp9"}
CODEC_ALIASES = {"libsvtav1": "av1", "libaom-av1": "av1", "libdav1d": "av1", "av01": "av1", "libx264": "h264",
                 "avc1": "h264", "h265": "hevc", "libx265": "hevc", "hvc1": "hevc", "hev1": "hevc",
                 "libvpx-vp9": "vp9", "vp09": "vp9", "mp4v": "mpeg4"}
TRANSCODE = "h264:crf=23"
STANDARD = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclass(frozen=True)
class LeRobotImportConfig:
    task: str | None = None          # spec name or file; default: the export's own task, else a starting spec
    operator: str = "lerobot-import"
    skip_missing_video: bool = False
    video: str = "remux"             # "remux" (where the format allows) or "transcode" (decode, encode as h264)


class VideoProblem(UserError):
    """A video that cannot be imported for one episode (missing, elsewhere, another codec, too short)."""


# ---------------------------------------------------------------- the source dataset

@dataclass
class SourceEpisode:
    index: int
    length: int
    tasks: list[str]
    data: Path                                   # the parquet file holding its rows
    videos: dict[str, tuple[Path, float, float]]  # key -> (file, from_timestamp, to_timestamp)
    extra: dict = field(default_factory=dict)     # an msbot export's own columns of meta/episodes ("msbot/...")


def _names(feature: dict, n: int) -> list[str]:
    """A feature's element names: a list, lerobot's older {"motors": [...]} form, else numbered."""
    names = feature.get("names")
    if isinstance(names, dict):
        names = next((v for v in names.values() if isinstance(v, list)), None)
    if isinstance(names, list) and len(names) == n and all(isinstance(x, str) for x in names):
        return list(names)
    return [f"{i}" for i in range(n)]


def stream_name(key: str, taken=()) -> str:
    """observation.images.front -> front: the key's last part as a stream name, made unique."""
    base = re.sub(r"[^a-z0-9_]+", "_", key.rsplit(".", 1)[-1].lower()).strip("_") or "camera"
    if not base[0].isalpha():
        base = f"cam_{base}"
    if base in RESERVED_STREAMS:
        base = f"{base}_{key.split('.')[0]}"
    name, k = base, 2
    while name in taken:
        name, k = f"{base}_{k}", k + 1
    return name


def task_name(text: str) -> str:
    """A dataset's folder name as a task or episode name: lower case, runs of other characters as one _."""
    name = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_") or "lerobot"
    return name if name[0].isalpha() else f"lerobot_{name}"


class LeRobotSource:
    """A LeRobot dataset directory, either layout: what it holds and where each episode's rows and videos are."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / "meta" / "info.json"
        try:
            self.info = json.loads(path.read_text())
        except FileNotFoundError:
            raise UserError(f"{self.root}: not a LeRobot dataset (no meta/info.json)") from None
        except (OSError, ValueError) as e:
            raise UserError(f"{path}: cannot read ({e})") from None
        self.version = self.info.get("codebase_version")
        if self.version not in VERSIONS:
            raise UserError(f"{path}: codebase_version {self.version!r}; LeRobot {', '.join(VERSIONS)} are read")
        try:
            self.fps = float(self.info["fps"])
            self.features: dict = dict(self.info["features"])
        except (KeyError, TypeError, ValueError):
            raise UserError(f"{path}: field 'fps' or 'features' is missing or not valid") from None
        if self.fps <= 0:
            raise UserError(f"{path}: field 'fps' must be positive")
        self.msbot = self.info.get("msbot") if isinstance(self.info.get("msbot"), dict) else None
        self.episodes = self._episodes_v3() if self.version == "v3.0" else self._episodes_v2()
        if not self.episodes:
            raise UserError(f"{self.root}: no episodes in meta/")
        self.tasks = self._tasks()
        self._cache: tuple[Path, object] | None = None

    @property
    def name(self) -> str:
        return self.root.resolve().name

    # -- metadata of either layout
    def _template(self, key: str) -> str:
        t = self.info.get(key)
        if not isinstance(t, str):
            raise UserError(f"{self.root / 'meta/info.json'}: field '{key}' is missing")
        return t

    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    def _episodes_v3(self) -> list[SourceEpisode]:
        import pyarrow as pa
        import pyarrow.parquet as pq
        files = sorted((self.root / "meta" / "episodes").rglob("*.parquet"))
        if not files:
            raise UserError(f"{self.root}: no episodes (meta/episodes holds no parquet file)")
        try:
            rows = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default").to_pylist()
        except (OSError, pa.ArrowException) as e:
            raise UserError(f"{files[0].parent}: cannot read the episodes table ({e})") from None
        data_t, video_t = self._template("data_path"), self.info.get("video_path")
        out = []
        for r in sorted(rows, key=lambda r: r["episode_index"]):
            try:
                data = self.root / data_t.format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
                videos = {k: (self.root / video_t.format(video_key=k, chunk_index=r[f"videos/{k}/chunk_index"],
                                                         file_index=r[f"videos/{k}/file_index"]),
                              float(r[f"videos/{k}/from_timestamp"]), float(r[f"videos/{k}/to_timestamp"]))
                          for k in self.video_keys()}
            except (KeyError, TypeError, AttributeError) as e:
                raise UserError(f"{files[0]}: episode {r.get('episode_index')}: no field {e} for its files") from None
            out.append(SourceEpisode(int(r["episode_index"]), int(r["length"]), list(r.get("tasks") or []),
                                     data, videos, {k: v for k, v in r.items() if k.startswith("msbot/")}))
        return out

    def _episodes_v2(self) -> list[SourceEpisode]:
        path = self.root / "meta" / "episodes.jsonl"
        rows = _jsonl(path)
        data_t, video_t = self._template("data_path"), self.info.get("video_path")
        size = int(self.info.get("chunks_size") or 1000)
        out = []
        for n, r in enumerate(rows, 1):
            try:
                e = int(r["episode_index"])
                length = int(r["length"])
            except (KeyError, TypeError, ValueError):
                raise UserError(f"{path}:{n}: needs episode_index and length") from None
            chunk = e // size
            videos = {k: (self.root / video_t.format(episode_chunk=chunk, video_key=k, episode_index=e),
                          0.0, math.inf) for k in self.video_keys()}
            out.append(SourceEpisode(e, length, list(r.get("tasks") or []),
                                     self.root / data_t.format(episode_chunk=chunk, episode_index=e), videos))
        return sorted(out, key=lambda x: x.index)

    def _tasks(self) -> dict[int, str]:
        import pyarrow.parquet as pq
        if self.version == "v3.0":
            path = self.root / "meta" / "tasks.parquet"
            if not path.exists():
                return {}
            t = pq.read_table(path).to_pydict()
            names = t.get("task") or t.get("__index_level_0__") or []
            return {int(i): str(s) for i, s in zip(t.get("task_index", []), names)}
        path = self.root / "meta" / "tasks.jsonl"
        return {int(r["task_index"]): str(r["task"]) for r in _jsonl(path)} if path.exists() else {}

    def description(self) -> str:
        texts = list(dict.fromkeys([*self.tasks.values(), *(t for e in self.episodes for t in e.tasks)]))
        return "\n".join(texts)

    # -- one episode's rows
    def rows(self, ep: SourceEpisode, columns) -> dict[str, list]:
        """The episode's frame rows in frame order, for the given columns (those the data has)."""
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq
        if self._cache is None or self._cache[0] != ep.data:
            if not ep.data.exists():
                raise UserError(f"{ep.data}: no such file (episode {ep.index}'s data, info.json's data_path)")
            try:
                self._cache = (ep.data, pq.read_table(ep.data))
            except (OSError, pa.ArrowException) as e:
                raise UserError(f"{ep.data}: cannot read ({e})") from None
        table = self._cache[1]
        if "episode_index" in table.column_names:
            table = table.filter(pc.equal(table["episode_index"], ep.index))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        if table.num_rows != ep.length:
            raise UserError(f"{ep.data}: episode {ep.index} has {table.num_rows} rows, meta/ says {ep.length}")
        return {c: table[c].to_pylist() for c in columns if c in table.column_names}

    def subtasks(self) -> list[str]:
        """The subtask names the dataset's annotations use, in the order episodes first show them."""
        names: list[str] = []
        if "language_persistent" not in self.features:
            return names
        for ep in self.episodes:
            cols = self.rows(ep, ["language_persistent"])
            for r in sorted((cols.get("language_persistent") or [None])[0] or [], key=lambda r: r["timestamp"]):
                if r.get("style") == "subtask" and r.get("content") not in names:
                    names.append(r["content"])
        return names


def _jsonl(path: Path) -> list[dict]:
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None
    out = []
    for n, line in enumerate(lines, 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except ValueError:
                raise UserError(f"{path}:{n}: not valid JSON") from None
    return out


# ---------------------------------------------------------------- what the dataset's features become

@dataclass
class Layout:
    """Which feature becomes which stream."""
    cameras: dict[str, tuple[str, str, str]]   # stream -> (feature key, kind image|depth, "video"|"image")
    action: str | None                          # the action feature
    state: str | None
    vectors: dict[str, str] = field(default_factory=dict)   # vector stream -> feature key
    notes: list[str] = field(default_factory=list)


def _is_depth(feature: dict) -> bool:
    info = feature.get("info") or feature.get("video_info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map"))


def _vector_feature(f: dict) -> bool:
    return f.get("dtype") in ("float32", "float64", "int32", "int64") and len(f.get("shape") or []) == 1


def layout_of(src: LeRobotSource) -> Layout:
    """The streams the dataset's own features suggest."""
    cams, taken = {}, set()
    for key, f in src.features.items():
        if f.get("dtype") in ("video", "image"):
            kind = "depth" if _is_depth(f) else "image"
            name = "depth" if kind == "depth" and "depth" not in taken else stream_name(key, taken)
            taken.add(name)
            cams[name] = (key, kind, f["dtype"])
    action = "action" if "action" in src.features and _vector_feature(src.features["action"]) else None
    state = "observation.state" if "observation.state" in src.features else None
    vectors = {}
    for key, f in src.features.items():
        if key.startswith("observation.") and key != state and _vector_feature(f) and key not in ("observation.stage",):
            if key == "observation.audio" or (f.get("shape") or [0])[0] > 64:
                continue
            name = stream_name(key, taken | set(vectors))
            vectors[name] = key
    notes = []
    if action is None and state is not None:
        notes.append("the dataset has no `action` feature: each step's action is its observation.state")
    return Layout(cams, action or state, state, vectors, notes)


def _units(values: np.ndarray, names: list[str]) -> list[str]:
    """LeRobot records no units: radians where every value lies within +-2 pi, else left for the user to say."""
    if values.size and np.nanmax(np.abs(values)) <= 2 * math.pi + 0.1:
        return ["rad"] * len(names)
    return ["unknown"] * len(names)


def starting_spec(src: LeRobotSource, name: str | None = None) -> TaskSpec:
    """A task spec written from the dataset's own metadata."""
    lay = layout_of(src)
    first = src.episodes[0]
    sample = src.rows(first, [c for c in (lay.action, lay.state) if c])

    def vector(key: str) -> Vector:
        f = src.features[key]
        n = int(f["shape"][0])
        names = _names(f, n)
        values = np.asarray(sample.get(key) or [], np.float64).reshape(-1, n)
        grip = next((x for x in names if "gripper" in x.lower()), None)
        units = _units(values, names)
        if grip is not None and units[names.index(grip)] == "unknown":
            units[names.index(grip)] = "percent" if values.size and values[:, names.index(grip)].max() > 2 else \
                "unknown"
        return Vector(tuple(names), tuple(units), grip)

    sensors = [Sensor(s, kind, src.fps) for s, (_, kind, _) in lay.cameras.items()]
    for s, key in lay.vectors.items():
        v = vector(key)
        sensors.append(Sensor(s, "vector", src.fps, v))
    stages = src.subtasks() or ["stage_1", "stage_2", "stage_3"]
    notes = [f"LeRobot {src.version} dataset {src.name}, robot {src.info.get('robot_type') or 'unknown'}, "
             f"{len(src.episodes)} episodes at {src.fps:g} fps."]
    if not src.subtasks():
        notes.append("It has no subtask annotations: the stages are placeholders; rename them (or add some).")
    notes.append("LeRobot records no units: 'unknown' ones are yours to fill in (SO-100/101 joints are degrees or "
                 "-100..100).")
    notes += lay.notes
    cameras = {s: key for s, (key, _, _) in lay.cameras.items()}
    source = {"cameras": cameras, "vectors": lay.vectors}
    if lay.action:
        source["action"] = lay.action
    if lay.state:
        source["state"] = lay.state
    spec_name = name or task_name(src.name)
    text = spec_text(spec_name, src.fps, stages, src.description(), sensors,
                     action=vector(lay.action) if lay.action else None,
                     state=vector(lay.state) if lay.state else None,
                     sources={"lerobot": _flat(source)}, notes=notes)
    return parse_task(text, f"<starting spec of {src.root}>")


def _flat(source: dict) -> dict:
    """[sources.lerobot] as TOML-writable values: the tables become "stream=key" lists."""
    return {k: [f"{a}={b}" for a, b in v.items()] if isinstance(v, dict) else v for k, v in source.items()}


def layout_for(src: LeRobotSource, spec: TaskSpec) -> Layout:
    """Which feature becomes which of the spec's streams: the spec's [sources.lerobot] where it says, else by name;
    checked against the dataset."""
    guess = layout_of(src)
    table = spec.sources.get("lerobot", {})
    where = f"{spec.path}: [sources.lerobot]"

    def pairs(key: str, default: dict) -> dict:
        got = table.get(key)
        if got is None:
            return default
        if not isinstance(got, list) or not all(isinstance(x, str) and "=" in x for x in got):
            raise UserError(f"{where}: field '{key}' must list \"stream=feature\" strings")
        return dict(x.split("=", 1) for x in got)

    cameras = pairs("cameras", {s: key for s, (key, _, _) in guess.cameras.items()})
    out = Layout({}, table.get("action", guess.action), table.get("state", guess.state),
                 pairs("vectors", guess.vectors), guess.notes)
    for stream in spec.modalities:
        kind = spec.kind(stream)
        if kind == "vector":
            if stream not in out.vectors:
                raise UserError(f"{spec.path}: vector sensor {stream!r} has no feature in {src.root} "
                                "(name it in [sources.lerobot] vectors)")
            continue
        if kind == "audio":
            continue
        key = cameras.get(stream)
        if key is None or key not in src.features:
            have = ", ".join(k for k, f in src.features.items() if f.get("dtype") in ("video", "image"))
            raise UserError(f"{spec.path}: modality {stream!r} has no camera feature in {src.root} "
                            f"(cameras: {have or 'none'}; name one in [sources.lerobot] cameras)")
        out.cameras[stream] = (key, "depth" if _is_depth(src.features[key]) else "image",
                               src.features[key]["dtype"])
    out.vectors = {s: k for s, k in out.vectors.items() if s in spec.modalities}
    for role, key, vec in (("action", out.action, spec.action_vector), ("state", out.state, spec.state)):
        if vec is None:
            continue
        f = src.features.get(key or "")
        if f is None:
            raise UserError(f"{spec.path}: [{role}] has no feature in {src.root} (name it in [sources.lerobot])")
        if int((f.get("shape") or [0])[0]) != vec.size:
            raise UserError(f"{spec.path}: [{role}] names {vec.size} elements, {src.root}'s {key} has "
                            f"{f.get('shape')}")
    return out


# ---------------------------------------------------------------- video

@dataclass
class Video:
    """One episode's frames of one video feature, ready to write: remuxed access units (written through a
    PassThrough), messages a StreamEncoder made (transcoded), or depth frames in millimetres."""
    fmt: str                       # the stored format (h264, h265, av1, vp9), or "depth"
    units: list                    # one per frame: an access unit, an encoded message, or a uint16 mm frame
    size: tuple[int, int] | None
    encoder: object = None         # the StreamEncoder of transcoded frames (its channel metadata)

    @property
    def remuxed(self) -> bool:
        return self.encoder is None and self.fmt != "depth"


def _codec_name(name: str) -> str:
    name = str(name or "").lower()
    return CODEC_ALIASES.get(name, name)


def _open_video(path: Path, key: str, src: LeRobotSource):
    import av
    if not path.exists():
        elsewhere = sorted(p for p in src.root.rglob("*.mp4") if key in p.parts or key in p.name)
        hint = f"; {len(elsewhere)} .mp4 files of {key} lie elsewhere, e.g. {elsewhere[0].relative_to(src.root)}" \
            if elsewhere else ""
        raise VideoProblem(f"{path}: no such file (info.json's video_path){hint}")
    try:
        return av.open(str(path))
    except av.error.FFmpegError as e:
        raise VideoProblem(f"{path}: cannot open ({e})") from None


def read_video(src: LeRobotSource, ep: SourceEpisode, key: str, n: int, transcode: bool) -> Video:
    """The episode's n frames of one video feature, as stored messages' payloads."""
    import av
    from av.bitstream import BitStreamFilterContext
    path, start, end = ep.videos[key]
    feature = src.features[key]
    info = feature.get("info") or feature.get("video_info") or {}
    container = _open_video(path, key, src)
    try:
        stream = container.streams.video[0]
        actual = _codec_name(stream.codec_context.name)
        declared = _codec_name(info.get("video.codec"))
        if declared and declared != actual:
            raise VideoProblem(f"{path}: the video is {actual}, info.json's {key} says {declared}")
        half = 0.5 / src.fps
        if start > 0:
            container.seek(int(start / stream.time_base), stream=stream, backward=True, any_frame=False)
        packets = []
        for p in container.demux(stream):
            if p.size == 0 or p.pts is None:
                continue
            t = float(p.pts * stream.time_base)
            if p.dts is not None and float(p.dts * stream.time_base) >= end + 1.0:
                break
            packets.append((t, p))
        depth = _is_depth(feature)
        taken = [p for t, p in packets if start - half <= t < end - half]
        size = (stream.codec_context.width, stream.codec_context.height)
        fmt = REMUXABLE.get(stream.codec_context.name)
        pts = [p.pts for p in taken]
        in_order = all(a < b for a, b in zip(pts, pts[1:]))
        if not depth and not transcode and fmt and taken and taken[0].is_keyframe and in_order:
            bsf = None
            extradata = stream.codec_context.extradata or b""
            if fmt in ("h264", "h265") and extradata[:1] == b"\x01":   # avcC/hvcC: length-prefixed NAL units
                bsf = BitStreamFilterContext("h264_mp4toannexb" if fmt == "h264" else "hevc_mp4toannexb", stream)
            units = []
            for p in taken:
                for q in (bsf.filter(p) if bsf else [p]):
                    units.append(bytes(q))
            if bsf is not None:
                units += [bytes(q) for q in bsf.filter(None)]
            if fmt == "av1":
                units = _av1_with_headers(units, [p.is_keyframe for p in taken], stream.codec_context.extradata)
            video = Video(fmt, units, size)
        else:
            video = _decoded(container, stream, taken, packets, start, end, half, depth, feature, path)
    except av.error.FFmpegError as e:
        raise VideoProblem(f"{path}: cannot read ({e})") from None
    finally:
        container.close()
    if len(video.units) != n:
        raise VideoProblem(f"{path}: episode {ep.index} has {n} frames in the data but {len(video.units)} in "
                           f"the video")
    if video.remuxed and not is_keyframe(video.units[0], video.fmt):
        raise VideoProblem(f"{path}: episode {ep.index}'s first {video.fmt} frame is not a keyframe")
    return video


def _av1_with_headers(units: list[bytes], keys: list[bool], extradata: bytes | None) -> list[bytes]:
    """Every AV1 keyframe carries its sequence header (foxglove.CompressedVideo asks for it; a decoder starting
    there needs it): where MP4 kept it only in the av1C box, it is put in front."""
    header = bytes(extradata[4:]) if extradata and len(extradata) > 4 else b""
    return [header + u if k and header and not is_keyframe(u, "av1") else u for u, k in zip(units, keys)]


def _decoded(container, stream, taken, packets, start, end, half, depth, feature, path) -> Video:
    """Decode the frames of [start, end) from the keyframe before; depth as millimetres, colour encoded as h264."""
    frames = []
    first = next((i for i, (_, p) in enumerate(packets) if p.is_keyframe), 0)
    dec = stream.codec_context
    for _, p in packets[first:]:
        frames += [f for f in dec.decode(p)]
    frames += list(dec.decode(None))
    chosen = [f for f in frames if f.pts is not None and start - half <= float(f.pts * stream.time_base) < end - half]
    chosen.sort(key=lambda f: f.pts)
    if depth:
        info = feature.get("info") or feature.get("video_info") or {}
        units = [_depth_mm(f.to_ndarray(format="gray12le" if f.format.name.startswith("gray12") else "gray16le"),
                           info) for f in chosen]
        return Video("depth", units, None)
    enc = StreamEncoder(parse_encoding(TRANSCODE, "image"), float(stream.average_rate or 30))
    units = [enc.encode(f.to_ndarray(format="rgb24"), 0, "camera") for f in chosen]
    return Video("h264", units, None, enc)


def _depth_mm(codes: np.ndarray, info: dict) -> np.ndarray:
    """lerobot's dequantisation of a depth video's 12-bit codes, as millimetres."""
    lo, hi = float(info.get("video.depth_min", 0.01)), float(info.get("video.depth_max", 10.0))
    shift, use_log = float(info.get("video.shift", 3.5)), bool(info.get("video.use_log", True))
    q = codes.astype(np.float64) / 4095.0
    if use_log:
        a, b = math.log(lo + shift), math.log(hi + shift)
        metres = np.exp(a + q * (b - a)) - shift
    else:
        metres = lo + q * (hi - lo)
    return np.clip(np.rint(metres * 1000), 0, 65535).astype(np.uint16)


# ---------------------------------------------------------------- labels

def _labels(cols: dict, spec: TaskSpec, where: str) -> list[int] | None:
    """Per-frame stage indices from the episode's annotations, or None."""
    if "observation.stage" in cols:
        return [int(x) for x in cols["observation.stage"]]
    t = [float(x) for x in cols.get("timestamp", [])]
    index = {s: k for k, s in enumerate(spec.stages)}
    rows = (cols.get("language_persistent") or [None])[0] or []
    spans = sorted((r["timestamp"], r["content"]) for r in rows if r.get("style") == "subtask")
    if spans:
        unknown = [c for _, c in spans if c not in index]
        if unknown:
            raise UserError(f"{where}: subtask {unknown[0]!r} is not a stage of {spec.name} ({', '.join(spec.stages)})")
        return [index[max((s for s in spans if s[0] <= x + 1e-6), default=spans[0])[1]] for x in t]
    if "subtask_index" in cols:
        got = [int(x) for x in cols["subtask_index"]]
        if got and not 0 <= min(got) <= max(got) < spec.num_stages:
            raise UserError(f"{where}: subtask_index {max(got)} is beyond {spec.name}'s {spec.num_stages} stages")
        return got
    return None


# ---------------------------------------------------------------- the import

def choose_spec(src: LeRobotSource, cfg: LeRobotImportConfig) -> TaskSpec:
    if cfg.task:
        return load_task(cfg.task)
    if src.msbot and src.msbot.get("task") and "action.id" in src.features:
        return load_task(src.msbot["task"])
    return starting_spec(src)


def import_lerobot(src: str | Path, dataset: str | Path, cfg: LeRobotImportConfig = LeRobotImportConfig()
                   ) -> ImportReport:
    if cfg.video not in ("remux", "transcode"):
        raise UserError(f"--video {cfg.video!r}: choose remux or transcode")
    source = LeRobotSource(src)
    spec = choose_spec(source, cfg)
    if spec.discrete:
        return _import_named(source, spec, dataset, cfg)
    layout = layout_for(source, spec)
    robot = source.info.get("robot_type") or "lerobot"
    with ImportRun(dataset, spec, str(source.root), len(source.episodes), cfg.operator, robot) as run:
        run.report.notes += layout.notes
        for ep in source.episodes:
            eid = f"{task_name(source.name)}-{ep.index:06d}"
            if run.done(eid, source.root):
                continue
            cols = source.rows(ep, [*STANDARD, "source_time", layout.action, layout.state, *layout.vectors.values(),
                                    "language_persistent", "subtask_index"])
            _write_continuous(run, source, spec, layout, ep, eid, cols, cfg)
    return run.report


def _episode_times(cols: dict, n: int, fps: float) -> np.ndarray:
    times = cols.get("source_time") or cols.get("timestamp") or [k / fps for k in range(n)]
    return BASE_NS + np.round(np.asarray(times, np.float64) * 1e9).astype(np.int64)


def _cameras(run: ImportRun, source: LeRobotSource, layout: Layout, ep: SourceEpisode, eid: str, n: int,
             cfg: LeRobotImportConfig) -> tuple[dict, list[str]]:
    """Per camera stream its Video, and the streams left out (with --skip-missing-video)."""
    videos, lacking = {}, []
    for stream, (key, kind, dtype) in layout.cameras.items():
        if dtype != "video":
            continue
        try:
            videos[stream] = read_video(source, ep, key, n, cfg.video == "transcode")
        except VideoProblem as e:
            if not cfg.skip_missing_video:
                raise UserError(f"{e} (--skip-missing-video imports the rest)") from None
            lacking.append(stream)
            run.report.notes.append(f"{eid}: without /{stream}: {e}")
    return videos, lacking


def _write_cameras(writer, run, videos: dict, image_cols: dict, t_ns: np.ndarray, fps: float):
    """Every camera frame at its step's time less 1 ns, one stream after the other within each chunk of time."""
    encoders = {}
    for stream, v in videos.items():
        if v.fmt == "depth":   # exact millimetres, compact
            encoders[stream] = StreamEncoder(parse_encoding("delta", "depth"), fps)
        elif v.remuxed:
            keys = [k for k, u in enumerate(v.units) if is_keyframe(u, v.fmt)]
            encoders[stream] = PassThrough(v.fmt, v.size, keys, len(v.units))
        else:
            encoders[stream] = v.encoder
        writer.declare(stream, encoders[stream])
    for stream in image_cols:
        writer.declare(stream, PassThrough("png"))
    for k, ns in enumerate(t_ns):
        at = int(ns) - 1
        for stream, v in videos.items():
            enc = encoders[stream]
            if v.fmt == "depth":
                writer.write(stream, at, enc.encode(v.units[k], at, stream), at, "depth")
            elif v.remuxed:
                writer.write(stream, at, enc.message(v.units[k], at, stream), at, "image")
            else:   # transcoded: the encoder's message already, given its time
                writer.write(stream, at, _restamp(v.units[k], at), at, "image")
        for stream, cells in image_cols.items():
            cell = cells[k]
            data = cell.get("bytes") if isinstance(cell, dict) else cell
            if data:
                fmt = "png" if bytes(data[:4]) == b"\x89PNG" else "jpeg"
                writer.write(stream, at, PassThrough(fmt).message(bytes(data), at, stream), at, "image")
        run.tick(len(videos) + len(image_cols))


def _restamp(payload: bytes, ns: int) -> bytes:
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    msg = CompressedVideo()
    msg.ParseFromString(payload)
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(ns), 1_000_000_000)
    return msg.SerializeToString()


def _write_continuous(run, source, spec, layout, ep, eid, cols, cfg):
    n = ep.length
    t_ns = _episode_times(cols, n, source.fps)
    videos, lacking = _cameras(run, source, layout, ep, eid, n, cfg)
    image_cols = {}
    for stream, (key, _, dtype) in layout.cameras.items():
        if dtype == "image":
            image_cols[stream] = source.rows(ep, [key])[key]
    where = f"{ep.data} episode {ep.index}"
    labels = _labels(cols, spec, where)
    task = next(iter(ep.tasks), "") or source.tasks.get(int((cols.get("task_index") or [0])[0]), "")
    sensors = {s: {"rate_hz": source.fps, "from": f"lerobot {layout.cameras[s][0]}"} for s in layout.cameras
               if s in videos or s in image_cols}
    record = labels_record(labels, "human", f"lerobot:{source.name}", spec.stages,
                           {"imported_from": str(source.root), "lerobot_episode": ep.index}) if labels else None
    with run.episode(eid, spec.resolve_params({}), sensors, expected=n * (len(videos) + len(image_cols) + 2),
                     labels=record, imported_from=str(source.root), lerobot_episode=ep.index, lerobot_task=task,
                     lacking_streams=lacking) as w:
        w.name_vectors(spec)
        for s, key in layout.vectors.items():
            vec = spec.sensors[s].vector
            w.channel(s, "vector", {"msbot.names": list(vec.names), "msbot.units": list(vec.units)})
        _write_cameras(w, run, videos, image_cols, t_ns, source.fps)
        action = cols.get(layout.action) or []
        state = cols.get(layout.state) if spec.state is not None else None
        for k in range(n):
            ns = int(t_ns[k])
            if state is not None:   # (a feature of one element is a plain column: atleast_1d)
                w.write_vector("state", ns, np.atleast_1d(state[k]))
            for s, key in layout.vectors.items():
                if cols.get(key) is not None:
                    w.write_vector(s, ns, np.atleast_1d(cols[key][k]))
            w.write_json("action", ns, {"step": k, "values": np.atleast_1d(action[k]).astype(float).tolist()})
        run.tick(2 * n)


# ---------------------------------------------------------------- named actions (msbot exports, mapped specs)

def _import_named(source: LeRobotSource, spec: TaskSpec, dataset, cfg: LeRobotImportConfig) -> ImportReport:
    """A spec of named actions: an msbot export (action.id, its stage column, audio windows, real capture times), or
    any dataset through the spec's [continuous_actions] mapping. Control steps every fps / control_hz frames."""
    stride = source.fps / spec.control_hz
    if stride < 1 or abs(stride - round(stride)) > 1e-9:
        raise UserError(f"{source.root}: {source.fps:g} fps is not a whole multiple of {spec.name}'s control rate "
                        f"({spec.control_hz:g} Hz)")
    stride = int(round(stride))
    if "action.id" not in source.features:
        c = spec.continuous_actions
        if c is None:
            raise UserError(f"spec {spec.name}: the dataset's actions are continuous vectors; add a "
                            "[continuous_actions] table to the spec saying how they map onto its actions, or "
                            "import without --task (a spec of its own vectors)")
        if c.feature not in source.features:
            raise UserError(f"{source.root}: no {c.feature!r} feature for the spec's [continuous_actions]")
    layout = layout_of(source)
    audio_rate = int(((source.msbot or {}).get("audio") or {}).get("sample_rate") or 16000)
    robot = source.info.get("robot_type") or "lerobot"
    with ImportRun(dataset, spec, str(source.root), len(source.episodes), cfg.operator, robot) as run:
        for ep in source.episodes:
            cols = source.rows(ep, [*STANDARD, "source_time", "action", "action.id", "observation.state",
                                    "observation.stage", "observation.audio", "language_persistent",
                                    "subtask_index", (spec.continuous_actions or _NO).feature])
            meta_row = ep.extra
            eid = meta_row.get("msbot/source_episode") or f"{task_name(source.name)}-{ep.index:06d}"
            if run.done(eid, source.root):
                continue
            _write_named(run, source, spec, layout, ep, eid, cols, meta_row, stride, audio_rate, cfg)
    return run.report


class _NO:
    feature = "action"


def _write_named(run, source, spec, layout, ep, eid, cols, meta_row, stride, audio_rate, cfg):
    n = ep.length
    t_ns = _episode_times(cols, n, source.fps)
    rows = list(range(n))
    steps = rows[::stride]   # frames at the camera rate: the action is held over its step
    moves = None
    if "action.id" in cols:
        ids = [int(cols["action.id"][i]) for i in steps]
    else:
        vectors = [cols[spec.continuous_actions.feature][i] for i in steps]
        ids = spec.actions_from_vectors(vectors).tolist()
        mm_deg = spec.moves_from_vectors(vectors)
        moves = np.column_stack([mm_deg[:, :3] / 1000, np.radians(mm_deg[:, 3])]).tolist()
    cams = Layout({s: v for s, v in layout.cameras.items() if s in spec.modalities}, None, None)
    missing = [m for m in spec.modalities if spec.kind(m) in ("image", "depth") and m not in cams.cameras]
    if missing:
        raise UserError(f"{source.root}: no video for {spec.name}'s modality {missing[0]!r} "
                        f"(videos: {', '.join(source.video_keys()) or 'none'})")
    videos, lacking = _cameras(run, source, cams, ep, eid, n, cfg)
    params = json.loads(meta_row.get("msbot/parameters") or "{}") or {}
    params = spec.resolve_params({k: str(v) for k, v in params.items()})
    labels = _labels(cols, spec, f"{ep.data} episode {ep.index}")
    if labels is not None:
        labels = [labels[i] for i in steps]
        source_ = meta_row.get("msbot/label_source") or "human"
        # an msbot export's observation.stage is in its dataset's stages then, which may have been renamed or merged
        named = (source.msbot or {}).get("stages") if "observation.stage" in cols else None
        record = labels_record(labels, source_ if source_ != "truth" else "human",
                               meta_row.get("msbot/label_author") or f"lerobot:{source.name}", named or spec.stages,
                               {"imported_from": str(source.root), "lerobot_episode": ep.index,
                                "revision": meta_row.get("msbot/label_revision")})
    else:
        record = None
    sensors = {m: {"rate_hz": source.fps, "from": "lerobot video"} for m in videos}
    task = source.tasks.get(int((cols.get("task_index") or [0])[0]), "")
    with run.episode(eid, params, sensors, expected=n * (len(videos) + 1), labels=record,
                     imported_from=str(source.root), lerobot_episode=ep.index, lerobot_task=task,
                     lacking_streams=lacking) as w:
        _write_cameras(w, run, videos, {}, t_ns, source.fps)
        state, audio = cols.get("observation.state"), cols.get("observation.audio")
        for j, i in enumerate(steps):
            ns = int(t_ns[i])
            if state is not None and len(state[i]) == 4:
                w.write("pose", ns, encode_pose(state[i], ns))
            if audio is not None:   # the step's window: the samples just before it (windows tile the steps)
                pcm = np.clip(np.rint(np.asarray(audio[i]) * 32768), -32768, 32767).astype(np.int16)
                start = ns - round(len(pcm) * 1e9 / audio_rate)
                w.write("audio", start, encode_audio(pcm, start, audio_rate), start)
            a = spec.action(ids[j])
            w.write_json("action", ns, {"step": j, "action": a.id, "name": a.name, "key": a.key,
                                        "move": moves[j] if moves is not None else a.move()})
        run.tick(len(steps))
