"""`msbot import rosbag`: ROS 1 and ROS 2 bags as msbot episodes, through a map (collector.interchange.rosbag_map)
that says which topic becomes which stream; without one, the starting map written from the bag's own topics.

One bag is one episode unless the map splits it: each message on `split_topic` starts an episode, or a gap of more
than `gap_s` seconds between steps does (the episode then runs from gap_s / 2 before its first step to gap_s / 2
after its last). Episodes are cut on the bag's receive times, the one clock every message has; inside an episode
each message is placed at its header stamp where it has one and the map does not ask for receive times (the
episode's `sensors` record says which each stream used). A control step is one message of the steps topic (or a
point of its `rate_hz` grid) whose values are the step's action vector, or with `action = "next"` the values at the
next step (the last step keeps its own): the position the robot went to, for a bag that recorded no commands. An
audio chunk starts at its header stamp (AudioDataStamped), else its length before it was received (AudioData). A
frame pair of /tf is a pose at each /tf message that moves a transform between the two (a pair that static
transforms alone join: one pose, at the first step); before every transform of the chain has come within the
episode there is none.

Raw images are stored as the episode format stores recordings (h264 for colour, 5 mm steps for depth; the map may
choose another encoding, or "png" to keep colour lossless); JPEG and PNG frames are kept as they are. Episode ids
come from the bag's file name (plus the split index), so running the same command again skips what is done and
redoes what a killed run left (collector.interchange.importing). Everything is checked before the first episode is
written: a mistake in the map, a topic the bag lacks, a type or an image encoding msbot does not convert is one line.
"""
from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import UserError
from ..format.codecs import PassThrough, StreamEncoder, parse_encoding
from ..format.episode import encode_audio, encode_pose_full
from ..format.spec import TaskSpec, load_task, parse_task
from .importing import ImportReport, ImportRun
from .rosbag_map import Mapping, check_spec, load_map, parse_map, resolve, starting_map, starting_spec
from .rosbag_msgs import (Bag, audio_bytes, compressed_depth_mm, compressed_format, frame_id, header_stamp,
                          image_array, pose_of)


@dataclass(frozen=True)
class RosbagImportConfig:
    map: str | None = None         # the map file; None: each bag's starting map
    task: str | None = None        # spec name or file; None: the starting spec of the first bag's map
    operator: str = "rosbag-import"
    robot: str = "ros"


@dataclass
class Step:
    receive_ns: int
    t_ns: int
    values: np.ndarray


@dataclass
class Planned:
    """One episode to write: its id, its receive-time window in the bag and its control steps."""
    episode_id: str
    start_ns: int
    stop_ns: int
    steps: list[Step]
    expected: int


@dataclass
class BagPlan:
    mapping: Mapping
    episodes: list[Planned]
    control_hz: float
    notes: list[str] = field(default_factory=list)


def _time(src_time: str, msg, receive_ns: int) -> int:
    return (header_stamp(msg) or receive_ns) if src_time == "header" else receive_ns


def _mapping(bag: Bag, map_path: str | None) -> Mapping:
    if map_path is not None:
        return resolve(load_map(map_path), bag)
    text = starting_map(bag)
    if "steps" not in tomllib.loads(text):
        raise UserError(f"{bag.given}: no topic gives control steps (no JointState or command topic); write a map "
                        f"(msbot import rosbag {bag.given} --print-map > map.toml), name one in [steps] and pass "
                        "--map")
    return resolve(parse_map(text, f"{bag.given} (its starting map)"), bag)


def plan(bag: Bag, map_path: str | None) -> BagPlan:
    """The episodes of one bag: the map resolved, the steps read, the bag cut into episodes."""
    m = _mapping(bag, map_path)
    s, notes = m.steps, list(m.notes)
    rows, unusable = [], 0
    for _, rt, msg in bag.messages([s.topic]):
        v = s.vector.values(msg)
        if v is None:
            unusable += 1
            continue
        rows.append(Step(rt, _time(s.time, msg, rt), v))
    if unusable:
        notes.append(f"{bag.given}: {unusable} messages of {s.topic} lack some of the steps' elements; skipped")
    if not rows:
        raise UserError(f"{bag.given}: {s.topic} (the steps topic) has no usable message")
    windows = _windows(m, rows, notes)
    received = np.sort(np.concatenate([np.zeros(0, np.int64), *bag.receive_times(m.topics).values()]))
    episodes = []
    for w0, w1 in windows:
        steps = [r for r in rows if w0 <= r.receive_ns < w1]
        if not steps:
            notes.append(f"{bag.given}: {(w1 - w0) / 1e9:.1f} s from {(w0 - bag.start_ns) / 1e9:.1f} s hold no "
                         "step; not imported")
            continue
        messages = int(np.searchsorted(received, w1) - np.searchsorted(received, w0))
        episodes.append(Planned("", w0, w1, _actions(steps, s.rate_hz, s.action), messages + len(steps)))
    for k, e in enumerate(episodes):
        e.episode_id = bag.name if len(windows) == 1 else f"{bag.name}-{k:03d}"
    if s.rate_hz:
        hz = s.rate_hz
    else:
        t = np.array([r.t_ns for r in rows], np.int64)
        d = np.diff(np.sort(t))
        d = d[d > 0]
        hz = float(f"{1e9 / np.median(d):.3g}") if len(d) else 1.0
    return BagPlan(m, episodes, hz, notes)


def _windows(m: Mapping, rows: list[Step], notes: list[str]) -> list[tuple[int, int]]:
    bag, bmap = m.bag, m.map
    end = bag.end_ns + 1
    if bmap.split_topic is not None:
        if bmap.split_topic not in bag.topics:
            raise UserError(f"{bmap.path}: field 'episodes.split_topic': no topic {bmap.split_topic!r} in "
                            f"{bag.given} (topics: {', '.join(bag.topics)})")
        starts = bag.receive_times([bmap.split_topic])[bmap.split_topic].tolist()
        if not starts:
            raise UserError(f"{bmap.path}: field 'episodes.split_topic': {bmap.split_topic} has no messages in "
                            f"{bag.given}")
        before = sum(r.receive_ns < starts[0] for r in rows)
        if before:
            notes.append(f"{bag.given}: {before} steps before the first {bmap.split_topic} message are not imported")
        return [(a, b) for a, b in zip(starts, starts[1:] + [end]) if b > a]
    if bmap.gap_s is not None:
        gap = int(bmap.gap_s * 1e9)
        t = [r.receive_ns for r in rows]
        runs, first = [], t[0]
        for a, b in zip(t, t[1:]):
            if b - a > gap:
                runs.append((first, a))
                first = b
        runs.append((first, t[-1]))
        return [(a - gap // 2, b + gap // 2 + 1) for a, b in runs]
    return [(bag.start_ns, end)]


def _actions(steps: list[Step], rate_hz: float | None, action: str) -> list[Step]:
    """The episode's control steps: one per message, or a grid at rate_hz with the latest values at each point;
    with action "next", each step's values become those of the step after it (the last keeps its own)."""
    if rate_hz:
        steps = sorted(steps, key=lambda s: s.t_ns)
        t = np.array([s.t_ns for s in steps], np.int64)
        period = 1e9 / rate_hz
        grid = t[0] + np.rint(np.arange(int((t[-1] - t[0]) // period) + 1) * period).astype(np.int64)
        at = np.searchsorted(t, grid, side="right") - 1
        recv = np.maximum.accumulate([steps[i].receive_ns for i in at])
        steps = [Step(int(r), int(g), steps[i].values) for g, i, r in zip(grid, at, recv)]
    if action == "next":
        steps = [Step(s.receive_ns, s.t_ns, nxt.values) for s, nxt in zip(steps, steps[1:] + steps[-1:])]
    return steps


# ---------------------------------------------------------------- writing one episode

class _StreamWriter:
    """Writes one stream's messages into an episode: converts, encodes, places each at its time."""

    def __init__(self, src, writer, spec: TaskSpec, where: str):
        self.src, self.writer, self.where = src, writer, where
        self.encoder = None
        self.skipped = 0
        self.tree = None
        if src.kind == "vector":
            declared = spec.state if src.name == "state" else \
                (spec.sensors[src.name].vector if src.name in spec.sensors else None)
            names, units = (declared.names, declared.units) if declared is not None else \
                (src.vector.names, src.vector.units)
            writer.channel(src.name, "vector", {"msbot.names": list(names), "msbot.units": list(units)})
        if src.tf is not None:
            self.tree = copy.deepcopy(src.statics)

    def _encoder(self, first_frame):
        if self.encoder is None:
            src = self.src
            if src.compressed in ("jpeg", "png"):
                self.encoder = PassThrough(src.compressed, src.size)
            elif src.encoding == "png":
                h, w = first_frame.shape[:2]
                self.encoder = PassThrough("png", (w, h))
            else:
                self.encoder = StreamEncoder(parse_encoding(src.encoding, src.kind), src.rate_hz or 30.0)
            self.writer.declare(src.name, self.encoder)
        return self.encoder

    def write(self, topic: str, receive_ns: int, msg):
        src, w = self.src, self.writer
        at = f"{self.where}: {topic} at {receive_ns} ns"
        if src.tf is not None:
            return self._tf(topic, receive_ns, msg)
        t = _time(src.time, msg, receive_ns)
        stamp = header_stamp(msg) or receive_ns
        frame = frame_id(msg, src.name)
        if src.kind in ("image", "depth"):
            if src.compressed in ("jpeg", "png"):
                data = bytes(msg.data)
                if compressed_format(data[:16], "") != src.compressed:
                    raise UserError(f"{at}: a frame that is not {src.compressed} in a {src.compressed} stream")
                payload = self._encoder(None).message(data, stamp, frame)
            else:
                if src.compressed == "depth":
                    kind, value = "depth", compressed_depth_mm(msg.data, str(msg.format), at)
                else:
                    kind, value = image_array(msg, at)
                if kind != src.kind:
                    raise UserError(f"{at}: a {kind} frame in the {src.kind} stream {src.name!r} "
                                    f"(encoding {msg.encoding!r})")
                enc = self._encoder(value)
                if isinstance(enc, PassThrough):
                    ok, png = cv2.imencode(".png", cv2.cvtColor(value, cv2.COLOR_RGB2BGR))
                    payload = enc.message(png.tobytes(), stamp, frame)
                else:
                    try:
                        payload = enc.encode(value, stamp, frame)
                    except UserError as e:
                        raise UserError(f"{at}: {e}") from None
            w.write(src.name, t, payload, stamp, src.kind)
        elif src.kind == "audio":
            pcm = src.audio.pcm(audio_bytes(msg))
            if src.time == "receive":   # the samples arrived once captured: they began their length earlier
                t = stamp = receive_ns - round(len(pcm) * 1e9 / src.audio.sample_rate)
            w.write(src.name, t, encode_audio(pcm, stamp, src.audio.sample_rate), stamp, "audio")
        elif src.kind == "vector":
            values = src.vector.values(msg)
            if values is None:
                self.skipped += 1
                return
            w.write_vector(src.name, t, values, stamp)
        else:   # a PoseStamped
            pos, quat = pose_of(msg)
            w.write(src.name, t, encode_pose_full(pos, quat, stamp, frame), stamp, "pose")

    def start(self, t_ns: int):
        """A frame pair that static transforms alone join has one pose, written at the episode's first step."""
        if self.tree is not None and self.tree.lookup(*self.src.tf) is not None:
            self._pose(t_ns, t_ns, self.tree.lookup(*self.src.tf))

    def _pose(self, t: int, stamp: int, got):
        if self.src.kind == "pose":
            self.writer.write(self.src.name, t, encode_pose_full(*got, stamp, self.src.tf[0]), stamp, "pose")
        else:
            self.writer.write_vector(self.src.name, t, got[0] + got[1], stamp)

    def _tf(self, topic: str, receive_ns: int, msg):
        self.tree.update(msg)
        parent, child = self.src.tf
        used = self.tree.between(parent, child)
        touched = [tr for tr in msg.transforms if self.tree.frame(tr.child_frame_id) in used]
        if not touched or topic == "/tf_static":
            return
        got = self.tree.lookup(parent, child)
        if got is None:
            return
        stamps = [header_stamp(tr) for tr in touched]
        stamp = max((s for s in stamps if s), default=receive_ns)
        self._pose(stamp if self.src.time == "header" else receive_ns, stamp, got)


def _write(run: ImportRun, bp: BagPlan, e: Planned, spec: TaskSpec):
    m = bp.mapping
    bag = m.bag
    sensors = {s.name: s.record() for s in m.streams.values()}
    sensors["action"] = {"topic": m.steps.topic, "type": bag.topics[m.steps.topic].msgtype, "time": m.steps.time,
                         "action": m.steps.action, **({"rate_hz": m.steps.rate_hz} if m.steps.rate_hz else {})}
    meta = {"imported_from": str(bag.path), "rosbag_window_ns": [e.start_ns, e.stop_ns]}
    with run.episode(e.episode_id, spec.resolve_params({}), sensors, expected=e.expected, **meta) as writer:
        writer.name_vectors(spec)
        streams = [_StreamWriter(s, writer, spec, str(bag.given)) for s in m.streams.values()]
        for sw in streams:
            sw.start(e.steps[0].t_ns)
        by_topic: dict[str, list[_StreamWriter]] = {}
        for sw in streams:
            for t in sw.src.topics:
                by_topic.setdefault(t, []).append(sw)
        steps = iter(enumerate(e.steps))
        pending = next(steps, None)
        n = 0
        for topic, rt, msg in bag.messages(m.topics, e.start_ns, e.stop_ns):
            while pending is not None and pending[1].receive_ns <= rt:
                _write_step(writer, *pending)
                pending = next(steps, None)
            for sw in by_topic[topic]:
                sw.write(topic, rt, msg)
            n += 1
            if n % 64 == 0:
                run.tick(64)
        while pending is not None:
            _write_step(writer, *pending)
            pending = next(steps, None)
        run.tick(n % 64 + len(e.steps))
    skipped = {sw.src.name: sw.skipped for sw in streams if sw.skipped}
    for name, k in skipped.items():
        bp.notes.append(f"{e.episode_id}: {k} messages of {m.streams[name].topic} lack some of /{name}'s "
                        "elements; skipped")


def _write_step(writer, i: int, s: Step):
    writer.write_json("action", s.t_ns, {"step": i, "values": [float(v) for v in s.values]}, s.t_ns)


# ---------------------------------------------------------------- the command

def print_map(path) -> str:
    with Bag(path) as bag:
        return starting_map(bag)


def print_spec(path, map_path: str | None = None) -> str:
    with Bag(path) as bag:
        bp = plan(bag, map_path)
        return starting_spec(bp.mapping, bp.control_hz)


def import_rosbag(paths, dataset, cfg: RosbagImportConfig = RosbagImportConfig()) -> ImportReport:
    """Import bags into a dataset (created if missing); returns what was done."""
    if not paths:
        raise UserError("no bag given")
    bags, plans = [], []
    try:
        for p in paths:   # each planned, then let go until its episodes are written
            bags.append(Bag(p))
            plans.append(plan(bags[-1], cfg.map))
            bags[-1].close()
        ids: dict[str, Path] = {}
        for bp in plans:
            for e in bp.episodes:
                if e.episode_id in ids:
                    raise UserError(f"{bp.mapping.bag.given}: its episode id {e.episode_id!r} is that of "
                                    f"{ids[e.episode_id]} too (episodes are named after their bag's file name); "
                                    "rename one of them")
                ids[e.episode_id] = bp.mapping.bag.given
        first = plans[0].mapping
        if cfg.task:
            spec = load_task(cfg.task)
        else:
            spec = parse_task(starting_spec(first, plans[0].control_hz), f"<starting spec of {first.bag.given}>")
        for bp in plans:
            check_spec(spec, bp.mapping)
        source = ", ".join(str(b.given) for b in bags)
        with ImportRun(dataset, spec, source, sum(len(bp.episodes) for bp in plans), cfg.operator,
                       cfg.robot) as run:
            for bp in plans:
                for e in bp.episodes:
                    if not run.done(e.episode_id, bp.mapping.bag.path):
                        _write(run, bp, e, spec)
                bp.mapping.bag.close()
            for bp in plans:
                run.report.notes += bp.notes
        return run.report
    finally:
        for b in bags:
            b.close()
