"""`msbot import msbot-code`: the takes the official MS-Bot code (GeWu-Lab/MS-Bot) recorded, as episodes.

The code keeps one folder per take under its data/pour/ or data/peg/:
  00record.txt   one line per 5 Hz control step, `{action id},{unix time},[x, y, z, roll, pitch, yaw]`: the arm's
                 pose (mm, degrees) read before the step's move was sent
  01img.txt ...  one `{frame},{unix time}` line per frame of the streams it times, and a `start` line (the code
                 skips every line holding an "s"; so does this importer)
  03audio.txt    two lines, the audio's start and end unix times; audio.wav (mono int16) from the start on
  rgb/{i}.png    the frames
Everything that differs between the code's tasks comes from the task spec's [sources.msbot_code] table (see
collector/tasks/pouring.toml): the folder and the files that mark its takes, how a take folder's name splits into
the task's parameters, what each action id is, which arm angle phi is, and each stream's files and time index. A new
task of the same code is a spec change.

An episode holds the code's unix times as its clock; at each step /action (the spec's named action, with the code's
id as `source_action`), /pose and /arm_pose (the 6-D pose as the arm reported it); every frame at its listed time,
its PNG file stored as it is (foxglove.CompressedImage "png": lossless and never decoded, but six times the size of
h264 or more, which `--encode rgb=h264` re-encodes to); the audio in 50 ms chunks from 03audio.txt's start time.
/pose's phi is the turn about the base axis of the spec's `phi` angle since the take's first step: the xArm reports
fixed X-Y-Z angles, which fold over at pitch 90 deg, right where the code pours, so its pitch column is no angle to
follow. Each step's pose change is checked against its action's move.

A frame the index lists but the take lacks, or a missing audio.wav, is no error: the episode's metadata records per
stream how many frames were listed and found ("missing"), and the import says it in one line per episode. A take
whose text files do not parse stops the import before any episode is written, naming file:line and the field.
"""
from __future__ import annotations

import math
import os
import re
import wave
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from ..errors import SpecError, UserError
from ..format.codecs import PassThrough, StreamEncoder, parse_encoding
from ..format.episode import encode_audio, encode_pose
from ..format.spec import RESERVED_STREAMS, STREAM_NAME, TaskSpec, available_tasks, load_task
from .importing import ImportReport, ImportRun

SOURCE = "msbot_code"            # the spec's [sources.msbot_code] table
RECORD = "00record.txt"
ARM_POSE = "arm_pose"
ARM_NAMES = ["x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"]
ARM_UNITS = ["mm", "mm", "mm", "deg", "deg", "deg"]
ANGLES = ("roll", "pitch", "yaw")   # the xArm's fixed X-Y-Z angles: R = Rz(yaw) Ry(pitch) Rx(roll)
AUDIO_CHUNK_S = 0.05
AUDIO_SLACK_S = 0.1              # a wav this much longer or shorter than 03audio.txt's span is reported
MOVE_TOLERANCE = (0.05, 0.02)    # mm, deg: a step's pose change within this of its action's move agrees
SIGNATURES = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}
FORMATS = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg"}
NS = Decimal(1_000_000_000)


@dataclass(frozen=True)
class MsbotCodeImportConfig:
    task: str | None = None      # spec name or file; default: the shipped spec the takes' folder or files name
    operator: str = "msbot-code-import"
    encode: dict = field(default_factory=dict)   # image stream -> encoding ("h264:crf=23"); default: files as they are


# ---------------------------------------------------------------- the spec's table

@dataclass(frozen=True)
class FrameStream:
    name: str
    files: str          # path pattern in the take, {i}: the frame number
    times: str          # the index file that lists the frames' times
    fmt: str            # "png" or "jpeg"
    description: str = ""


@dataclass(frozen=True)
class AudioStream:
    name: str
    file: str
    times: str


@dataclass(frozen=True)
class CodeSource:
    """A spec's [sources.msbot_code] table, validated."""
    data_folder: str
    detect: tuple[str, ...]
    folder: tuple[str, ...]
    phi: str
    actions: dict[int, str]
    not_executed: frozenset[int]
    frames: tuple[FrameStream, ...]
    audio: AudioStream | None


def code_source(spec: TaskSpec) -> CodeSource:
    """The spec's [sources.msbot_code] table; a bad one fails in one line naming the field."""
    t = spec.sources.get(SOURCE)
    if t is None:
        raise SpecError(f"{spec.path}: task {spec.name} has no [sources.{SOURCE}] table saying how the MS-Bot "
                        "code's takes map onto it")

    def fail(fld: str, msg: str):
        raise SpecError(f"{spec.path}: field 'sources.{SOURCE}.{fld}': {msg}")

    def strings(key: str, required: bool = True) -> tuple[str, ...]:
        v = t.get(key, None if required else [])
        if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v) or (required and not v):
            fail(key, "must be a list of names" if key in t or not required else "is missing")
        return tuple(v)

    known = ("data_folder", "detect", "folder", "phi", "actions", "not_executed", "streams")
    for key in t:
        if key not in known:
            fail(key, f"unknown field (known: {', '.join(known)})")
    data_folder = t.get("data_folder")
    if not isinstance(data_folder, str) or not data_folder or "/" in data_folder:
        fail("data_folder", "must name the code's data/ folder of this task's takes (e.g. \"pour\")")
    detect = strings("detect", required=False)
    folder = strings("folder")
    for i, name in enumerate(folder):
        if name != "take" and name not in spec.parameters:
            fail(f"folder[{i}]", f"{name!r} is neither 'take' nor a parameter of {spec.name} "
                                 f"({', '.join(spec.parameters) or 'none'})")
    if len(set(folder)) != len(folder):
        fail("folder", "names a part twice")
    phi = t.get("phi")
    if phi not in ANGLES:
        fail("phi", f"must be one of {', '.join(ANGLES)} (the arm angle the task's phi actions turn)")
    if not spec.discrete:
        fail("actions", f"{spec.name} has no named actions to map the code's action ids onto")
    raw = t.get("actions")
    if not isinstance(raw, dict) or not raw:
        fail("actions", "must be a table of the code's action ids, e.g. { \"0\" = \"hold\", \"1\" = \"x+\" }")
    names = {a.name for a in spec.actions}
    actions = {}
    for key, name in raw.items():
        if not _whole(key):
            fail(f"actions.{key}", "an action id is a whole number")
        if name not in names:
            fail(f"actions.{key}", f"{name!r} is not an action of {spec.name} ({', '.join(sorted(names))})")
        actions[int(key)] = name
    not_executed = strings("not_executed", required=False)
    for i, key in enumerate(not_executed):
        if not _whole(key) or int(key) not in actions:
            fail(f"not_executed[{i}]", f"{key!r} is not one of the action ids")
        if actions[int(key)] != spec.hold.name:
            fail(f"not_executed[{i}]", f"action id {key} is not executed, so it must map to {spec.hold.name!r}")
    streams = t.get("streams")
    if not isinstance(streams, dict) or not streams:
        fail("streams", "must be a table of the takes' streams, e.g. rgb = { files = \"rgb/{i}.png\", "
                        "times = \"01img.txt\" }")
    frames, audio = [], None
    for name, s in streams.items():
        where = f"streams.{name}"
        if not STREAM_NAME.match(name) or name in RESERVED_STREAMS or name == ARM_POSE:
            fail(where, f"{name!r} is not a free stream name (lower-case letters, digits and _; not one of "
                        f"{', '.join((*RESERVED_STREAMS, ARM_POSE))})")
        if not isinstance(s, dict):
            fail(where, "must be a table")
        for key in s:
            if key not in ("files", "file", "times", "description"):
                fail(f"{where}.{key}", "unknown field (known: description, file, files, times)")
        for key in ("files", "file", "times", "description"):
            if key in s and (not isinstance(s[key], str) or not s[key]):
                fail(f"{where}.{key}", "must be a non-empty string")
        if not s.get("times"):
            fail(f"{where}.times", "is missing (the file that lists the stream's times)")
        if "files" in s and "file" in s:
            fail(where, "give files (frame pictures) or file (the audio .wav), not both")
        kind = spec.kind(name) if name in spec.modalities else None
        if "files" in s:
            fmt = FORMATS.get(Path(s["files"]).suffix.lower())
            base = Path(s["files"]).name
            try:
                numbered = base.format(i=0) != base.format(i=1) and "{" not in str(Path(s["files"]).parent)
            except (KeyError, IndexError, ValueError):
                numbered = False
            if not numbered or fmt is None:
                fail(f"{where}.files", "must be a file name pattern with {i} (the frame number) of .png or .jpg "
                                       "files, e.g. \"rgb/{i}.png\"")
            if kind not in (None, "image"):
                fail(where, f"its files are pictures, but {name} is a {kind} stream of {spec.name}; name another "
                            "stream (one outside the spec's modalities is kept beside them)")
            frames.append(FrameStream(name, s["files"], s["times"], fmt, s.get("description", "")))
        elif "file" in s:
            if kind not in (None, "audio") or audio is not None:
                fail(where, f"a .wav file is an audio stream, but {name} is a {kind} stream of {spec.name}"
                     if audio is None else "a take has one audio file")
            audio = AudioStream(name, s["file"], s["times"])
        else:
            fail(where, "needs files (frame pictures, with {i}) or file (the audio .wav)")
    return CodeSource(data_folder, detect, folder, phi, actions, frozenset(int(k) for k in not_executed),
                      tuple(frames), audio)


# ---------------------------------------------------------------- the takes' text files

def _ns(text: str) -> int:
    """Unix seconds, as written, to integer nanoseconds (exactly: a float would round them)."""
    value = Decimal(text.strip())
    if not value.is_finite():
        raise InvalidOperation
    return int((value * NS).to_integral_value())


def _whole(text: str) -> bool:
    text = text.strip()
    return text.isascii() and text.isdigit()


def _lines(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            yield n, line


def read_record(path: Path, source: CodeSource) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """00record.txt: (action ids, times ns, poses (n, 6))."""
    ids, times, poses = [], [], []
    for n, line in _lines(path):
        where = f"{path}:{n}"
        parts = line.split(",", 2)
        if len(parts) < 3:
            raise UserError(f"{where}: expected {{action id}},{{unix time}},[x, y, z, roll, pitch, yaw], "
                            f"got {line.strip()[:60]!r}")
        raw_id, raw_t, raw_pose = parts
        if not _whole(raw_id):
            raise UserError(f"{where}: field 'action id': {raw_id.strip()!r} is not a whole number")
        a = int(raw_id)
        if a not in source.actions:
            raise UserError(f"{where}: action id {a} is not one of the task's [sources.{SOURCE}] actions "
                            f"({', '.join(map(str, sorted(source.actions)))})")
        try:
            t = _ns(raw_t)
        except (InvalidOperation, ValueError):
            raise UserError(f"{where}: field 'unix time': {raw_t.strip()!r} is not a number") from None
        if times and t <= times[-1]:
            raise UserError(f"{where}: field 'unix time': {raw_t.strip()} is not after the line before")
        body = raw_pose.strip()
        try:
            if not (body.startswith("[") and body.endswith("]")):
                raise ValueError
            pose = [float(x) for x in body[1:-1].split(",")]
            if len(pose) != 6 or not all(math.isfinite(x) for x in pose):
                raise ValueError
        except ValueError:
            raise UserError(f"{where}: field 'pose': expected [x, y, z, roll, pitch, yaw] (6 numbers), "
                            f"got {body[:60]!r}") from None
        ids.append(a)
        times.append(t)
        poses.append(pose)
    if not ids:
        raise UserError(f"{path}: no control steps")
    return np.array(ids, np.int64), np.array(times, np.int64), np.array(poses, np.float64)


def read_index(path: Path) -> list[tuple[int, int]]:
    """A frame index file: (frame number, time ns) per line; lines holding an "s" (`start`) skipped, as the code
    skips them."""
    out = []
    for n, line in _lines(path):
        if "s" in line:
            continue
        i, sep, t = line.partition(",")
        if not sep or not _whole(i):
            raise UserError(f"{path}:{n}: field 'frame': expected {{frame}},{{unix time}}, got {line.strip()[:60]!r}")
        try:
            out.append((int(i), _ns(t)))
        except (InvalidOperation, ValueError):
            raise UserError(f"{path}:{n}: field 'unix time': {t.strip()!r} is not a number") from None
    return out


def read_audio_times(path: Path) -> tuple[int, int]:
    lines = list(_lines(path))
    if len(lines) != 2:
        raise UserError(f"{path}: expected two lines, the audio's start and end unix times; found {len(lines)}")
    out = []
    for n, line in lines:
        try:
            out.append(_ns(line))
        except (InvalidOperation, ValueError):
            raise UserError(f"{path}:{n}: field '{'start' if not out else 'end'} time': {line.strip()[:40]!r} is "
                            "not a number") from None
    if out[1] < out[0]:
        raise UserError(f"{path}:2: field 'end time': before the start time")
    return out[0], out[1]


# ---------------------------------------------------------------- one take

@dataclass
class Audio:
    stream: str
    wav: Path
    start_ns: int
    end_ns: int
    rate: int
    samples: int


@dataclass
class Take:
    path: Path
    label: str                     # "pour/120-40-1"
    episode_id: str
    parameters: dict
    take: str | None
    ids: np.ndarray                # the code's action ids
    t_ns: np.ndarray
    pose: np.ndarray               # (n, 6) as 00record.txt has it
    index: dict[str, list]         # frame stream -> [(frame number, t ns)] as listed; absent: no index file
    audio: Audio | None
    gaps: dict[str, str] = field(default_factory=dict)   # stream -> what the take lacks of it, for the summary
    missing: dict = field(default_factory=dict)       # the same, for the episode's metadata


def natural(name: str):
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def find_takes(src: Path) -> list[Path]:
    if not src.is_dir():
        raise UserError(f"{src}: no such folder")
    if (src / RECORD).is_file():
        return [src]
    takes = sorted((p for p in src.iterdir() if p.is_dir() and (p / RECORD).is_file()), key=lambda p: natural(p.name))
    if not takes:
        raise UserError(f"{src}: not a take folder of the MS-Bot code (no {RECORD}) and holds none; give the "
                        "code's data/pour or data/peg folder, or one take's folder")
    return takes


def _task_of(take: Path, candidates: list[tuple[TaskSpec, CodeSource]]):
    """The spec whose data folder is the nearest in the take's path, else the one whose marker files it holds."""
    for part in take.resolve().parts[::-1]:
        for spec, src in candidates:
            if part == src.data_folder:
                return spec, src
    held = [(spec, src) for spec, src in candidates if any((take / name).exists() for name in src.detect)]
    return held[0] if len(held) == 1 else None


def choose_task(takes: list[Path], where: Path, task: str | None) -> tuple[TaskSpec, CodeSource]:
    if task:
        spec = load_task(task)
        return spec, code_source(spec)
    candidates = []
    for name in available_tasks():
        spec = load_task(name)
        if SOURCE in spec.sources:
            candidates.append((spec, code_source(spec)))
    found = {take: _task_of(take, candidates) for take in takes}
    unknown = [t for t, f in found.items() if f is None]
    if unknown:
        marks = "; ".join(f"{spec.name}: a {s.data_folder}/ folder in its path" +
                          (f", or {' or '.join(s.detect)} in it" if s.detect else "") for spec, s in candidates)
        raise UserError(f"{unknown[0]}: cannot tell its task ({marks}); give --task")
    names = sorted({f[0].name for f in found.values()})
    if len(names) > 1:
        raise UserError(f"{where}: holds takes of {' and '.join(names)}; import one task at a time")
    return next(iter(found.values()))


def read_take(path: Path, spec: TaskSpec, source: CodeSource) -> Take:
    """A take's text files (every line checked) and its audio file's header; the frame files are looked at by
    `count_frames` just before the take is written."""
    name = path.name
    parts = name.split("-")
    if len(parts) != len(source.folder):
        raise UserError(f"{path}: folder name {name!r} does not split at '-' into {'-'.join(source.folder)} "
                        f"(the spec's sources.{SOURCE}.folder)")
    named = dict(zip(source.folder, parts))
    try:
        params = spec.resolve_params({k: v for k, v in named.items() if k != "take"})
    except SpecError as e:
        raise UserError(f"{path}: folder name {name!r}: {e}") from None
    ids, t_ns, pose = read_record(path / RECORD, source)
    index, cache = {}, {}
    gaps, missing = {}, {}
    for fs in source.frames:
        f = path / fs.times
        if f.is_file():
            index[fs.name] = cache[fs.times] = cache.get(fs.times) or read_index(f)
        else:
            gaps[fs.name] = f"{fs.times} missing (no {fs.name})"
            missing[fs.name] = {"index": fs.times, "index_missing": True}
    audio = None
    if source.audio is not None:
        a = source.audio
        wav, times = path / a.file, path / a.times
        if not wav.is_file() or not times.is_file():
            lacking = [x for x in (wav, times) if not x.is_file()]
            gaps[a.name] = f"{' and '.join(x.name for x in lacking)} missing" + \
                ("" if not wav.is_file() else f" ({a.file} not placed)")
            missing[a.name] = {"missing": [x.name for x in lacking]}
        else:
            start, end = read_audio_times(times)
            rate, samples = _wav_header(wav)
            audio = Audio(a.name, wav, start, end, rate, samples)
            heard, span = samples / rate, (end - start) / 1e9
            if abs(heard - span) > AUDIO_SLACK_S:
                gaps[a.name] = f"{a.file} holds {heard:.2f} s, {a.times} spans {span:.2f} s"
                missing[a.name] = {"wav_s": round(heard, 3), "span_s": round(span, 3)}
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", name)
    return Take(path, f"{path.parent.name}/{name}", f"msbot-{source.data_folder}-{safe}", params,
                named.get("take"), ids, t_ns, pose, index, audio, gaps, missing)


def _wav_header(path: Path) -> tuple[int, int]:
    try:
        with wave.open(str(path), "rb") as w:
            channels, width, rate, n = w.getnchannels(), w.getsampwidth(), w.getframerate(), w.getnframes()
    except (wave.Error, EOFError, OSError) as e:
        raise UserError(f"{path}: not a readable WAV file ({e})") from None
    if rate <= 0:
        raise UserError(f"{path}: sample rate {rate}")
    if channels != 1 or width != 2:
        raise UserError(f"{path}: {channels} channels of {8 * width} bits; the MS-Bot code records mono 16-bit")
    return rate, n


def count_frames(take: Take, source: CodeSource) -> dict[str, list[tuple[int, Path]]]:
    """Per frame stream, the listed frames whose file is there and looks like its format: [(t ns, file)]. What
    is listed but absent or unreadable goes into the take's gaps."""
    out = {}
    for fs in source.frames:
        listed = take.index.get(fs.name)
        if listed is None:
            continue
        pattern = Path(fs.files)
        folder = take.path / pattern.parent
        try:
            names = set(os.listdir(folder))
        except OSError:
            names = set()
        have, bad = [], 0
        for i, t in listed:
            name = pattern.name.format(i=i)
            if name not in names:
                continue
            f = folder / name
            try:
                with open(f, "rb") as fh:
                    ok = fh.read(len(SIGNATURES[fs.fmt])) == SIGNATURES[fs.fmt]
            except OSError:
                ok = False
            if ok:
                have.append((t, f))
            else:
                bad += 1
        absent = len(listed) - len(have) - bad
        if absent or bad:
            lost = [f"{absent} missing"] * bool(absent) + [f"{bad} unreadable"] * bool(bad)
            take.gaps[fs.name] = f"{fs.name} {len(have)} of {len(listed)} frames ({', '.join(lost)})"
            take.missing[fs.name] = {"listed": len(listed), "found": len(have), "missing": absent, "unreadable": bad}
        out[fs.name] = have
    return out


# ---------------------------------------------------------------- pose and actions

def _rotations(pose: np.ndarray):
    from scipy.spatial.transform import Rotation
    return Rotation.from_euler("xyz", pose[:, 3:6], degrees=True)   # extrinsic X-Y-Z: the xArm's roll-pitch-yaw


def phi_deg(pose: np.ndarray, angle: str) -> np.ndarray:
    """The turn about the base axis of `angle` since the first pose, summed step by step (no fold-over)."""
    r = _rotations(pose)
    turns = (r[1:] * r[:-1].inv()).as_rotvec(degrees=True)[:, ANGLES.index(angle)] if len(pose) > 1 else []
    return np.concatenate([[0.0], np.cumsum(turns)])


def check_moves(pose: np.ndarray, steps: np.ndarray, angle: str) -> np.ndarray:
    """The steps (but the last) whose pose change to the next step differs from their action's move
    (steps: (n, 4) dx_mm, dy_mm, dz_mm, dphi_deg)."""
    if len(pose) < 2:
        return np.zeros(0, np.int64)
    r = _rotations(pose)
    turn = (r[1:] * r[:-1].inv()).as_rotvec(degrees=True)
    want = np.zeros_like(turn)
    want[:, ANGLES.index(angle)] = steps[:-1, 3]
    moved = np.diff(pose[:, :3], axis=0)
    bad = (np.abs(moved - steps[:-1, :3]) > MOVE_TOLERANCE[0]).any(1) | (np.abs(turn - want) > MOVE_TOLERANCE[1]).any(1)
    return np.flatnonzero(bad)


# ---------------------------------------------------------------- the import

def _rate(times: list[int]) -> float | None:
    return round((len(times) - 1) / ((times[-1] - times[0]) / 1e9), 3) if len(times) > 1 and times[-1] > times[0] \
        else None


def import_msbot_code(src: str | Path, dataset: str | Path,
                      cfg: MsbotCodeImportConfig = MsbotCodeImportConfig()) -> ImportReport:
    src = Path(src)
    takes = find_takes(src)
    spec, source = choose_task(takes, src, cfg.task)
    streams = {fs.name: fs for fs in source.frames}
    encodings = {}
    for name, text in (cfg.encode or {}).items():
        if name not in streams:
            raise UserError(f"--encode {name}=...: no such picture stream in the takes "
                            f"(streams: {', '.join(streams)})")
        encodings[name] = parse_encoding(text, "image", f"--encode {name}")
    parsed = [read_take(t, spec, source) for t in takes]   # every take's text checked before anything is written
    with ImportRun(dataset, spec, str(src), len(parsed), cfg.operator, "xarm6 (MS-Bot code)") as run:
        given = {fs.name for fs in source.frames} | ({source.audio.name} if source.audio else set())
        for m in spec.modalities:
            if m not in given:
                run.report.notes.append(f"{spec.name}'s {m} is not among the code's streams (sources.{SOURCE}."
                                        f"streams): the episodes have no /{m}")
        for fs in source.frames:
            if fs.name not in spec.modalities and fs.description:
                run.report.notes.append(f"/{fs.name} (not a modality of {spec.name}): {fs.description}")
        for take in parsed:
            if run.done(take.episode_id, take.path):
                continue
            _write_take(run, spec, source, take, encodings)
    return run.report


def _write_take(run: ImportRun, spec: TaskSpec, source: CodeSource, take: Take, encodings: dict):
    frames = count_frames(take, source)
    pcm = _read_wav(take.audio) if take.audio is not None else None
    if pcm is not None and len(pcm) < take.audio.samples:
        take.gaps[take.audio.stream] = f"{take.audio.wav.name} ends after {len(pcm)} of its {take.audio.samples} " \
                                       "samples"
        take.missing.setdefault(take.audio.stream, {})["samples_read"] = len(pcm)
    actions = [spec.action(source.actions[int(a)]) for a in take.ids]
    steps = np.array([a.step for a in actions], np.float64)
    phi = phi_deg(take.pose, source.phi)
    off = check_moves(take.pose, steps, source.phi)
    held = [int(a) for a in take.ids if int(a) in source.not_executed]
    order = [s.name for s in source.frames] + ([source.audio.name] if source.audio else [])
    notes = [take.gaps[s] for s in order if s in take.gaps]
    if held:
        notes.append(f"{len(held)} steps of action id {', '.join(map(str, sorted(set(held))))} (not executed by "
                     f"the code) kept as {spec.hold.name}")
    if len(off):
        notes.append(f"{len(off)} of {len(steps) - 1} steps moved the arm otherwise than their action (first: "
                     f"step {int(off[0])})")
    if notes:
        run.report.notes.append(f"{take.label}: {', '.join(notes)}")

    by_name = {fs.name: fs for fs in source.frames}
    sensors = {ARM_POSE: {"kind": "vector", "rate_hz": spec.control_hz, "from": RECORD}}
    for fs in source.frames:
        listed = [t for _, t in take.index.get(fs.name, [])]
        rate = _rate(listed)
        sensors[fs.name] = {"kind": "image", "from": fs.times, "format": fs.fmt, "frames_listed": len(listed),
                            **({"rate_hz": rate} if rate else {}),
                            **({"description": fs.description} if fs.description else {})}
    if source.audio is not None:
        sensors[source.audio.name] = {"kind": "audio", "rate_hz": take.audio.rate if take.audio else 44100,
                                      "chunks_per_s": 1 / AUDIO_CHUNK_S, "from": source.audio.times}
    heard = take.audio.stream if pcm is not None and len(pcm) else None
    lacking = [m for m in spec.modalities if not frames.get(m) and m != heard]
    if lacking:
        run.report.lacking[take.episode_id] = lacking

    # every message in time order (a step's own messages first, then the frames and audio of the same instant)
    events = [(int(t), 0, "step", k) for k, t in enumerate(take.t_ns)]
    for name, have in frames.items():
        events += [(t, 1, name, f) for t, f in have]
    chunk = 0
    if heard:
        a = take.audio
        chunk = max(1, int(round(a.rate * AUDIO_CHUNK_S)))
        events += [(a.start_ns + round(k * 1e9 / a.rate), 2, a.stream, k) for k in range(0, len(pcm), chunk)]
    events.sort(key=lambda e: (e[0], e[1]))
    meta = {"source": "msbot-code", "imported_from": str(take.path), "take": take.take,
            "code_actions": {str(k): v for k, v in sorted(source.actions.items())},
            "phi": f"the turn about the base {'xyz'[ANGLES.index(source.phi)]} axis ({source.phi}) since the "
                   "first step",
            "missing": take.missing, "lacking_streams": lacking,
            "move_check": {"steps": max(len(steps) - 1, 0), "disagree": int(len(off)),
                           "first": [int(x) for x in off[:10]]},
            **({"not_executed_steps": len(held)} if held else {})}
    if take.audio is not None:
        a = take.audio
        meta["audio"] = {"file": a.wav.name, "start_ns": a.start_ns, "end_ns": a.end_ns, "rate": a.rate,
                         "samples": a.samples}
    with run.episode(take.episode_id, take.parameters, sensors, expected=len(events), **meta) as w:
        w.channel(ARM_POSE, "vector", {"msbot.names": ARM_NAMES, "msbot.units": ARM_UNITS})
        encoders: dict[str, StreamEncoder] = {}
        passing: dict[str, PassThrough] = {}
        for name, have in frames.items():
            if not have:
                continue
            if name in encodings:
                encoders[name] = StreamEncoder(encodings[name], sensors[name].get("rate_hz") or 30.0)
                w.declare(name, encoders[name])
            else:
                passing[name] = PassThrough(by_name[name].fmt, _size(have[0][1]))
                w.declare(name, passing[name])
        for t, _, what, ref in events:
            if what == "step":
                k, a = ref, actions[ref]
                x, y, z = take.pose[k, :3] / 1000
                w.write("pose", t, encode_pose([x, y, z, math.radians(phi[k])], t))
                w.write_vector(ARM_POSE, t, take.pose[k])
                w.write_json("action", t, {"step": k, "action": a.id, "name": a.name, "key": a.key,
                                           "move": a.move(), "source_action": int(take.ids[k])})
            elif what in passing:
                w.write(what, t, passing[what].message(_read(ref), t, what), t, "image")
            elif what in encoders:
                w.write(what, t, encoders[what].encode(_decode(ref), t, what), t, "image")
            else:
                w.write(what, t, encode_audio(pcm[ref:ref + chunk], t, take.audio.rate), t, "audio")
            run.tick()


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None


def _decode(path: Path) -> np.ndarray:
    import cv2
    img = cv2.imdecode(np.frombuffer(_read(path), np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise UserError(f"{path}: not a decodable picture")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _size(path: Path) -> tuple[int, int]:
    h, w = _decode(path).shape[:2]
    return w, h


def _read_wav(a: Audio) -> np.ndarray:
    try:
        with wave.open(str(a.wav), "rb") as w:
            return np.frombuffer(w.readframes(a.samples), "<i2")
    except (wave.Error, EOFError, OSError) as e:
        raise UserError(f"{a.wav}: not a readable WAV file ({e})") from None
