"""`msbot import lerobot`: a LeRobot v3.0 dataset (ours, or one recorded with lerobot-record) as msbot episodes.

Each LeRobot episode becomes one episode file: its video frames as /rgb, /tactile (JPEG) and /depth (16UC1 mm,
dequantised as lerobot does), its state as /pose where it is [x, y, z, phi], its actions as /action (named
actions of the task spec: `action.id` where the dataset has it, else the spec's [continuous_actions] mapping of the
action vector, whose measured move is kept as the message's `move`), at the frames' times (`source_time` where an msbot export kept it, else `timestamp`). Stage labels
come from `observation.stage` or the subtask rows of `language_persistent` (their text names the stage) and are
stored as a revision; an msbot export's rows name the source they came from. An msbot export's audio windows
(`observation.audio`, the samples before each frame) come back as /audio chunks, one per control step.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..format.dataset import Dataset
from ..format.episode import EpisodeWriter, encode_audio, encode_depth, encode_image, encode_pose, episode_meta
from ..format.spec import TaskSpec, load_task
from ..progress import progress

@dataclass(frozen=True)
class LeRobotImportConfig:
    task: str | None = None       # spec name or file; default: the task an msbot export names
    operator: str = "lerobot-import"
    jpeg_quality: int = 90


@dataclass
class ImportResult:
    episodes: int
    frames: int
    labelled: int


def _read_info(src: Path) -> dict:
    path = src / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{src}: not a LeRobot dataset (no meta/info.json)") from None
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: cannot read ({e})") from None
    if info.get("codebase_version") != "v3.0":
        raise UserError(f"{path}: codebase_version {info.get('codebase_version')!r}; only LeRobot v3.0 is read")
    return info


def _spec(src: Path, info: dict, cfg: LeRobotImportConfig) -> TaskSpec:
    name = cfg.task or (info.get("msbot") or {}).get("task")
    if not name:
        raise UserError(f"{src}: not an msbot export, so no task spec is named; give --task SPEC (a spec whose "
                        "stages are the dataset's subtasks and whose [continuous_actions] says how its action "
                        "vector maps onto the spec's actions)")
    return load_task(name)


def _table(files: list[Path]):
    import pyarrow as pa
    import pyarrow.parquet as pq
    if not files:
        return None
    return pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")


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


def _video_frames(src: Path, info: dict, key: str, ep: dict, n: int, fps: int) -> list[np.ndarray]:
    """The episode's n frames of one video (its file holds episodes back to back)."""
    import av
    feature = info["features"][key].get("info", {})
    depth = bool(feature.get("is_depth_map") or feature.get("video.is_depth_map"))
    chunk, file = ep[f"videos/{key}/chunk_index"], ep[f"videos/{key}/file_index"]
    start = float(ep[f"videos/{key}/from_timestamp"])
    path = src / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
    out = []
    try:
        with av.open(str(path)) as c:
            stream = c.streams.video[0]
            c.seek(int(start / stream.time_base), stream=stream, backward=True, any_frame=False)
            for f in c.decode(stream):
                t = float(f.pts * stream.time_base)
                if t < start - 0.5 / fps:
                    continue
                if len(out) == n:
                    break
                if depth:
                    out.append(_depth_mm(f.to_ndarray(format="gray12le" if f.format.name.startswith("gray12")
                                                      else "gray16le"), feature))
                else:
                    out.append(f.to_ndarray(format="rgb24"))
    except (OSError, av.FFmpegError) as e:
        raise UserError(f"{path}: cannot decode ({e})") from None
    if len(out) != n:
        raise UserError(f"{path}: episode {ep['episode_index']} has {n} frames in the data but {len(out)} in "
                        f"the video")
    return out


def _stream_name(key: str, info: dict) -> str:
    """observation.images.rgb -> rgb; a depth-map video is /depth whatever its key."""
    feature = info["features"][key].get("info", {})
    return "depth" if feature.get("is_depth_map") or feature.get("video.is_depth_map") else key.rsplit(".", 1)[-1]


def _labels(cols: dict, rows: np.ndarray, spec: TaskSpec) -> list[int] | None:
    if "observation.stage" in cols:
        return [int(cols["observation.stage"][i]) for i in rows]
    if "language_persistent" not in cols:
        return None
    spans = sorted((r["timestamp"], r["content"]) for r in (cols["language_persistent"][rows[0]] or [])
                   if r.get("style") == "subtask")
    if not spans:
        return None
    index = {s: k for k, s in enumerate(spec.stages)}
    unknown = [c for _, c in spans if c not in index]
    if unknown:
        raise UserError(f"subtask {unknown[0]!r} is not a stage of {spec.name} ({', '.join(spec.stages)})")
    t = [float(cols["timestamp"][i]) for i in rows]
    return [index[max((s for s in spans if s[0] <= x + 1e-6), default=spans[0])[1]] for x in t]


def import_lerobot(src: str | Path, dataset: str | Path, cfg: LeRobotImportConfig = LeRobotImportConfig()
                   ) -> ImportResult:
    src = Path(src)
    info = _read_info(src)
    spec = _spec(src, info, cfg)
    fps = int(info["fps"])
    episodes = _table(sorted((src / "meta" / "episodes").rglob("*.parquet")))
    data = _table(sorted((src / "data").rglob("*.parquet")))
    if episodes is None or data is None:
        raise UserError(f"{src}: no episodes (meta/episodes or data/ holds no parquet file)")
    tasks = _table([src / "meta" / "tasks.parquet"]) if (src / "meta" / "tasks.parquet").exists() else None
    task_text = {}
    if tasks is not None:
        t = tasks.to_pydict()
        names = t.get("task") or t.get("__index_level_0__") or []
        task_text = dict(zip(t["task_index"], names))
    cols = data.to_pydict()
    if "action.id" not in cols:
        c = spec.continuous_actions
        if c is None:
            raise UserError(f"spec {spec.name}: the dataset's actions are continuous vectors; add a "
                            "[continuous_actions] table to the spec saying how they map onto its actions")
        if c.feature not in cols:
            raise UserError(f"{src}: no {c.feature!r} column for the spec's [continuous_actions]")
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    audio_rate = int(((info.get("msbot") or {}).get("audio") or {}).get("sample_rate") or 16000)
    stride = fps / spec.control_hz
    if stride < 1 or abs(stride - round(stride)) > 1e-9:
        raise UserError(f"{src}: {fps} fps is not a whole multiple of {spec.name}'s control rate "
                        f"({spec.control_hz:g} Hz)")
    stride = int(round(stride))
    by_episode: dict[int, list[int]] = {}
    for i, e in enumerate(cols["episode_index"]):
        by_episode.setdefault(int(e), []).append(i)
    total = labelled = 0
    with Dataset(dataset, create=True) as ds, progress() as bar:
        job = bar.add_task(f"importing {src.name}", total=len(episodes), status="")
        for ep in episodes.to_pylist():
            e = int(ep["episode_index"])
            rows = np.array(sorted(by_episode.get(e, []), key=lambda i: cols["frame_index"][i]))
            if len(rows) == 0:
                raise UserError(f"{src}: episode {e} has no frames in data/")
            n = len(rows)
            steps = rows[::stride]   # frames at the camera rate: the action is held over its step
            times = cols["source_time"] if "source_time" in cols else cols["timestamp"]
            t_ns = 1_000_000_000 + (np.array([times[i] for i in rows], np.float64) * 1e9).round().astype(np.int64)
            moves = None   # the measured move of each step, where the dataset has continuous actions
            if "action.id" in cols:
                ids = [int(cols["action.id"][i]) for i in steps]
            else:
                vectors = [cols[spec.continuous_actions.feature][i] for i in steps]
                ids = spec.actions_from_vectors(vectors).tolist()
                mm_deg = spec.moves_from_vectors(vectors)
                moves = np.column_stack([mm_deg[:, :3] / 1000, np.radians(mm_deg[:, 3])]).tolist()
            frames = {_stream_name(k, info): _video_frames(src, info, k, ep, n, fps) for k in video_keys}
            params = json.loads(ep.get("msbot/parameters") or "{}") or {}
            params = spec.resolve_params({k: str(v) for k, v in params.items()}) if params else \
                spec.resolve_params({})
            eid = ep.get("msbot/source_episode") or f"{src.name}-{e:06d}"
            path = ds.episodes_dir / f"{eid}.mcap"
            if path.exists():
                raise UserError(f"{path}: already exists; import into another dataset")
            sensors = {m: {"rate_hz": float(fps), "from": "lerobot video"} for m in frames}
            meta = episode_meta(spec, params, eid, cfg.operator, info.get("robot_type") or "lerobot", sensors,
                                imported_from=str(src), lerobot_episode=e,
                                lerobot_task=task_text.get(cols["task_index"][rows[0]], ""))
            writer = EpisodeWriter(path, meta)
            state, audio = cols.get("observation.state"), cols.get("observation.audio")
            for k, i in enumerate(rows):
                ns = int(t_ns[k])
                for m, imgs in frames.items():   # a frame shows what was seen just before its time
                    if m == "depth":
                        writer.write(m, ns - 1, encode_depth(imgs[k], ns - 1), ns - 1)
                    else:
                        writer.write(m, ns - 1, encode_image(imgs[k], ns - 1, m, cfg.jpeg_quality), ns - 1)
                if k % stride:
                    continue
                if state is not None and len(state[i]) == 4:
                    writer.write("pose", ns, encode_pose(state[i], ns))
                if audio is not None:   # the step's window: the samples just before it (windows tile the steps)
                    pcm = np.clip(np.rint(np.asarray(audio[i]) * 32768), -32768, 32767).astype(np.int16)
                    start = ns - round(len(pcm) * 1e9 / audio_rate)
                    writer.write("audio", start, encode_audio(pcm, start, audio_rate), start)
                j = k // stride
                a = spec.action(ids[j])
                writer.write_json("action", ns, {"step": j, "action": a.id, "name": a.name, "key": a.key,
                                                 "move": moves[j] if moves is not None else a.move()})
            writer.close({"steps": len(steps), "status": "imported"})
            row = ds.register(path)
            labels = _labels(cols, steps, spec)
            if labels is not None:
                source = ep.get("msbot/label_source") or "human"
                author = ep.get("msbot/label_author") or f"lerobot:{src.name}"
                ds.catalog.add_revision(row.id, labels, source if source != "truth" else "human", author,
                                        info={"imported_from": str(src), "lerobot_episode": e,
                                              "revision": ep.get("msbot/label_revision")})
                labelled += 1
            total += n
            bar.update(job, advance=1, status=eid)
    return ImportResult(len(episodes), total, labelled)
