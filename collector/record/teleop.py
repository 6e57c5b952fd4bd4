"""Keyboard teleoperation in a plain terminal (works over SSH): `msbot collect --teleop keyboard`.

The terminal is put in cbreak mode and a thread reads stdin byte by byte, turning escape sequences into key names
(a lone Esc is told apart from an arrow key's sequence by a short timeout). At the control rate the last motion
key seen within the last tick is the action; no key means hold — with the terminal's key repeat, holding a key
repeats its action, as pynput did in the paper's setup. Episode keys act at once:

    Enter / n        save the take and get ready for the next episode
    Backspace / r    discard the take and get ready to record it again
    q / Esc          save the take (if it has any step) and stop
    Ctrl-C, hang-up  finish the take's file, marked "interrupted", keep it and stop

Between takes the recorder waits for Enter/n, so the scene can be reset; q stops there.
"""
from __future__ import annotations

import os
import select
import shutil
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

from ..errors import UserError
from .display import open_display
from .recorder import RecorderConfig, Session, human_bytes

ESCAPE_TIMEOUT_S = 0.05        # a lone Esc: no further byte of a sequence within this time
SEQUENCES = {
    b"\x1b[A": "up", b"\x1b[B": "down", b"\x1b[C": "right", b"\x1b[D": "left",
    b"\x1bOA": "up", b"\x1bOB": "down", b"\x1bOC": "right", b"\x1bOD": "left",
    b"\x1b[H": "home", b"\x1b[F": "end", b"\x1bOH": "home", b"\x1bOF": "end",
    b"\x1b[1~": "home", b"\x1b[4~": "end", b"\x1b[5~": "pageup", b"\x1b[6~": "pagedown",
}
SINGLE = {b"\r": "enter", b"\n": "enter", b"\x7f": "backspace", b"\x08": "backspace", b" ": "space", b"\t": "tab"}
CONTROL_KEYS = {"enter": "save", "n": "save", "backspace": "discard", "r": "discard", "q": "stop", "esc": "stop"}


class KeyParser:
    """Bytes from a terminal -> key names. feed() returns the keys complete so far; a pending lone ESC becomes
    "esc" when flush() is called after ESCAPE_TIMEOUT_S without more bytes."""

    def __init__(self):
        self.buf = b""

    def feed(self, data: bytes) -> list[str]:
        self.buf += data
        keys = []
        while self.buf:
            b = self.buf
            if b[:1] != b"\x1b":
                ch = b[:1]
                self.buf = b[1:]
                if ch in SINGLE:
                    keys.append(SINGLE[ch])
                elif 32 < ch[0] < 127:
                    keys.append(ch.decode().lower())
                continue
            if len(b) == 1:
                break                                  # lone ESC so far: wait for more, or flush()
            match = next((s for s in SEQUENCES if b.startswith(s)), None)
            if match:
                keys.append(SEQUENCES[match])
                self.buf = b[len(match):]
                continue
            if any(s.startswith(b) for s in SEQUENCES):
                break                                  # an incomplete known sequence
            if b[1:2] in (b"[", b"O"):                 # an unknown CSI/SS3 sequence: skip it whole
                end = next((i for i in range(2, len(b)) if 0x40 <= b[i] <= 0x7e), None)
                if end is None:
                    break
                self.buf = b[end + 1:]
                continue
            keys.append("esc")                         # ESC followed by an ordinary byte
            self.buf = b[1:]
        return keys

    def flush(self) -> list[str]:
        """The timeout passed: a pending ESC (or an incomplete sequence) is a press of Esc."""
        if self.buf.startswith(b"\x1b"):
            self.buf = b""
            return ["esc"]
        return []


class KeyReader:
    """Reads keys from a terminal in cbreak mode on a thread; restores the terminal on exit."""

    def __init__(self, fd: int | None = None):
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.events: deque = deque()          # (monotonic seconds, key name)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._saved = None

    def __enter__(self):
        import termios
        import tty
        if not os.isatty(self.fd):
            raise UserError("--teleop keyboard needs a terminal on stdin (run it in a terminal, or ssh -t)")
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)                # keys arrive at once, unechoed; Ctrl-C still raises SIGINT
        self._thread = threading.Thread(target=self._loop, name="keyboard", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        import termios
        self._stop.set()
        self._thread.join(timeout=0.5)
        try:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        except (OSError, termios.error):
            pass                              # the terminal is gone (hang-up)

    def _loop(self):
        parser = KeyParser()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.fd], [], [], ESCAPE_TIMEOUT_S if parser.buf else 0.1)
                keys = parser.feed(os.read(self.fd, 64)) if ready else parser.flush()
            except OSError:
                return                        # the terminal went away
            if keys:
                now = time.monotonic()
                with self._lock:
                    self.events.extend((now, k) for k in keys)

    def take_control(self) -> str | None:
        """The first pending episode key's meaning ("save", "discard", "stop"), removing it; None if none."""
        with self._lock:
            for i, (_, k) in enumerate(self.events):
                if k in CONTROL_KEYS:
                    del self.events[i]
                    return CONTROL_KEYS[k]
        return None

    def motion_key(self, since: float) -> str | None:
        """The last non-control key seen after `since` (monotonic seconds); older events are forgotten."""
        with self._lock:
            keys = [k for t, k in self.events if t > since and k not in CONTROL_KEYS]
            self.events = deque(e for e in self.events if e[1] in CONTROL_KEYS)
        return keys[-1] if keys else None

    def clear(self):
        with self._lock:
            self.events.clear()


# ---------------------------------------------------------------- the screen

ARROWS = {"left": "←", "right": "→", "up": "↑", "down": "↓"}


@dataclass
class Screen:
    """A few status lines redrawn in place with plain ANSI codes (any terminal, over SSH too)."""
    out: object = None
    lines: int = 0

    def __post_init__(self):
        self.out = self.out or sys.stdout
        enc = (getattr(self.out, "encoding", "") or "").lower()
        self.unicode = "utf" in enc

    def key_label(self, key: str) -> str:
        return ARROWS.get(key, key) if self.unicode else key

    def _write(self, text: str):
        try:
            self.out.write(text)
            self.out.flush()
        except (OSError, ValueError):
            pass                              # the terminal hung up: recording goes on until the signal lands

    def draw(self, lines: list[str]):
        width = max(20, shutil.get_terminal_size((100, 24)).columns - 1)
        up = f"\x1b[{self.lines}F" if self.lines else "\r"
        body = "".join(f"\x1b[2K{_clip(line, width)}\n" for line in lines)
        self._write(up + body)
        self.lines = len(lines)

    def say(self, text: str):
        """A permanent line above the status block (saved takes, stalls, errors)."""
        up = f"\x1b[{self.lines}F" if self.lines else ""
        self._write(f"{up}\x1b[J{text}\n")
        self.lines = 0


def _clip(line: str, width: int) -> str:
    """Clip to the terminal width, not counting ANSI colour codes."""
    out, n, i = [], 0, 0
    while i < len(line) and n < width:
        if line[i] == "\x1b":
            j = line.index("m", i) + 1
            out.append(line[i:j])
            i = j
            continue
        out.append(line[i])
        n += 1
        i += 1
    return "".join(out) + "\x1b[0m"


def _rate(v: float, unit_hz: float) -> str:
    return f"{v / 1000:.1f}/{unit_hz / 1000:.1f} kHz" if unit_hz >= 1000 else f"{v:.1f}/{unit_hz:g} Hz"


def status_lines(screen: Screen, spec, session: Session, take, k: int, n: int, state: str, action=None) -> list[str]:
    free = shutil.disk_usage(session.ds.episodes_dir).free
    keys = "  ".join(f"{screen.key_label(a.key)} {a.name}" for a in spec.actions if a.key)
    help_line = (f"keys: {keys}  (none: {spec.hold.name}) | Enter/n save+next | Backspace/r discard+redo | "
                 f"q/Esc save+stop | Ctrl-C keep+quit")
    view = [session.display.describe()] if session.display is not None else []
    if take is None:
        return [f"\x1b[1m{spec.name}\x1b[0m  episode {k} of {n}  \x1b[33mready\x1b[0m: reset the scene, then "
                f"Enter/n to start recording, q/Esc to stop    free {human_bytes(free)}", help_line, *view]
    st = take.rec.status()
    streams = []
    for name, s in st["streams"].items():
        flag = {"ok": "", "stalled": " \x1b[33mSTALLED\x1b[0m", "dead": " \x1b[31mDEAD\x1b[0m"}[s["state"]]
        low = s["state"] == "ok" and s["expected"] and take.elapsed_s > 2 and s["rate"] < 0.8 * s["expected"]
        rate = _rate(s["rate"], s["expected"])
        streams.append(f"{name} {chr(27) + '[33m' + rate + chr(27) + '[0m' if low else rate}{flag}")
    dropped = f"\x1b[31mdropped {st['dropped']}\x1b[0m" if st["dropped"] else "dropped 0"
    act = action.name if action is not None else "-"
    return [f"\x1b[1m{spec.name}\x1b[0m  episode {k} of {n}  \x1b[31m● REC\x1b[0m {take.elapsed_s:5.1f} s  "
            f"step {take.steps}  action {act:<6}  written {human_bytes(st['bytes'])}  free {human_bytes(free)}",
            "  " + "  ".join(streams) + f"   {dropped}", help_line, *view]


# ---------------------------------------------------------------- the session

def open_robot(spec, params, args, realtime: bool = True):
    """The robot named by --robot and the sensors it needs beside it."""
    if args.robot == "sim":
        from .devices.sim import SimRobot
        return SimRobot(spec, params, realtime=realtime), []
    if args.robot == "synthetic":
        from .devices.synthetic import SyntheticRobot
        return SyntheticRobot(spec, realtime=realtime), []
    from .devices import open_hardware
    return open_hardware(spec, args)


def record_keyboard(ds, spec, params, args):
    """Record args.episodes episodes by keyboard teleoperation; returns the saved catalog rows."""
    if not sys.stdin.isatty():
        raise UserError("--teleop keyboard needs a terminal on stdin (run it in a terminal, or ssh -t)")
    screen = Screen()
    display = open_display(getattr(args, "display", None) or "foxglove", spec,
                           port=getattr(args, "display_port", 8765))
    try:
        return _record_keyboard(ds, spec, params, args, screen, display)
    finally:
        if display is not None:
            display.close()


def _record_keyboard(ds, spec, params, args, screen, display):
    robot, sensors = open_robot(spec, params, args)
    session = Session(ds, spec, params, robot, args.operator, "keyboard", extra_sensors=sensors,
                      max_seconds=args.max_seconds, config=RecorderConfig(encodings=getattr(args, "encodings", {})),
                      display=display, on_notice=lambda text: screen.say(f"\x1b[33m{text}\x1b[0m"))
    saved = []
    # A hang-up (SSH dropped) or a polite kill finishes the take like Ctrl-C does. Ctrl-C itself is armed here too,
    # as the status line promises "Ctrl-C keep+quit": a launcher may have left SIGINT ignored (a non-interactive
    # shell's background job does), and an ignored disposition survives exec.
    previous = {s: signal.signal(s, _interrupt) for s in (signal.SIGHUP, signal.SIGTERM)}
    previous[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with session, KeyReader() as keys:
            screen.say(f"recording {spec.name} with {robot.name} into {ds.root}; streams: "
                       f"{', '.join(s.name for s in session.sensors)}")
            take_no = 0
            while len(saved) < args.episodes:
                k = len(saved) + 1
                if _wait_ready(screen, keys, spec, session, k, args.episodes) == "stop":
                    break
                take = session.begin(seed=args.seed + take_no)
                take_no += 1
                outcome = _drive(screen, keys, spec, session, take, k, args.episodes)
                if outcome == "discard" or (outcome == "stop" and take.steps == 0):
                    take.discard()
                    screen.say(f"take of episode {k} discarded")
                else:
                    row = take.save(**({"ended_by": outcome} if outcome in ("max-length", "done") else {}))
                    saved.append(row)
                    screen.say(f"saved episode {k} of {args.episodes}: {row.id}  {row.n_steps} steps, "
                               f"{row.duration_s:.1f} s, {row.recording_status}")
                if outcome == "stop":
                    break
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    print(f"{len(saved)} episode(s) saved in {ds.root}")
    return saved


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _wait_ready(screen, keys, spec, session, k, n) -> str:
    keys.clear()
    while True:
        control = keys.take_control()
        if control in ("save", "stop"):
            return "start" if control == "save" else "stop"
        screen.draw(status_lines(screen, spec, session, None, k, n, "ready"))
        time.sleep(0.1)


def _drive(screen, keys, spec, session, take, k, n) -> str:
    """Run one take at the control rate until an episode key, the episode's end or its length limit."""
    period_ns = int(1e9 / spec.control_hz)
    key_map = spec.key_map()
    clock = session.clock
    origin = take.start_ns                 # tick k is due at origin + k periods
    last_tick = time.monotonic() - period_ns / 1e9
    action = None
    next_draw = 0.0
    try:
        while True:
            due = origin + take.steps * period_ns
            while clock.now_ns() < due:
                control = keys.take_control()
                if control:
                    return control
                if time.monotonic() >= next_draw:
                    screen.draw(status_lines(screen, spec, session, take, k, n, "rec", action))
                    next_draw = time.monotonic() + 0.2
                time.sleep(min(0.01, max(0.0, (due - clock.now_ns()) / 1e9)))
            control = keys.take_control()
            if control:
                return control
            now = time.monotonic()
            key = keys.motion_key(last_tick)
            last_tick = now
            action = key_map.get(key, spec.hold)
            result = take.step(action)
            if result.done:
                return "done"
            if take.elapsed_s + period_ns / 1e9 > session.max_seconds:
                screen.say(f"episode {k} reached --max-seconds {session.max_seconds:g}")
                return "max-length"
            behind = clock.now_ns() - (origin + take.steps * period_ns)
            if behind > period_ns:      # fell behind (a slow move): skip ahead rather than burst
                origin += behind - behind % period_ns
    except KeyboardInterrupt:
        screen.say("interrupted: finishing the current take's file")
        take.interrupted()
        raise
