"""The map of `msbot import rosbag`: which topic of a bag becomes which stream of the episodes, which topic gives
the control steps, and how one bag becomes several episodes. A TOML file:

    time = "header"                  # default for every stream: the header stamp where the message has one (else
                                     # the bag's receive time); "receive": always the receive time
    [steps]                          # the control steps (required)
    topic = "/joint_command"         # each message is one step; its values are the step's action
    field = "position"               # JointState only: position | velocity | effort
    names = ["joint_1", "joint_2"]   # optional: which elements, in this order (default: the first message's)
    units = "rad"                    # optional: one unit, or one per element (default: by the type)
    mode = "position"                # what the values command: position | delta | velocity | effort
    action = "value"                 # "next": the values at the next step (a topic of measured states)
    rate_hz = 10.0                   # optional: steps on this grid instead, each with the topic's latest values
    time = "receive"                 # optional, as the top-level `time`

    [episodes]                       # optional: one bag is one episode unless one of these splits it
    split_topic = "/episode_start"   # each message on this topic starts a new episode
    gap_s = 2.0                      # or: no step for more than gap_s seconds starts a new episode

    [streams.NAME]                   # one table per stream; NAME is the stream's name in the episodes
    topic = "/camera/color/image_raw"
    encoding = "png"                 # images: how raw frames are stored (default: the episode format's, h264;
                                     # "png" keeps them lossless); depth: "delta:step_mm=1" is exact
    [streams.pose]
    tf = ["base_link", "tool0"]      # a frame pair of /tf and /tf_static (parent, child) instead of a topic
    [streams.audio]
    topic = "/audio/audio"
    info = "/audio/audio_info"       # AudioInfo topic; or sample_rate, channels, sample_format

A stream's kind follows from its topic's type (an Image's encoding tells colour from depth); the names `state` (a
vector: the robot's proprioception) and `pose` (a pose) are the episode format's own. `parse_map` checks the file
alone, `resolve` checks it against a bag; each mistake is one line naming the file and the field.
`starting_map` writes a map from a bag's topics and types, with every topic it recognises mapped and the rest
listed as comments; `starting_spec` writes the task spec that goes with a resolved map.
"""
from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field

from ..errors import UserError
from ..format.codecs import DEFAULT_OF_KIND, DEFAULTS, parse_encoding
from ..format.spec import CLASSIC_KINDS, STREAM_NAME, UNITS, VECTOR_MODES, Sensor, Vector, _toml, spec_text
from .rosbag_msgs import (AUDIO, AUDIO_FORMATS, AUDIO_INFO, AUDIO_STAMPED, COMMAND_WORDS, COMPRESSED,
                          DEPTH_ENCODINGS, IMAGE, IMAGE_ENCODINGS, JOINT_FIELDS, JOINTS, POSE_STAMPED, TF, TF_TOPICS,
                          VECTOR_TYPES, AudioFormat, Bag, TfTree, VectorSource, audio_format_of_info,
                          compressed_format, header_stamp, image_size)

TIMES = ("header", "receive")
CLOCKS_APART_NS = 10 * 10**9   # header stamps this far from the receive times are on another clock (sim time)
ACTIONS = ("value", "next")
NOT_STREAMS = ("action", "truth", "stage", "log")          # streams an import never fills from a topic
IMAGE_TYPES = (IMAGE, COMPRESSED)
AUDIO_TYPES = (AUDIO, AUDIO_STAMPED)
CONVERTED = tuple(t.split("/")[-1] for t in IMAGE_TYPES + AUDIO_TYPES + VECTOR_TYPES)
STAGES = ("stage_1", "stage_2", "stage_3")
STREAM_KEYS = ("topic", "tf", "field", "names", "units", "encoding", "time", "info", "sample_rate", "channels",
               "sample_format")
STEPS_KEYS = ("topic", "field", "names", "units", "mode", "action", "rate_hz", "time")


@dataclass(frozen=True)
class StreamRule:
    name: str
    topic: str | None = None
    tf: tuple[str, str] | None = None
    field: str | None = None
    names: tuple[str, ...] | None = None
    units: tuple[str, ...] | None = None
    encoding: str | None = None
    time: str | None = None
    info: str | None = None
    sample_rate: int | None = None
    channels: int | None = None
    sample_format: str | None = None


@dataclass(frozen=True)
class StepsRule:
    topic: str
    field: str | None = None
    names: tuple[str, ...] | None = None
    units: tuple[str, ...] | None = None
    mode: str | None = None
    action: str = "value"
    rate_hz: float | None = None
    time: str | None = None


@dataclass(frozen=True)
class BagMap:
    path: str
    steps: StepsRule
    streams: dict[str, StreamRule]
    time: str = "header"
    split_topic: str | None = None
    gap_s: float | None = None


class _MapParser:
    """Checks a map document, failing with one line that names the file and the field."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, fld: str, msg: str):
        raise UserError(f"{self.path}: field '{fld}': {msg}")

    def keys(self, table: dict, where: str, known):
        for key in table:
            if key not in known:
                self.fail(f"{where}.{key}" if where else key, f"unknown field (known: {', '.join(sorted(known))})")

    def get(self, t: dict, key: str, kind, where: str, default=None):
        fld = f"{where}.{key}" if where else key
        if key not in t:
            return default
        v = t[key]
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, kind) or (kind is not bool and isinstance(v, bool)):
            self.fail(fld, f"must be {kind.__name__}, got {type(v).__name__}")
        return v

    def topic(self, t: dict, key: str, where: str) -> str | None:
        v = self.get(t, key, str, where)
        if v is not None and not v.strip():
            self.fail(f"{where}.{key}", "must name a topic")
        return v

    def choice(self, t: dict, key: str, where: str, allowed, default=None):
        v = self.get(t, key, str, where, default)
        if v is not None and v not in allowed:
            self.fail(f"{where}.{key}" if where else key, f"{v!r} is not one of {', '.join(allowed)}")
        return v

    def strings(self, t: dict, key: str, where: str) -> tuple[str, ...] | None:
        v = t.get(key)
        if v is None:
            return None
        if not isinstance(v, list) or not v or not all(isinstance(x, str) and x for x in v):
            self.fail(f"{where}.{key}", "must be a list of names")
        if len(set(v)) != len(v):
            self.fail(f"{where}.{key}", f"{next(x for x in v if v.count(x) > 1)!r} is listed twice")
        return tuple(v)

    def units(self, t: dict, where: str) -> tuple[str, ...] | None:
        v = t.get("units")
        if v is None:
            return None
        items = [v] if isinstance(v, str) else v
        if not isinstance(items, list) or not items:
            self.fail(f"{where}.units", "must be one unit or a list of units")
        for i, u in enumerate(items):
            if u not in UNITS:
                self.fail(f"{where}.units" + (f"[{i}]" if isinstance(v, list) else ""),
                          f"{u!r} is not a unit ({', '.join(UNITS)})")
        return tuple(items)

    def parse(self, text: str) -> BagMap:
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise UserError(f"{self.path}: not valid TOML ({e})") from None
        self.keys(doc, "", ("time", "steps", "episodes", "streams"))
        time = self.choice(doc, "time", "", TIMES, "header")
        steps_t = doc.get("steps")
        if steps_t is None:
            self.fail("steps", "is missing: name the topic whose messages are the control steps")
        if not isinstance(steps_t, dict):
            self.fail("steps", "must be a table")
        self.keys(steps_t, "steps", STEPS_KEYS)
        topic = self.topic(steps_t, "topic", "steps")
        if topic is None:
            self.fail("steps.topic", "is missing: the topic whose messages are the control steps")
        rate = self.get(steps_t, "rate_hz", float, "steps")
        if rate is not None and rate <= 0:
            self.fail("steps.rate_hz", "must be positive")
        steps = StepsRule(topic, self.choice(steps_t, "field", "steps", JOINT_FIELDS),
                          self.strings(steps_t, "names", "steps"), self.units(steps_t, "steps"),
                          self.choice(steps_t, "mode", "steps", VECTOR_MODES),
                          self.choice(steps_t, "action", "steps", ACTIONS, "value"), rate,
                          self.choice(steps_t, "time", "steps", TIMES))
        ep = self.get(doc, "episodes", dict, "", {})
        self.keys(ep, "episodes", ("split_topic", "gap_s"))
        split = self.topic(ep, "split_topic", "episodes")
        gap = self.get(ep, "gap_s", float, "episodes")
        if gap is not None and gap <= 0:
            self.fail("episodes.gap_s", "must be positive")
        if split is not None and gap is not None:
            self.fail("episodes", "split by split_topic or by gap_s, not both")
        tables = self.get(doc, "streams", dict, "", {})
        streams = {name: self.stream(name, t) for name, t in tables.items()}
        return BagMap(self.path, steps, streams, time, split, gap)

    def stream(self, name: str, t) -> StreamRule:
        where = f"streams.{name}"
        if not STREAM_NAME.match(name):
            self.fail(where, f"{name!r} is not a stream name (lower-case letters, digits and _, a letter first)")
        if name in NOT_STREAMS:
            self.fail(where, f"{name!r} is a stream msbot writes itself; choose another name")
        if not isinstance(t, dict):
            self.fail(where, "must be a table")
        self.keys(t, where, STREAM_KEYS)
        topic = self.topic(t, "topic", where)
        tf = t.get("tf")
        if tf is not None and (not isinstance(tf, list) or len(tf) != 2 or
                               not all(isinstance(f, str) and f.strip("/") for f in tf) or tf[0] == tf[1]):
            self.fail(f"{where}.tf", "must be two frame names, [parent, child]")
        if (topic is None) == (tf is None):
            self.fail(where, "give either topic or tf (a [parent, child] frame pair)")
        rate = self.get(t, "sample_rate", int, where)
        channels = self.get(t, "channels", int, where)
        for key, v in (("sample_rate", rate), ("channels", channels)):
            if v is not None and v <= 0:
                self.fail(f"{where}.{key}", "must be positive")
        fmt = self.get(t, "sample_format", str, where)
        encoding = self.get(t, "encoding", str, where)
        return StreamRule(name, topic, tuple(TfTree.frame(f) for f in tf) if tf else None,
                          self.choice(t, "field", where, JOINT_FIELDS), self.strings(t, "names", where),
                          self.units(t, where), encoding, self.choice(t, "time", where, TIMES),
                          self.topic(t, "info", where), rate, channels, fmt.upper() if fmt else None)


def parse_map(text: str, path: str = "<map>") -> BagMap:
    return _MapParser(path).parse(text)


def load_map(path) -> BagMap:
    try:
        text = open(path, encoding="utf-8").read()
    except OSError as e:
        raise UserError(f"{path}: cannot read the map ({e.strerror})") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file (a map is TOML)") from None
    return parse_map(text, str(path))


# ---------------------------------------------------------------- a map against a bag

@dataclass
class Source:
    """One stream as read from one bag: its kind, the topics it reads and how."""
    name: str
    kind: str                                   # image, depth, audio, vector, pose
    topic: str                                  # the topic read ("/tf" for a frame pair)
    msgtype: str
    time: str                                   # "header" or "receive", as this bag's messages allow
    rate_hz: float
    vector: VectorSource | None = None          # vector streams
    compressed: str | None = None               # CompressedImage: jpeg, png or depth
    size: tuple[int, int] | None = None         # a kept JPEG/PNG's (width, height)
    encoding: str | None = None                 # how raw frames are stored ("h264:crf=23", "png", ...)
    audio: AudioFormat | None = None
    tf: tuple[str, str] | None = None
    statics: TfTree | None = None               # /tf_static's transforms (the whole bag's)
    tf_topics: tuple[str, ...] = ()             # /tf and /tf_static, where the bag has them

    @property
    def topics(self) -> list[str]:
        return [self.topic] if self.tf is None else list(self.tf_topics)

    def record(self) -> dict:
        """What the episode's `sensors` record says about the stream."""
        out = {"topic": self.topic if self.tf is None else "/tf", "type": self.msgtype, "time": self.time,
               "rate_hz": round(self.rate_hz, 3)}
        if self.tf:
            out["tf"] = list(self.tf)
        if self.vector is not None and self.vector.field:
            out["field"] = self.vector.field
        if self.encoding or self.compressed:
            out["encoding"] = self.encoding or f"{self.compressed} (kept)"
        if self.audio:
            out.update(sample_rate=self.audio.sample_rate, channels=self.audio.channels,
                       sample_format=self.audio.sample_format)
        return out


@dataclass
class Steps:
    topic: str
    vector: VectorSource
    time: str
    action: str
    rate_hz: float | None
    mode: str


@dataclass
class Mapping:
    """A map resolved against one bag: every stream's Source and the steps."""
    map: BagMap
    bag: Bag
    streams: dict[str, Source]
    steps: Steps
    notes: list[str] = field(default_factory=list)

    @property
    def topics(self) -> list[str]:
        """Every topic a pass over an episode reads."""
        return sorted({t for s in self.streams.values() for t in s.topics})


def resolve(bmap: BagMap, bag: Bag) -> Mapping:
    """Check the map against the bag and say how each stream is read; one line naming the field for a mistake."""
    return _Resolver(bmap, bag).mapping()


class _Resolver:
    """A map against one bag: each stream's Source from its topic's type (and first message)."""
    TOPIC_KEYS = ("field", "names", "units", "encoding", "info", "sample_rate", "channels", "sample_format")

    def __init__(self, bmap: BagMap, bag: Bag):
        self.map, self.bag = bmap, bag

    def fail(self, fld: str, msg: str):
        raise UserError(f"{self.map.path}: field '{fld}': {msg} (in {self.bag.given})")

    def need_topic(self, topic: str, fld: str):
        bag = self.bag
        if topic not in bag.topics:
            self.fail(fld, f"no topic {topic!r} in the bag (topics: {', '.join(bag.topics) or 'none'})")
        if not bag.decodable(topic):
            self.fail(fld, f"{topic} is {bag.topics[topic].msgtype}, whose definition the bag does not carry")
        if bag.first(topic) is None:
            self.fail(fld, f"{topic} has no messages")

    def only(self, rule, where: str, allowed, why: str):
        """Refuse the settings a stream of this kind does not take."""
        for key in self.TOPIC_KEYS:
            if key not in allowed and getattr(rule, key) is not None:
                self.fail(f"{where}.{key}", why)

    def time(self, rule_time: str | None, first) -> str:
        want = rule_time or self.map.time
        return "header" if want == "header" and header_stamp(first) is not None else "receive"

    def mapping(self) -> Mapping:
        sources = {}
        for name, rule in self.map.streams.items():
            where = f"streams.{name}"
            src = self.tf(name, rule, where) if rule.tf is not None else self.stream(name, rule, where)
            if name == "state" and src.kind != "vector":
                self.fail(f"{where}.topic", f"the state stream is a vector (JointState, ...); {rule.topic} is "
                                            f"{src.msgtype}")
            sources[name] = src
        steps = self.steps()
        notes = []
        for topic, time, where in [(s.topic, s.time, f"streams.{s.name}") for s in sources.values()
                                   if s.tf is None] + [(steps.topic, steps.time, "steps")]:
            lag = (header_stamp(self.bag.first(topic)) or 0) - (self.bag.first_receive_ns(topic) or 0)
            if time == "header" and abs(lag) > CLOCKS_APART_NS:
                notes.append(f"{self.bag.given}: {topic}'s header stamps are {lag / 1e9:+.0f} s from its receive "
                             f"times (another clock?): if its stream does not line up, set time = \"receive\" in "
                             f"{where}")
        return Mapping(self.map, self.bag, sources, steps, notes)

    def stream(self, name: str, rule: StreamRule, where: str) -> Source:
        self.need_topic(rule.topic, f"{where}.topic")
        msgtype, first = self.bag.topics[rule.topic].msgtype, self.bag.first(rule.topic)
        src = Source(name, "", rule.topic, msgtype, self.time(rule.time, first), self.bag.rate_hz(rule.topic))
        if msgtype in IMAGE_TYPES:
            self.only(rule, where, ("encoding", "time"), f"an image topic has no such setting ({rule.topic} is "
                                                         f"{msgtype})")
            return self.image(src, rule, first, where)
        if msgtype in AUDIO_TYPES:
            self.only(rule, where, ("info", "sample_rate", "channels", "sample_format"),
                      "an audio topic has no such setting")
            src.kind, src.audio = "audio", self.audio(rule, where)
            return src
        if msgtype not in VECTOR_TYPES:
            self.fail(f"{where}.topic", f"{rule.topic} is {msgtype}, which msbot does not convert (it converts "
                                        f"{', '.join(CONVERTED)}, and /tf frame pairs)")
        self.only(rule, where, ("field", "names", "units"), f"a vector topic has no such setting ({rule.topic} is "
                                                            f"{msgtype})")
        if name == "pose":
            if msgtype != POSE_STAMPED:
                self.fail(f"{where}.topic", f"the pose stream takes a PoseStamped or a tf pair; {rule.topic} is "
                                            f"{msgtype} (name it another way to keep it as a vector)")
            self.only(rule, where, (), "a pose stream has a position and an orientation")
            src.kind = "pose"
            return src
        src.kind, src.vector = "vector", self.vector(msgtype, first, rule, where)
        return src

    def image(self, src: Source, rule: StreamRule, first, where: str) -> Source:
        if src.msgtype == IMAGE:
            enc = str(first.encoding)
            if enc not in IMAGE_ENCODINGS + DEPTH_ENCODINGS:
                self.fail(f"{where}.topic", f"{rule.topic}: image encoding {enc!r} is not one msbot converts "
                                            f"({', '.join(IMAGE_ENCODINGS + DEPTH_ENCODINGS)})")
            src.kind = "depth" if enc in DEPTH_ENCODINGS else "image"
        else:
            fmt = compressed_format(bytes(first.data[:16]), str(getattr(first, "format", "") or ""))
            if fmt is None:
                self.fail(f"{where}.topic", f"{rule.topic}: its first frame is neither JPEG nor PNG nor "
                                            f"compressedDepth (format {getattr(first, 'format', '')!r})")
            src.kind, src.compressed = "depth" if fmt == "depth" else "image", fmt
            if fmt != "depth":
                src.size = image_size(bytes(first.data))
                if src.size is None:
                    self.fail(f"{where}.topic", f"{rule.topic}: its first frame does not decode as {fmt}")
                if rule.encoding is not None:
                    self.fail(f"{where}.encoding", f"{rule.topic} holds {fmt} frames, which are kept as they are")
                return src
        if src.name in CLASSIC_KINDS and CLASSIC_KINDS[src.name] != src.kind:
            self.fail(where, f"{src.name!r} names a {CLASSIC_KINDS[src.name]} stream; {rule.topic} is {src.kind}: "
                             "give the stream another name")
        text = rule.encoding or DEFAULTS.get(src.name) or DEFAULT_OF_KIND[src.kind]
        if not (text == "png" and src.kind == "image"):
            try:
                parse_encoding(text, src.kind, f"{self.map.path}: field '{where}.encoding'")
            except UserError as e:
                raise UserError(f"{e} (png also keeps images lossless)" if src.kind == "image" else e) from None
        src.encoding = text
        return src

    def vector(self, msgtype: str, first, rule, where: str) -> VectorSource:
        if rule.field is not None and msgtype != JOINTS:
            self.fail(f"{where}.field", f"only a JointState has fields; {rule.topic} is {msgtype}")
        try:
            vec = VectorSource(msgtype, first, rule.field, rule.names, f"{self.bag.given}: {rule.topic}")
        except UserError as e:
            self.fail(f"{where}.names" if rule.names else f"{where}.field", str(e))
        if rule.units is not None:
            units = list(rule.units) * len(vec.names) if len(rule.units) == 1 else list(rule.units)
            if len(units) != len(vec.names):
                self.fail(f"{where}.units", f"must be one unit or {len(vec.names)} (one per element)")
            vec.units = units
        return vec

    def steps(self) -> Steps:
        rule = self.map.steps
        self.need_topic(rule.topic, "steps.topic")
        msgtype, first = self.bag.topics[rule.topic].msgtype, self.bag.first(rule.topic)
        if msgtype not in VECTOR_TYPES:
            self.fail("steps.topic", f"{rule.topic} is {msgtype}; steps take a vector topic "
                                     f"({', '.join(t.split('/')[-1] for t in VECTOR_TYPES)})")
        vec = self.vector(msgtype, first, rule, "steps")
        return Steps(rule.topic, vec, self.time(rule.time, first), rule.action, rule.rate_hz, rule.mode or vec.mode)

    def audio(self, rule: StreamRule, where: str) -> AudioFormat:
        bag, at = self.bag, f"{self.bag.given}: {rule.topic}"
        if rule.info is not None:
            if any(v is not None for v in (rule.sample_rate, rule.channels, rule.sample_format)):
                self.fail(where, "give either info (an AudioInfo topic) or sample_rate/channels/sample_format")
            if rule.info not in bag.topics or bag.first(rule.info) is None:
                self.fail(f"{where}.info", f"no messages on {rule.info!r} in the bag")
            if bag.topics[rule.info].msgtype != AUDIO_INFO:
                self.fail(f"{where}.info", f"{rule.info} is {bag.topics[rule.info].msgtype}, not {AUDIO_INFO}")
            try:
                return audio_format_of_info(bag.first(rule.info), f"{bag.given}: {rule.info}")
            except UserError as e:
                self.fail(f"{where}.info", str(e))
        if rule.sample_rate is None:
            self.fail(where, f"{at} is audio: give info (its AudioInfo topic) or sample_rate (and channels, "
                             "sample_format)")
        fmt = AudioFormat(rule.sample_rate, rule.channels or 1, rule.sample_format or "S16LE")
        if fmt.sample_format not in AUDIO_FORMATS:
            self.fail(f"{where}.sample_format", f"{fmt.sample_format!r} is not one of {', '.join(AUDIO_FORMATS)}")
        return fmt

    def tf(self, name: str, rule: StreamRule, where: str) -> Source:
        self.only(rule, where, (), "a tf pair has no such setting")
        bag = self.bag
        topics = tuple(t for t in TF_TOPICS if t in bag.topics and bag.topics[t].msgtype == TF)
        if not topics:
            self.fail(f"{where}.tf", "the bag has no /tf or /tf_static topic")
        static, every = read_tf(bag, topics)
        for f in rule.tf:
            if f not in every.frames():
                self.fail(f"{where}.tf", f"no frame {f!r} in {' and '.join(topics)} "
                                         f"(frames: {', '.join(sorted(every.frames()))})")
        if every.lookup(*rule.tf) is None:
            self.fail(f"{where}.tf", f"frames {rule.tf[0]!r} and {rule.tf[1]!r} are not connected in the TF tree")
        first = bag.first(topics[0])
        time = self.time(rule.time, first.transforms[0] if len(first.transforms) else first)
        vec = VectorSource("geometry_msgs/msg/Pose", None) if name != "pose" else None
        return Source(name, "vector" if vec else "pose", "/tf", TF, time, bag.rate_hz("/tf") if "/tf" in topics
                      else 0.0, vector=vec, tf=rule.tf, statics=static, tf_topics=topics)


def read_tf(bag: Bag, topics) -> tuple[TfTree, TfTree]:
    """(static transforms, every transform seen) of the bag's TF topics, read whole."""
    static, every = TfTree(), TfTree()
    for topic, _, msg in bag.messages([t for t in topics if t in bag.topics]):
        every.update(msg)
        if topic == "/tf_static":
            static.update(msg)
    return static, every


# ---------------------------------------------------------------- the starting map

GENERIC_PARTS = {"image_raw", "image", "compressed", "color", "colour", "rgb", "raw", "camera", "image_rect",
                 "image_rect_raw", "image_rect_color", "image_color", "image_mono", "depth", "image_depth",
                 "compresseddepth", "compressed_depth", "aligned_depth_to_color", "joint_states", "joint_state",
                 "states", "state", "data", "audio", "audio_stamped", "wrench", "sensor", "pose", "ft"}


def _name_from(topic: str, taken: set, fallback: str) -> str:
    parts = [p for p in topic.lower().split("/") if p and p not in GENERIC_PARTS]
    base = re.sub(r"[^a-z0-9_]+", "_", "_".join(parts) if parts else fallback).strip("_") or fallback
    if not base[0].isalpha():
        base = f"{fallback}_{base}"
    name, k = base, 2
    while name in taken or name in NOT_STREAMS or name in ("state", "pose") or \
            (name in CLASSIC_KINDS and name != fallback):
        name, k = f"{base}_{k}", k + 1
    taken.add(name)
    return name


def _listed(names, most: int = 8) -> str:
    names = [str(n) for n in names]
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def _commanding(topic: str) -> bool:
    return any(w in topic.lower() for w in COMMAND_WORDS)


@dataclass
class _Entry:
    """One table of the starting map, with the comment on its topic line."""
    name: str
    rule: StreamRule
    note: str
    commented: bool = False
    extra: list[str] = field(default_factory=list)


def starting_map(bag: Bag) -> str:
    """A map for this bag: every topic msbot converts mapped to a stream, the control steps from a command
    topic (else the joint states, the action being the next state), the rest listed as comments."""
    rows, skipped = {}, []
    bag.receive_times(list(bag.topics))   # one pass for every topic's rate
    for t in bag.topics.values():
        note = f"{t.msgtype}, {t.count} message{'s' if t.count != 1 else ''}" + \
               (f", ~{bag.rate_hz(t.name):.3g} Hz" if t.count > 1 else "")
        first = bag.first(t.name) if bag.decodable(t.name) else None
        if first is None:
            skipped.append((t.name, note, "no definition of its type in the bag" if not bag.decodable(t.name)
                            else "no messages"))
            continue
        rows[t.name] = (t, note, first)
    taken: set[str] = set()
    colour, depth, vectors, audio, poses, entries = [], [], [], [], [], []
    for name, (t, note, first) in rows.items():
        if t.msgtype == IMAGE:
            enc = str(first.encoding)
            if enc in DEPTH_ENCODINGS:
                depth.append((name, f"{note}; {enc} {first.width}x{first.height}"))
            elif enc in IMAGE_ENCODINGS:
                colour.append((name, f"{note}; {enc} {first.width}x{first.height}"))
            else:
                skipped.append((name, note, f"image encoding {enc!r} is not converted"))
        elif t.msgtype == COMPRESSED:
            fmt = compressed_format(bytes(first.data[:16]), str(getattr(first, "format", "") or ""))
            size = image_size(bytes(first.data)) if fmt in ("jpeg", "png") else None
            if fmt == "depth":
                depth.append((name, f"{note}; {first.format}"))
            elif size is not None:
                colour.append((name, f"{note}; {fmt} {size[0]}x{size[1]}, kept as it is"))
            else:
                skipped.append((name, note, "its first frame is not a decodable JPEG, PNG or compressedDepth"))
        elif t.msgtype in AUDIO_TYPES:
            audio.append((name, note))
        elif t.msgtype == POSE_STAMPED:
            poses.append((name, note))
        elif t.msgtype in VECTOR_TYPES:
            try:
                VectorSource(t.msgtype, first, where=name)
            except UserError as e:
                skipped.append((name, note, str(e).split(": ", 1)[-1]))
                continue
            vectors.append((name, t, note, first))
        elif t.msgtype == TF or t.msgtype == AUDIO_INFO:
            continue
        else:
            skipped.append((name, note, "msbot has no conversion for this type"))

    # a camera recorded both raw and through image_transport: the raw one is mapped, its copy listed
    raw = {n for n, _ in colour + depth if rows[n][0].msgtype == IMAGE}
    for group in (colour, depth):
        for item in [x for x in group if rows[x[0]][0].msgtype == COMPRESSED and x[0].rsplit("/", 1)[0] in raw]:
            group.remove(item)
            skipped.append((item[0], rows[item[0]][1], f"the compressed copy of {item[0].rsplit('/', 1)[0]}, "
                                                       "which is mapped"))

    # the control steps: a command topic, else the measured joint states (the action: where they went next)
    joints = [v for v in vectors if v[1].msgtype == JOINTS and not _commanding(v[0])]
    state = max(joints, key=lambda v: (v[0].endswith("/joint_states"), "joint_states" in v[0], len(v[3].name),
                                       v[1].count), default=None)
    commands = [v for v in vectors if _commanding(v[0])]
    if state is not None:   # a command over the same joints first
        commands.sort(key=lambda v: v[1].msgtype != JOINTS or set(v[3].name) != set(state[3].name))
    steps_lines: list[str]
    if commands:
        c = commands[0]
        steps_lines = [f"topic = {_toml(c[0])}   # {c[2]}"]
        if c[1].msgtype == JOINTS:
            steps_lines.append('field = "position"')
        steps_lines += [f"mode = {_toml(VectorSource(c[1].msgtype, c[3]).mode)}",
                        '# action = "next"   # the values at the next step (a topic of measured states, not commands)']
        vectors = [v for v in vectors if v is not c]
        steps_comment = "each message of the topic is one control step; its values are the step's action"
    elif state is not None:
        steps_lines = [f"topic = {_toml(state[0])}   # {state[2]}", 'field = "position"', 'mode = "position"',
                       'action = "next"   # no command topic: a step\'s action is the position reached by the next']
        steps_comment = "each message of the topic is one control step"
    else:
        steps_lines = []
        steps_comment = ""
    if state is not None:
        entries.append(_Entry("state", StreamRule("state", state[0], field="position"),
                              f"{state[2]}: {_listed(state[3].name)}",
                              extra=['# positions in rad (ROS REP 103); a prismatic joint\'s are m: set units']))
        taken.add("state")
        for fld in ("velocity", "effort"):
            if len(getattr(state[3], fld)) == len(state[3].name):
                entries.append(_Entry(f"state_{fld}", StreamRule(f"state_{fld}", state[0], field=fld),
                                      f"the {fld} of {state[0]}", commented=True))
                taken.add(f"state_{fld}")
    wrenches = [v for v in vectors if "Wrench" in v[1].msgtype]
    for name, t, note, first in vectors:
        if state is not None and name == state[0]:
            continue
        sname = "wrench" if len(wrenches) == 1 and "Wrench" in t.msgtype else _name_from(name, taken, "vector")
        taken.add(sname)
        rule = StreamRule(sname, name, field="position" if t.msgtype == JOINTS else None)
        entries.append(_Entry(rule.name, rule, note))
    for i, (name, note) in enumerate(colour):
        sname = "rgb" if len(colour) == 1 else _name_from(name, taken, "camera")
        taken.add(sname)
        entries.append(_Entry(sname, StreamRule(sname, name), note,
                              extra=[] if "kept" in note else
                              ['# encoding = "png"   # lossless; the default is h264 (crf 23)']))
    for name, note in depth:
        sname = "depth" if len(depth) == 1 else _name_from(name, taken, "depth")
        taken.add(sname)
        entries.append(_Entry(sname, StreamRule(sname, name), f"{note}; millimetres",
                              extra=['# encoding = "delta:step_mm=1"   # exact; the default keeps 5 mm steps']))
    infos = [n for n, (t, _, _) in rows.items() if t.msgtype == AUDIO_INFO]
    for name, note in audio:
        sname = "audio" if len(audio) == 1 else _name_from(name, taken, "audio")
        taken.add(sname)
        ns = name.rsplit("/", 1)[0]
        info = next((i for i in infos if i.rsplit("/", 1)[0] == ns), infos[0] if len(infos) == 1 else None)
        entries.append(_Entry(sname, StreamRule(sname, name, info=info), note, commented=info is None,
                              extra=[] if info else ["# no AudioInfo topic: give sample_rate (and channels, "
                                                     "sample_format), e.g. sample_rate = 16000"]))
    tf_topics = [t for t in TF_TOPICS if t in rows]
    if poses:
        entries.append(_Entry("pose", StreamRule("pose", poses[0][0]), poses[0][1]))
        for name, note in poses[1:]:
            rule = StreamRule(_name_from(name, taken, "pose"), name)
            entries.append(_Entry(rule.name, rule, note))
    elif tf_topics:
        entries.append(_tf_entry(bag, tf_topics))

    out = [f"# msbot import rosbag map, written from {bag.given} "
           f"({(bag.end_ns - bag.start_ns) / 1e9:.1f} s, {sum(t.count for t in bag.topics.values())} messages).",
           "# Each [streams.NAME] table makes a topic the stream NAME of the episodes; [steps] names the topic whose",
           "# messages are the control steps. Edit it, then: msbot import rosbag BAG DATASET --map THIS_FILE",
           '# time: "header" takes each message\'s header stamp where it has one (else the bag\'s receive time);',
           '# "receive" takes the receive time for every stream (a stream may set its own time).',
           'time = "header"', ""]
    if steps_lines:
        out += ["[steps]", f"# {steps_comment}", *steps_lines,
                "# rate_hz = 10.0   # steps on a fixed grid instead, each with the topic's latest values"]
    else:
        out += ["# [steps]   # nothing in this bag gives control steps (no JointState or command topic):",
                '# topic = "/your/command_or_joint_states"']
    out += ["", "[episodes]", "# one bag is one episode; to split it, uncomment one:",
            '# split_topic = "/episode_start"   # each message on this topic starts a new episode',
            "# gap_s = 2.0   # or: no step for more than gap_s seconds starts a new episode"]
    for e in entries:
        out += [""] + _render(e)
    if skipped:
        out += ["", "# Not converted:"] + [f"#   {n}  ({note}): {why}" for n, note, why in skipped]
    return "\n".join(out) + "\n"


def _tf_entry(bag: Bag, topics) -> _Entry:
    """The pose from /tf: the root frame to the deepest frame whose name looks like an end effector."""
    _, tree = read_tf(bag, topics)
    frames = sorted(tree.frames())
    roots = [f for f in frames if f not in tree.edges]

    def depth(f):
        n = 0
        while f in tree.edges and n <= len(tree.edges):
            f, n = tree.edges[f][0], n + 1
        return n
    effector = [f for f in frames if re.search(r"tool|tcp|ee|effector|gripper|hand|flange", f)]
    leaf = max(effector or [f for f in frames if f in tree.edges], key=depth, default=None)
    note = f"frames in {' and '.join(topics)}: {', '.join(frames)}"
    if not roots or leaf is None:
        return _Entry("pose", StreamRule("pose", tf=("parent", "child")), note, commented=True)
    root = next(r for r in roots if tree.lookup(r, leaf) is not None) if any(
        tree.lookup(r, leaf) is not None for r in roots) else roots[0]
    return _Entry("pose", StreamRule("pose", tf=(root, leaf)), note, commented=not effector)


def _render(e: _Entry) -> list[str]:
    r = e.rule
    lines = [f"[streams.{e.name}]"]
    if r.topic is not None:
        lines.append(f"topic = {_toml(r.topic)}   # {e.note}")
    else:
        lines += [f"# {e.note}", f"tf = {_toml(list(r.tf))}   # [parent, child]: the child's pose in the parent"]
    for key in ("field", "info"):
        v = getattr(r, key)
        if v is not None:
            lines.append(f"{key} = {_toml(v)}")
    lines += e.extra
    return [f"# {x}" if e.commented and not x.startswith("#") else x for x in lines]


# ---------------------------------------------------------------- the task spec that goes with a map

def _gripper(names) -> str | None:
    hits = [n for n in names if re.search(r"gripper|finger|claw", n.lower())]
    return hits[0] if len(hits) == 1 else None


def _vector(v: VectorSource, mode: str | None = None) -> Vector:
    return Vector(tuple(v.names), tuple(v.units), _gripper(v.names), mode or "position")


def starting_spec(m: Mapping, control_hz: float) -> str:
    """The starting task spec of a resolved map: its streams as the spec's sensors, the steps' values as the
    [action] vector, the state stream as [state]; the stages are placeholders to rename."""
    sensors = []
    for s in m.streams.values():
        if s.name in ("state", "pose"):
            continue
        vec = Vector(tuple(s.vector.names), tuple(s.vector.units)) if s.kind == "vector" else None
        sensors.append(Sensor(s.name, s.kind, round(s.rate_hz, 3) or None, vec))
    state = m.streams.get("state")
    name = re.sub(r"[^a-z0-9_]+", "_", m.bag.name.lower()).strip("_") or "rosbag"
    topics = {s.name: s.topic if s.tf is None else f"tf:{s.tf[0]}->{s.tf[1]}" for s in m.streams.values()}
    notes = [f"Stages are placeholders ({', '.join(STAGES)}): rename them, add or remove some.",
             "Joint positions are in rad, velocities in rad/s, efforts in Nm (ROS REP 103): a prismatic joint's "
             "are m, m/s and N."]
    return spec_text(name, control_hz, STAGES, description=f"Imported from the ROS bag {m.bag.path.name}.",
                     sensors=sensors, action=_vector(m.steps.vector, m.steps.mode),
                     state=_vector(state.vector) if state is not None else None,
                     sources={"rosbag": {"steps": m.steps.topic, **topics}}, notes=notes)


def check_spec(spec, m: Mapping):
    """A user's spec must describe the map's streams: one line for the first mismatch."""
    def fail(msg):
        raise UserError(f"{spec.path}: {msg} (map {m.map.path}, bag {m.bag.given})")
    if spec.action_vector is None:
        fail("the spec has no [action] vector; a bag's control steps are vectors")
    if spec.action_vector.size != len(m.steps.vector.names):
        fail(f"[action] has {spec.action_vector.size} elements; the steps ({m.steps.topic}) have "
             f"{len(m.steps.vector.names)}: {', '.join(m.steps.vector.names)}")
    state = m.streams.get("state")
    if (spec.state is None) != (state is None):
        fail("[state] is declared but the map has no state stream" if state is None else
             f"the map has a state stream ({state.topic}) but the spec no [state]")
    if state is not None and spec.state.size != len(state.vector.names):
        fail(f"[state] has {spec.state.size} elements; {state.topic} has {len(state.vector.names)}: "
             f"{', '.join(state.vector.names)}")
    mapped = {s.name: s for s in m.streams.values() if s.name not in ("state", "pose")}
    for name, s in mapped.items():
        if name not in spec.modalities:
            fail(f"the map's stream {name!r} ({s.topic}) is not among the spec's modalities "
                 f"({', '.join(spec.modalities) or 'none'})")
        if spec.kind(name) != s.kind:
            fail(f"modality {name!r} is {spec.kind(name)} in the spec but {s.kind} in the bag ({s.topic})")
        vec = spec.sensors[name].vector
        if s.kind == "vector" and vec is not None and vec.size != len(s.vector.names):
            fail(f"sensor {name!r} has {vec.size} elements in the spec; {s.topic} has {len(s.vector.names)}")
    for name in spec.modalities:
        if name not in mapped:
            fail(f"modality {name!r} is not mapped to any topic")
