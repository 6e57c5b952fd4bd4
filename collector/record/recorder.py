"""The threaded recorder: every sensor in its own thread with a bounded queue, one writer thread per episode.

    sensor thread (one per sensor, for the whole session)   read -> stamp check -> encode -> episode queue
    writer thread (one per episode, owns the EpisodeWriter)  drain queues in time order -> write; watch for stalls
    control loop (the caller: keyboard or scripted)         Take.step(action) -> robot move, /action, /truth

Live recording (hardware, or the simulator at wall-clock pace) never blocks a sensor: when its queue is full the
frame is dropped and counted. Offline recording (the simulator at full speed) blocks instead, so nothing is dropped.
Encoding runs in the sensor threads: cv2, x264 and zstd release the GIL, so it runs beside the writer. Each image and
depth stream is encoded as RecorderConfig.encodings says (collector.format.codecs; video keeps state, so every
episode gets fresh encoders). A live frame is dropped before it is encoded, never after: the video stream never
loses a frame that later frames refer to.
A live sensor that stops delivering for `stall_after_s`, or any sensor whose read raises, is reported in /log and the
status line, and the episode is kept and marked.
"""
from __future__ import annotations

import errno
import math
import os
import queue
import shutil
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import UserError
from ..format import codecs
from ..format.episode import (
    EpisodeWriter,
    encode_audio,
    encode_json,
    encode_log,
    encode_pose,
    episode_meta,
)
from ..format.quality import store_flags
from .clock import Clock
from .devices.base import DeviceError, Frame, Robot, Sensor, StepResult

MAX_EPISODE_S = 600.0
LOG_WARNING, LOG_ERROR, LOG_INFO = 3, 4, 2   # foxglove.Log levels


class DiskError(UserError):
    """The episode could not be written (full disk, file size limit, unwritable directory)."""


@dataclass
class RecorderConfig:
    queue_seconds: float = 2.0    # each sensor's queue holds this much data before frames are dropped
    stall_after_s: float = 1.0    # no frame for this long (at least 5 periods) = stalled
    end_wait_s: float = 2.0       # live: how long saving waits for the sensors' frames up to the end
    rate_window_s: float = 2.0    # the status line's measured rate is over this window
    encodings: dict = field(default_factory=dict)   # stream -> encoding ("h264:crf=20"); others: codecs.DEFAULTS


def encode(kind: str, name: str, frame: Frame, sample_rate: float, encoder: codecs.StreamEncoder | None) -> bytes:
    stamp = frame.t_ns if frame.stamp_ns is None else frame.stamp_ns
    if encoder is not None:
        return encoder.encode(frame.value, stamp, name)
    if kind == "audio":
        return encode_audio(frame.value, stamp, int(sample_rate))
    if kind == "pose":
        return encode_pose(frame.value, stamp)
    raise ValueError(f"sensor {name!r}: no encoder for kind {kind!r}")


def units(kind: str, value) -> int:
    """What a frame adds to the measured rate: samples for audio, one for every other kind."""
    return len(value) if kind == "audio" else 1


# ---------------------------------------------------------------- disk space

# Bytes written per raw byte, measured and rounded up generously (bench/encoding_study.py): JPEG q90, h264 on a noisy
# camera, depth through chunk zstd-1 alone and through the residual coding.
BYTES_PER_UNIT = {"jpeg": 0.15, "h264": 0.05, "raw": 0.5, "delta": 0.35}


def bytes_per_second(sensor: Sensor, encoding: codecs.Encoding | None = None) -> float:
    """A generous estimate of what a sensor writes per second, for the free-disk check."""
    d = sensor.describe()
    if sensor.kind in codecs.LEGACY:
        shape = d.get("shape") or (480, 640, 3)
        raw = math.prod(int(s) for s in shape) * (2 if sensor.kind == "depth" else 1)
        codec = encoding.codec if encoding else codecs.LEGACY[sensor.kind]
        return raw * BYTES_PER_UNIT[codec] * sensor.rate_hz
    if sensor.kind == "audio":
        return 2.0 * sensor.rate_hz + 200
    return 150.0 * sensor.rate_hz


def check_disk(directory: Path, sensors: list[Sensor], max_seconds: float, control_hz: float,
               encodings: dict | None = None):
    """Refuse to start when the directory is unwritable or lacks room for one episode of the configured streams."""
    directory = Path(directory)
    if not os.access(directory, os.W_OK | os.X_OK):
        raise DiskError(f"{directory}: not writable (check its permissions)")
    encodings = encodings or {}
    need = (sum(bytes_per_second(s, encodings.get(s.name)) for s in sensors) + 300 * control_hz) * max_seconds
    free = shutil.disk_usage(directory).free
    if free < need:
        raise DiskError(f"{directory}: only {human_bytes(free)} free, but one episode of up to {max_seconds:.0f} s "
                        f"of these streams needs about {human_bytes(need)}; free some space or lower --max-seconds")
    return need, free


def human_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def disk_error(path: Path, e: OSError) -> DiskError:
    reason = {errno.ENOSPC: "the disk is full", errno.EFBIG: "the file size limit was reached",
              errno.EDQUOT: "the disk quota is exceeded", errno.EACCES: "permission denied",
              errno.EROFS: "the file system is read-only"}.get(e.errno, e.strerror or str(e))
    return DiskError(f"{path}: cannot write the episode ({reason}); earlier episodes are intact, the unfinished "
                     f"take stays as {path.name}.partial (msbot recover it once space is freed)")


# ---------------------------------------------------------------- per-stream statistics

@dataclass
class StreamStats:
    name: str
    kind: str
    rate_hz: float
    frames: int = 0
    dropped: int = 0
    last_t_ns: int | None = None
    last_seq: int | None = None
    stalled_since_ns: int | None = None
    error: str | None = None
    ended: bool = False            # got every frame up to the episode's end
    stalls: list = field(default_factory=list)
    recent: deque = field(default_factory=deque)   # (t_ns, units)

    def measured_rate(self, now_ns: int, window_s: float) -> float:
        cut = now_ns - int(window_s * 1e9)
        while self.recent and self.recent[0][0] < cut:
            self.recent.popleft()
        if len(self.recent) < 2:
            return 0.0
        span = (self.recent[-1][0] - self.recent[0][0]) / 1e9
        n = sum(u for _, u in list(self.recent)[:-1])   # each stamp starts its units: the last one is still open
        return n / span if span > 0 else 0.0

    @property
    def state(self) -> str:
        return "dead" if self.error else "stalled" if self.stalled_since_ns is not None else "ok"


# ---------------------------------------------------------------- one episode

class EpisodeRecording:
    """The queues, statistics and writer thread of one episode. Sensor threads call offer(); the control loop calls
    control(); finish() or discard() end it."""

    def __init__(self, recorder: "Recorder", writer: EpisodeWriter, start_ns: int):
        self.recorder, self.writer, self.start_ns = recorder, writer, start_ns
        cfg = recorder.config
        self.stats = {s.name: StreamStats(s.name, s.kind, s.rate_hz) for s in recorder.sensors}
        self.queues = {s.name: queue.Queue(maxsize=max(4, int(recorder.frame_rate(s) * cfg.queue_seconds)))
                       for s in recorder.sensors}
        self.control_queue: queue.Queue = queue.Queue()      # actions, truth, logs: unbounded, never dropped
        self.wake = threading.Event()
        self.end_ns: int | None = None
        self.latest_ns = start_ns                            # newest control time (offline stall reference)
        self.error: OSError | None = None
        self._closing = False
        self._lock = threading.Lock()
        self.encoders = {s.name: codecs.StreamEncoder(recorder.encodings[s.name], recorder.frame_rate(s))
                         for s in recorder.sensors if s.name in recorder.encodings}
        for name, enc in self.encoders.items():
            writer.declare(name, enc)
        self._thread = threading.Thread(target=self._write_loop, name="episode-writer", daemon=True)
        self._thread.start()

    # -- producers
    def offer(self, sensor: Sensor, frame: Frame):
        """Called in the sensor's thread for each frame."""
        st = self.stats[sensor.name]
        if frame.end:
            if frame.t_ns == self.start_ns:
                st.ended = True
            return
        if frame.t_ns < self.start_ns or st.ended:
            return
        if self.end_ns is not None and frame.t_ns > self.end_ns:
            st.ended = True
            return
        if frame.seq is not None and st.last_seq is not None and frame.seq > st.last_seq + 1:
            st.dropped += frame.seq - st.last_seq - 1          # frames the device itself lost
        st.last_seq = frame.seq
        q = self.queues[sensor.name]
        if self.recorder.live and q.full():   # this thread is the queue's only producer: not full stays not full
            st.dropped += 1
            return
        enc = self.encoders.get(sensor.name)
        payload = encode(sensor.kind, sensor.name, frame, sensor.rate_hz, enc)
        item = (frame.t_ns, sensor.name, payload, frame.t_ns if frame.stamp_ns is None else frame.stamp_ns,
                sensor.kind)
        display = self.recorder.display
        if display is not None:   # a non-blocking hand-over: the display drops, never the recording
            display.offer(sensor.name, sensor.kind, enc.encoding.codec if enc else "", frame.t_ns, payload,
                          frame.value if sensor.kind in ("depth", "audio") else None)
        if self.recorder.live:
            q.put_nowait(item)
        else:
            while not self._put_blocking(q, item):
                if self.error or self._closing:
                    return
        with self._lock:
            st.frames += 1
            st.last_t_ns = frame.t_ns
            st.recent.append((frame.t_ns, units(sensor.kind, frame.value)))
        # no wake-up per frame: the writer drains every 50 ms, in batches (fewer thread switches, same latency)

    def _put_blocking(self, q, item) -> bool:
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            return False

    def sensor_failed(self, sensor: Sensor, error: BaseException):
        st = self.stats[sensor.name]
        st.error = f"{type(error).__name__}: {error}"
        self.wake.set()

    def control(self, stream: str, t_ns: int, obj: dict, stamp_ns: int | None = None):
        self.latest_ns = max(self.latest_ns, t_ns)
        self.control_queue.put((t_ns, stream, encode_json(obj), t_ns if stamp_ns is None else stamp_ns, "json"))
        self.wake.set()
        if self.recorder.display is not None:
            self.recorder.display.control(stream, t_ns, obj)

    def log(self, text: str, t_ns: int, level: int = LOG_WARNING):
        self.control_queue.put((t_ns, "log", encode_log(text, t_ns, level), t_ns, "log"))
        self.wake.set()

    # -- the writer thread
    def _write_loop(self):
        try:
            while True:
                self.wake.wait(0.05)
                self.wake.clear()
                closing = self._closing
                self._write(self._drain())
                self._watch()
                if closing:
                    self._write(self._drain())
                    return
        except OSError as e:
            self.error = e

    def _drain(self) -> list:
        items = []
        for q in (self.control_queue, *self.queues.values()):
            while True:
                try:
                    items.append(q.get_nowait())
                except queue.Empty:
                    break
        items.sort(key=lambda x: x[0])
        return items

    def _write(self, items):
        for t_ns, stream, payload, stamp_ns, kind in items:
            self.writer.write(stream, t_ns, payload, stamp_ns, kind)

    def now_ns(self) -> int:
        return self.recorder.clock.now_ns() if self.recorder.live else self.latest_ns

    def _watch(self):
        """Report sensors that died or stopped delivering, and those that came back (writer thread only)."""
        now = self.now_ns()
        for name, st in self.stats.items():
            if st.error and not any(s.get("reason") == st.error for s in st.stalls):
                st.stalls.append({"start_ns": st.last_t_ns or self.start_ns, "end_ns": None, "reason": st.error})
                self._log_now(f"sensor {name} died: {st.error}", LOG_ERROR)
                continue
            if st.error or st.ended or not self.recorder.live:
                continue                  # offline (simulated) sensors deliver on demand: they cannot stall
            limit = max(self.recorder.config.stall_after_s, 5.0 / max(self.recorder.frame_rate_of(name), 1e-3))
            last = st.last_t_ns if st.last_t_ns is not None else self.start_ns
            if st.stalled_since_ns is None and now - last > limit * 1e9:
                st.stalled_since_ns = last
                st.stalls.append({"start_ns": last, "end_ns": None, "reason": "no frames"})
                self._log_now(f"sensor {name} stalled: no frame for {(now - last) / 1e9:.1f} s", LOG_WARNING)
            elif st.stalled_since_ns is not None and st.last_t_ns is not None and st.last_t_ns > st.stalled_since_ns:
                st.stalls[-1]["end_ns"] = st.last_t_ns
                self._log_now(f"sensor {name} resumed after {(st.last_t_ns - st.stalled_since_ns) / 1e9:.1f} s",
                              LOG_INFO)
                st.stalled_since_ns = None

    def _log_now(self, text: str, level: int):
        t = max(self.now_ns(), self.start_ns)
        self.writer.write("log", t, encode_log(text, t, level), t, "log")
        self.recorder.notice(text)

    # -- ending
    def _stop_writer(self):
        self._closing = True
        self.wake.set()
        self._thread.join()

    def finish(self, end_ns: int, wait_s: float | None) -> dict:
        """Wait for every sensor's frames up to end_ns (an END marker, or a later frame), write them, stop the
        writer thread; return the recording record. wait_s None: wait as long as it takes (offline)."""
        self.end_ns = end_ns
        deadline = None if wait_s is None else time.monotonic() + wait_s
        while not self.error:
            pending = [st for st in self.stats.values()
                       if not (st.ended or st.error or st.stalled_since_ns is not None)]
            if not pending or (deadline is not None and time.monotonic() > deadline):
                break
            time.sleep(0.01)
        self._stop_writer()
        if self.error:
            raise disk_error(self.writer.path, self.error)
        for st in self.stats.values():
            if st.stalled_since_ns is not None and st.stalls:
                st.stalls[-1]["end_ns"] = None            # still stalled at the end
        stalled = sorted(n for n, st in self.stats.items() if st.stalls)
        return {"status": "complete-with-stalls" if stalled else "complete",
                "dropped": {n: st.dropped for n, st in self.stats.items()},
                "frames": {n: st.frames for n, st in self.stats.items()},
                "stalled": stalled,
                "stalls": [{"stream": n, **s} for n, st in self.stats.items() for s in st.stalls]}

    def abandon(self):
        """Stop the writer thread without waiting for sensors (discard, or a write error)."""
        self.end_ns = self.end_ns or 0
        if self._thread.is_alive():
            self._stop_writer()

    # -- status
    def status(self) -> dict:
        now = self.recorder.clock.now_ns() if self.recorder.live else self.latest_ns
        w = self.recorder.config.rate_window_s
        with self._lock:
            streams = {n: {"rate": st.measured_rate(now, w), "expected": st.rate_hz, "dropped": st.dropped,
                           "frames": st.frames, "state": st.state} for n, st in self.stats.items()}
        return {"streams": streams, "bytes": self.writer.bytes_written,
                "dropped": sum(s["dropped"] for s in streams.values())}


# ---------------------------------------------------------------- the session's sensor threads

class Recorder:
    """Runs one thread per sensor for the whole session and routes frames to the episode being recorded."""

    def __init__(self, sensors: list[Sensor], clock: Clock, live: bool, config: RecorderConfig | None = None,
                 on_notice=None, display=None):
        names = [s.name for s in sensors]
        if len(set(names)) != len(names):
            raise UserError(f"two sensors record the same stream: {', '.join(names)}")
        self.sensors, self.clock, self.live = list(sensors), clock, live
        self.config = config or RecorderConfig()
        self.encodings = codecs.choose({s.name: s.kind for s in self.sensors}, self.config.encodings)
        self.display = display   # collector.record.display: the live view, or None
        self.current: EpisodeRecording | None = None
        self.on_notice = on_notice
        self.notices: deque = deque(maxlen=4)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._sensor_loop, args=(s,), name=f"sensor-{s.name}", daemon=True)
                         for s in self.sensors]
        self._frame_rate = {s.name: self.frame_rate(s) for s in self.sensors}
        # A file size limit (ulimit -f) must fail a write with EFBIG, not kill the process with SIGXFSZ.
        if hasattr(signal, "SIGXFSZ") and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    @staticmethod
    def frame_rate(sensor: Sensor) -> float:
        """Frames per second (audio: chunks, as the sensor describes them)."""
        if sensor.kind == "audio":
            return float(sensor.describe().get("chunks_per_s", 20.0))
        return sensor.rate_hz

    def frame_rate_of(self, name: str) -> float:
        return self._frame_rate[name]

    def start(self):
        for t in self._threads:
            t.start()

    def _sensor_loop(self, sensor: Sensor):
        while not self._stop.is_set():
            try:
                frame = sensor.read()
            except Exception as e:   # a dead device: reported, the episode goes on without it
                if self._stop.is_set():
                    return
                rec = self.current
                if rec is not None:
                    rec.sensor_failed(sensor, e)
                self.notice(f"sensor {sensor.name} died: {type(e).__name__}: {e}")
                return
            rec = self.current
            if rec is not None:
                rec.offer(sensor, frame)

    def begin(self, writer: EpisodeWriter, start_ns: int) -> EpisodeRecording:
        rec = EpisodeRecording(self, writer, start_ns)
        for s, t in zip(self.sensors, self._threads):
            if self._threads and not t.is_alive() and t.ident is not None:
                rec.stats[s.name].error = "sensor thread ended (died in an earlier episode)"
        self.current = rec
        return rec

    def end(self):
        self.current = None

    def notice(self, text: str):
        self.notices.append(text)
        if self.on_notice:
            self.on_notice(text)

    def close(self):
        self._stop.set()
        for s in self.sensors:
            try:
                s.disconnect()
            except Exception:
                pass
        for t in self._threads:
            t.join(timeout=1.0)


# ---------------------------------------------------------------- a recording session: robot + sensors + dataset

class Session:
    """Everything one `msbot collect` run shares: the dataset, task, robot, sensors, clock and recorder."""

    def __init__(self, ds, spec, params: dict, robot: Robot, operator: str, teleop: str,
                 extra_sensors: list[Sensor] = (), max_seconds: float = MAX_EPISODE_S,
                 config: RecorderConfig | None = None, on_notice=None, meta: dict | None = None,
                 check_space: bool = True, display=None):
        self.ds, self.spec, self.params, self.robot = ds, spec, params, robot
        self.operator, self.teleop, self.max_seconds = operator, teleop, max_seconds
        self.meta = meta or {}
        self.clock = Clock()
        self.sensors = list(robot.sensors()) + list(extra_sensors)
        # a bad --encode is one line before any device is touched
        self.encodings = codecs.choose({s.name: s.kind for s in self.sensors}, (config or RecorderConfig()).encodings)
        try:
            robot.connect(self.clock)
            for s in extra_sensors:
                s.connect(self.clock)
            if check_space:
                check_disk(ds.episodes_dir, self.sensors, max_seconds, spec.control_hz, self.encodings)
        except BaseException:
            for s in extra_sensors:
                try:
                    s.disconnect()
                except Exception:
                    pass
            robot.disconnect()
            raise
        self.display = display
        self.recorder = Recorder(self.sensors, self.clock, robot.realtime, config, on_notice, display)
        self.recorder.start()

    def sensor_meta(self) -> dict:
        return {s.name: {"kind": s.kind, **s.describe(),
                         **({"encoding": str(self.encodings[s.name])} if s.name in self.encodings else {})}
                for s in self.sensors}

    def begin(self, seed: int = 0, **meta) -> "Take":
        episode_id, path = self.ds.new_episode_path(self.spec.name)
        info = {"teleop": self.teleop, "seed": seed, "robot_info": self.robot.describe(), **self.meta, **meta}
        try:
            writer = EpisodeWriter(path, episode_meta(self.spec, self.params, episode_id, self.operator,
                                                      self.robot.name, self.sensor_meta(), **info))
        except OSError as e:
            raise disk_error(path, e) from None
        start_ns = self.clock.now_ns()
        rec = self.recorder.begin(writer, start_ns)
        try:
            self.robot.reset(seed, start_ns)
        except BaseException:
            rec.abandon()
            self.recorder.end()
            writer.discard()
            raise
        return Take(self, writer, rec, episode_id, start_ns)

    def close(self):
        try:
            self.recorder.close()
        finally:
            self.robot.disconnect()   # the display (if any) belongs to whoever opened it: it may serve several

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Take:
    """One attempt at an episode: step it, then save() it (registered) or discard() it (re-record)."""

    def __init__(self, session: Session, writer: EpisodeWriter, rec: EpisodeRecording, episode_id: str,
                 start_ns: int):
        self.session, self.writer, self.rec = session, writer, rec
        self.episode_id, self.start_ns = episode_id, start_ns
        self.steps = 0
        self.last_t_ns = start_ns
        self.last_info: dict = {}
        self.done = False

    @property
    def elapsed_s(self) -> float:
        return (self.last_t_ns - self.start_ns) / 1e9

    def check(self):
        if self.rec.error:
            self.rec.abandon()
            self.session.recorder.end()
            raise disk_error(self.writer.path, self.rec.error)

    def step(self, action) -> StepResult:
        """Apply one of the spec's actions and record it (with the simulator's truth, when there is one)."""
        self.check()
        try:
            result = self.session.robot.step(action.move())
        except DeviceError as e:   # the robot failed mid-take (connection lost, controller error): keep the take
            saved = self.interrupted(reason=str(e))
            raise DeviceError(f"{e}; the take so far ({self.steps} steps) was saved as {saved}" if saved else
                              f"{e}; the unfinished take stays as {self.writer.path.name}.partial (msbot recover)") \
                from None
        for text in result.info.get("log", ()):   # device warnings: on /log and the status line
            self.rec.log(text, result.t_ns)
            self.session.recorder.notice(text)
        stamp = result.t_ns - self.start_ns
        self.rec.control("action", result.t_ns, {"step": self.steps, "action": action.id, "name": action.name,
                                                 "key": action.key, "move": action.move()}, stamp)
        truth = result.info.get("truth")
        if truth is not None:
            self.rec.control("truth", result.t_ns, {
                "step": self.steps, "stage": int(truth.get("stage", 0)),
                "events": [list(e) for e in truth.get("events", [])],
                "state": {k: jsonable(v) for k, v in truth.items() if k not in ("stage", "events")}}, stamp)
        self.steps += 1
        self.last_t_ns, self.last_info = result.t_ns, result.info
        self.done = result.done or self.elapsed_s >= self.session.max_seconds
        return result

    def save(self, status: str | None = None, **extra):
        """Finish the file (every sensor's frames up to now), give it its final name and register it."""
        s = self.session
        s.robot.end_episode()
        end_ns = max(self.last_t_ns + int(1e9 / s.spec.control_hz), s.clock.now_ns() if s.robot.realtime else 0)
        try:
            recording = self.rec.finish(end_ns, s.recorder.config.end_wait_s if s.robot.realtime else None)
        finally:
            s.recorder.end()
        if status:
            recording["status"] = status if not recording["stalled"] else f"{status}-with-stalls"
        recording.update(steps=self.steps, **extra)
        try:
            path = self.writer.close(recording)
        except OSError as e:
            raise disk_error(self.writer.path, e) from None
        row = s.ds.register(path)
        store_flags(s.ds, row)   # never raises: the episode is registered; missing flags come with ensure_quality
        return row

    def discard(self):
        s = self.session
        s.robot.end_episode()
        self.rec.abandon()
        s.recorder.end()
        self.writer.discard()

    def interrupted(self, reason: str | None = None) -> str | None:
        """Ctrl-C or a failure (a device's, or unexpected): keep what was recorded, marked, without waiting long.
        Returns the saved episode's id (None: the .partial file stays for msbot recover)."""
        s = self.session
        try:
            try:
                s.robot.end_episode()
            except Exception:
                pass   # a robot that just failed may fail again here: the file matters more
            if reason:
                self.rec.log(reason, max(self.last_t_ns, s.clock.now_ns() if s.robot.realtime else 0), LOG_ERROR)
            end_ns = self.last_t_ns + int(1e9 / s.spec.control_hz)
            recording = self.rec.finish(end_ns, 0.5)
            recording.update(status="interrupted", steps=self.steps, **({"reason": reason} if reason else {}))
            s.recorder.end()
            row = s.ds.register(self.writer.close(recording))
            store_flags(s.ds, row)
            return row.id
        except UserError:
            raise
        except Exception:
            return None


def jsonable(v):
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    return v
