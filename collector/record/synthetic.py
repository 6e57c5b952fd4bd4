"""Synthetic sensor data with the paper's sensor set, for benchmarks and tests of the episode format.

Frames are drawn from a small pool of pre-rendered, textured images so that generating them costs nothing next to
encoding them, while JPEG and zstd still see realistic content (gradients, edges, noise).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..format.codecs import LEGACY, STORED_ONLY, PassThrough, StreamEncoder, parse_encoding
from ..format.episode import EpisodeWriter, encode_audio, encode_depth, encode_image, encode_pose, episode_meta

PAPER_SENSORS = {"rgb": (30.0, 640, 480), "depth": (30.0, 640, 480), "tactile": (15.0, 400, 300)}
AUDIO_RATE, AUDIO_CHUNK = 44100, 2205          # 50 ms chunks
CONTROL_HZ = 5.0
BANDS = ((200, 60, 60), (60, 170, 80), (220, 160, 40), (150, 80, 190))   # make_episode's cameras, in order


@dataclass
class SyntheticSource:
    seed: int = 0
    pool: int = 8

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        self.rgb = [self._scene(rng, 480, 640) for _ in range(self.pool)]
        self.tactile = [self._scene(rng, 300, 400) for _ in range(self.pool)]
        yy, xx = np.mgrid[0:480, 0:640]
        self.depth = [(600 + 300 * np.sin(xx / 97 + k) * np.cos(yy / 71) + rng.integers(0, 4, (480, 640)))
                      .astype(np.uint16) for k in range(self.pool)]
        self.audio = (rng.normal(0, 800, AUDIO_RATE)).astype(np.int16)

    @staticmethod
    def _scene(rng, h, w):
        yy, xx = np.mgrid[0:h, 0:w]
        img = np.stack([(xx * 255 // w), (yy * 255 // h), ((xx + yy) % 256)], -1).astype(np.int16)
        for _ in range(6):
            x0, y0 = rng.integers(0, w - 60), rng.integers(0, h - 60)
            img[y0:y0 + 60, x0:x0 + 60] = rng.integers(0, 255, 3)
        img += rng.integers(-6, 7, img.shape)
        return np.clip(img, 0, 255).astype(np.uint8)


def write_synthetic(writer: EpisodeWriter, seconds: float, t0_ns: int = 0, source: SyntheticSource | None = None,
                    actions=(0, 1, 2, 3, 4), encode_pool=None, encodings: dict | None = None):
    """Write `seconds` of every stream of the paper's sensor set in capture order. Returns the number of steps.
    `encodings`: {stream: "h264:crf=23", ...} for rgb, tactile and depth (default: JPEG q90 and raw depth, the
    encodings before 0.2); `encode_pool` encodes in threads, for encodings without state (not video)."""
    src = source or SyntheticSource()
    kinds = {"rgb": "image", "tactile": "image", "depth": "depth"}
    encoders = {n: StreamEncoder(parse_encoding((encodings or {}).get(n, LEGACY[k]), k, f"encodings[{n}]"),
                                 PAPER_SENSORS[n][0]) for n, k in kinds.items()}
    for n, e in encoders.items():
        writer.declare(n, e)
    if any(e.encoding.codec == "h264" for e in encoders.values()):
        encode_pool = None   # a video stream's frames must be encoded in order
    events = []
    for name, (hz, _, _) in PAPER_SENSORS.items():
        events += [(int(i * 1e9 / hz), name, i) for i in range(int(seconds * hz))]
    events += [(int(i * AUDIO_CHUNK * 1e9 / AUDIO_RATE), "audio", i) for i in range(int(seconds * AUDIO_RATE / AUDIO_CHUNK))]
    n_steps = int(seconds * CONTROL_HZ)
    events += [(int((i + 1) * 1e9 / CONTROL_HZ) - 1, "step", i) for i in range(n_steps)]
    events.sort()

    def encode(name, i, t):
        if name in encoders:
            return encoders[name].encode(getattr(src, name)[i % src.pool], t, "camera" if name != "tactile" else name)
        if name == "audio":
            k = (i * AUDIO_CHUNK) % (AUDIO_RATE - AUDIO_CHUNK)
            return encode_audio(src.audio[k:k + AUDIO_CHUNK], t, AUDIO_RATE)
        return None

    sensor_events = [(t0_ns + t, n, i) for t, n, i in events if n != "step"]
    payloads = encode_pool.map(lambda e: encode(e[1], e[2], e[0]), sensor_events) if encode_pool else \
        (encode(n, i, t) for t, n, i in sensor_events)
    payloads = iter(payloads)
    for t, name, i in events:
        t += t0_ns
        if name == "step":
            a = actions[i % len(actions)]
            writer.write("pose", t, encode_pose([0.001 * i, 0, 0.3, 0.0], t))
            writer.write_json("action", t, {"step": i, "action": int(a), "name": str(a), "key": None})
        else:
            writer.write(name, t, next(payloads), t)
    return n_steps


def make_episode(ds, spec, actions, truth=None, params=None, size=(160, 120), rates=None, episode_id=None,
                 operator="synthetic", seed=0, encodings: dict | None = None, states=None, leave_out=()):
    """Write and register a small episode with the given actions (and optional per-step truth stages).

    `actions`: action ids for a spec of named actions, or one vector per step (n, D) for a spec whose [action] is a
    continuous vector; `states`: the [state] vector per step (default: the action's). Streams follow the spec's
    modalities by kind (plus pose or state, action, truth) at reduced resolution, so tests and tools get a real
    episode file in milliseconds. `encodings`: {stream: encoding} for the image and depth streams (default: JPEG q90
    and raw depth, the encodings before 0.2); "h265", "av1" or "vp9" store an image stream as an import does: encoded
    elsewhere (encode_video) and passed through. `leave_out`: modalities the file lacks although the spec lists them
    (what an import that skipped a missing video writes). Returns the catalog row.
    """
    rng = np.random.default_rng(seed)
    params = spec.resolve_params(params or {})
    kinds = {m: spec.kind(m) for m in spec.modalities}
    rates = {**{m: 30.0 for m in kinds}, "tactile": 15.0, "audio": 20.0, **(rates or {})}
    w, h = size
    eid, path = ds.new_episode_path(spec.name) if episode_id is None else (episode_id, ds.episodes_dir / f"{episode_id}.mcap")
    sensors = {m: {"rate_hz": rates[m]} for m in spec.modalities}
    writer = EpisodeWriter(path, episode_meta(spec, params, eid, operator, "synthetic", sensors, seed=seed))
    encodings = encodings or {}
    encoders = {m: StreamEncoder(parse_encoding(encodings.get(m, LEGACY[k]), k, f"encodings[{m}]"), rates[m])
                for m, k in kinds.items() if k in LEGACY and encodings and encodings.get(m) not in STORED_ONLY}
    dt = 1.0 / spec.control_hz
    n = len(actions)
    frames = {m: int(n * dt * rates[m]) + 1 for m in spec.modalities}
    cameras = [m for m in spec.modalities if kinds[m] == "image" and m != "tactile"]

    def picture(name, i):   # a band on the left in the camera's own colour (rgb, the first: red; tactile: blue)
        img = np.full((h, w, 3), 40 + 20 * (i % 8), np.uint8)
        img[:, : w // 4] = (90, 90, 200) if name == "tactile" else BANDS[cameras.index(name) % len(BANDS)]
        return img
    remuxed = {}   # stream -> its access units, encoded up front
    for m in spec.modalities:
        if kinds[m] == "image" and encodings.get(m) in STORED_ONLY:
            remuxed[m], keyframes = encode_video([picture(m, k) for k in range(frames[m])], encodings[m], rates[m])
            encoders[m] = PassThrough(encodings[m], (w, h), keyframes, frames[m])
    for m, e in encoders.items():
        writer.declare(m, e)
    writer.name_vectors(spec)
    vectors = None if spec.discrete else np.asarray(actions, np.float64).reshape(len(actions), -1)
    if spec.state is not None:
        states = np.asarray(states if states is not None else vectors, np.float64).reshape(len(actions), -1)
    events = []
    for m in spec.modalities:
        events += [(k / rates[m], m, k) for k in range(frames[m]) if m not in leave_out]
    events += [(i * dt, "step", i) for i in range(n)]
    events.sort(key=lambda e: (e[0], e[1] != "step"))
    for t, name, i in events:
        ns = int(round(t * 1e9))
        kind = kinds.get(name)
        if name == "step":
            if spec.state is not None:
                writer.write_vector("state", ns, states[i])
            else:
                writer.write("pose", ns, encode_pose([0.001 * i, 0, 0.3, 0.0], ns))
            if vectors is not None:
                writer.write_json("action", ns, {"step": i, "values": vectors[i].tolist()})
            else:
                a = spec.action(int(actions[i]))
                writer.write_json("action", ns, {"step": i, "action": a.id, "name": a.name, "key": a.key,
                                                 "move": a.move()})
            if truth is not None:
                writer.write_json("truth", ns, {"step": i, "stage": int(truth[i]), "events": [], "state": {}})
        elif kind == "image":
            e = encoders.get(name)
            writer.write(name, ns, e.message(remuxed[name][i], ns, name) if name in remuxed else
                         e.encode(picture(name, i), ns, name) if e else encode_image(picture(name, i), ns, name), ns,
                         "image")
        elif kind == "depth":
            d = np.full((h, w), 500 + i, np.uint16)
            writer.write(name, ns, encoders[name].encode(d, ns, name) if name in encoders else encode_depth(d, ns), ns,
                         "depth")
        elif kind == "audio":
            pcm = (rng.normal(0, 500, int(44100 / rates[name]))).astype(np.int16)
            writer.write(name, ns, encode_audio(pcm, ns, 44100), ns)
        elif kind == "vector":
            vec = spec.sensors[name].vector
            writer.channel(name, "vector", {"msbot.names": list(vec.names), "msbot.units": list(vec.units)})
            writer.write_vector(name, ns, np.sin(i / 7 + np.arange(vec.size)))
    writer.close({"steps": n})
    return ds.register(path)


# encoder and options per stored-only format: closed GOPs, no frame held back (one packet per frame, in order)
VIDEO_ENCODERS = {
    "av1": ("libsvtav1", lambda gop: {"g": str(gop), "preset": "12", "svtav1-params": "lp=1"}),
    "h265": ("libx265", lambda gop: {"preset": "ultrafast", "x265-params": f"keyint={gop}:min-keyint={gop}:"
                                     "scenecut=0:bframes=0:repeat-headers=1:log-level=error:pools=1"}),
    "vp9": ("libvpx-vp9", lambda gop: {"g": str(gop), "deadline": "realtime", "lag-in-frames": "0",
                                       "cpu-used": "8"}),
}


def encode_video(frames, fmt: str, rate_hz: float, gop_s: float = 1.0) -> tuple[list[bytes], list[int]]:
    """RGB frames encoded as another tool would have (h265, av1, vp9 through FFmpeg's encoders in PyAV): the access
    units (av1: temporal units) in order, one per frame, and the indices of the keyframes."""
    import os
    from fractions import Fraction

    import av
    os.environ.setdefault("SVT_LOG", "1")   # SVT-AV1 prints its configuration to stderr otherwise: errors only
    name, options = VIDEO_ENCODERS[fmt]
    h, w = frames[0].shape[:2]
    ctx = av.CodecContext.create(name, "w")
    ctx.width, ctx.height, ctx.pix_fmt = w, h, "yuv420p"
    ctx.time_base = Fraction(1, 1000)
    ctx.framerate = Fraction(rate_hz).limit_denominator(1000)
    ctx.options = options(max(1, round(rate_hz * gop_s)))
    packets = []
    for k, rgb in enumerate(frames):
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24").reformat(format="yuv420p")
        frame.pts = round(k * 1000 / rate_hz)
        packets += ctx.encode(frame)
    packets += ctx.encode(None)
    if len(packets) != len(frames):
        raise RuntimeError(f"{name}: {len(packets)} packets for {len(frames)} frames")
    return [bytes(p) for p in packets], [k for k, p in enumerate(packets) if p.is_keyframe]


PICK_PLACE_STAGES = ("reach", "grasp", "transport", "release")
# the first five joints of an arm as the SO-101's (shoulder pan and lift, elbow, wrist flex and roll); more joints
# move like a wrist's
ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")


def pick_and_place(seed: int = 0, control_hz: float = 30.0, joints: int = 5, arms: int = 1
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scripted pick and place in joint space whose stages are known: (actions (n, D), states (n, D), truth (n,)).
    By default a 6-joint arm (tests/data/specs/so101_pick.toml: five joints in degrees, the gripper's opening in
    percent); `joints` per arm and `arms` side by side give other robots (pick_and_place_spec writes their specs):
    each arm's elements are its joints, then its gripper, and the arms pick and place at once, each its own object.

    Reach: from a still start to above the object, the gripper opening on the way; grasp: down to it, the gripper
    closing; transport: up, over and down to the box in one sweep; release: the gripper opening and the arm backing
    off, then still. Every move follows a minimum-jerk profile with its own random duration and target (the arm
    pauses only where the task does: before and after closing or opening the gripper), the commands carry an
    operator's slow tremor and sensor noise, and the state follows the commands two steps late."""
    if joints < 1 or arms < 1:
        raise ValueError("an arm needs a joint, and a robot an arm")
    rng = np.random.default_rng(seed)
    extra = joints - min(joints, 5)

    def per_joint(first5, more):   # the SO-101's five, cut or extended like a wrist joint
        return list(first5[:joints]) + [more] * extra

    width = joints + 1
    grips = [a * width + joints for a in range(arms)]
    home, above, down, box, lift, opened = [], [], [], [], [], []
    for _ in range(arms):
        h = np.r_[per_joint([0.0, -90.0, 90.0, 60.0, 0.0], 0.0), 5.0] + \
            rng.normal(0, per_joint([4, 3, 3, 3, 4], 3) + [1])
        a = h + np.r_[[rng.uniform(lo, hi) for lo, hi in per_joint([(-60, -20), (25, 45), (-45, -25), (-15, 5),
                                                                     (-30, 30)], (-20, 20))], 0.0]
        o = rng.uniform(55, 90)
        d = a + np.r_[[rng.uniform(lo, hi) if hi else 0.0 for lo, hi in per_joint([(0, 0), (6, 12), (-10, -4),
                                                                                   (2, 8), (0, 0)], (0, 0))], 0.0]
        b = a + np.r_[[rng.uniform(lo, hi) for lo, hi in per_joint([(50, 90), (-8, 4), (0, 12), (-10, 10),
                                                                    (-20, 20)], (-10, 10))], 0.0]
        lf = np.r_[[-rng.uniform(10, 20) if k == 1 else rng.uniform(5, 12) if k == 2 else 0.0
                    for k in range(joints)] if joints > 1 else [0.0], 0.0][:width]   # the sweep's arc
        home.append(h), above.append(a), opened.append(o), down.append(d), box.append(b), lift.append(lf)
    home, above, down, box, lift = (np.concatenate(x) for x in (home, above, down, box, lift))
    opened = np.array(opened)
    path, truth = [home], [0]

    def move(to, seconds, stage, grip=None, grip_until=1.0, arc=None):
        start = path[-1]
        steps = max(2, int(round(seconds * control_hz)))
        tau = np.arange(1, steps + 1) / steps
        goal = np.array(to, np.float64)
        goal[grips] = start[grips] if grip is None else grip
        for x in tau:
            q = start + _min_jerk(x) * (goal - start)
            q[grips] = start[grips] + _min_jerk(min(x / grip_until, 1.0)) * (goal[grips] - start[grips])
            if arc is not None:
                q = q + np.sin(np.pi * _min_jerk(x)) * arc
            path.append(q)
            truth.append(stage)

    def closed():
        return rng.uniform(5, 20) if arms == 1 else rng.uniform(5, 20, arms)
    back = np.concatenate([np.r_[per_joint([0, -10.0, 8.0, 0, 0], 0.0), 0.0] for _ in range(arms)])
    move(home, rng.uniform(0.2, 0.8), 0)                                     # still before the task
    move(above, rng.uniform(1.5, 3.0), 0, grip=opened, grip_until=rng.uniform(0.3, 0.7))
    move(down, rng.uniform(0.5, 1.0), 1)
    move(down, rng.uniform(0.1, 0.3), 1)
    move(down, rng.uniform(0.4, 0.8), 1, grip=closed())
    move(down, rng.uniform(0.1, 0.4), 1)
    move(box, rng.uniform(2.0, 3.5), 2, arc=lift)
    move(box, rng.uniform(0.0, 0.3), 3)
    move(box, rng.uniform(0.3, 0.6), 3, grip=opened)
    move(box + back, rng.uniform(0.5, 1.0), 3)
    move(path[-1], rng.uniform(0.2, 0.8), 3)                                 # still after it
    clean = np.array(path)
    n, dims = clean.shape
    walk = np.cumsum(rng.normal(0, 0.15, (n, dims)), axis=0)   # the tremor: a random walk less its 1 s average
    kernel = np.ones(int(control_hz)) / int(control_hz)
    tremor = np.column_stack([walk[:, j] - np.convolve(walk[:, j], kernel, "same") for j in range(dims)])
    actions = clean + tremor + rng.normal(0, 0.2, (n, dims))
    actions[:, grips] = np.clip(actions[:, grips], 0, 100)
    states = np.vstack([actions[:1], actions[:1], actions[:-2]]) + rng.normal(0, 0.2, (n, dims))
    return actions, states, np.array(truth, np.int64)


def pick_and_place_spec(joints: int = 5, arms: int = 1, control_hz: float = 30.0) -> str:
    """The spec (TOML) of pick_and_place's robot with this many joints per arm and arms: joint positions in degrees
    and each gripper's opening in percent, action and state, no cameras; its rules over the motion primitives are
    tests/data/specs/so101_pick.toml's, per arm group where there are two."""
    from ..format.spec import _toml
    names = [f"joint_{k + 1}" if k >= 5 else ARM_JOINTS[k] for k in range(joints)]
    sides = ("left", "right") if arms == 2 else tuple(f"arm{a + 1}" for a in range(arms)) if arms > 1 else ("",)
    elements, grippers, groups = [], [], {}
    for side in sides:
        prefix = f"{side}_" if side else ""
        groups[side or "arm"] = [prefix + n for n in names]
        elements += groups[side or "arm"] + [f"{prefix}gripper"]
        grippers.append(f"{prefix}gripper")
    units = _toml(["percent" if e in grippers else "deg" for e in elements])
    grip = _toml(grippers[0] if arms == 1 else grippers)
    parts = " + ".join(sides) if arms > 1 else "arm"
    group_line = "groups = { " + ", ".join(f"{g} = {_toml(e)}" for g, e in groups.items()) + " }\n" if arms > 1 else ""
    moving = _toml(list(groups))
    return f"""name = "pick_{arms}x{joints + 1}"
control_hz = {float(control_hz)!r}
stages = ["reach", "grasp", "transport", "release"]
description = \"\"\"
A robot of {arms} arm(s) with {joints} joints and a gripper each ({parts}) picks an object and places it in a box.
\"\"\"

[action]
names = {_toml(elements)}
units = {units}
gripper = {grip}
mode = "position"
{group_line}
[state]
names = {_toml(elements)}
units = {units}
gripper = {grip}

[rules.pick]
boundaries = [
  {{ enters = "grasp", after = {moving}, primitives = ["still"] }},
  {{ enters = "transport", after = ["* close"], primitives = {_toml(["still"] + list(groups))} }},
  {{ enters = "release", primitives = ["* open"] }},
]
"""


def _min_jerk(x: float) -> float:
    return 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5
