"""A stand-in xArm controller on a local address that speaks the controller's TCP protocol, so xArm-Python-SDK (and
with it the xarm backend) runs its own code with no arm attached: `msbot fake-xarm`, then `msbot collect --robot
xarm --xarm-ip 127.0.0.1`.

Written from the SDK's client side (xarm/core/comm/socket_port.py, xarm/core/wrapper/uxbus_cmd_tcp.py,
uxbus_cmd.py, xarm/x3/base.py's report parser):

    control socket, port 502: request  [transaction u16][protocol u16][length u16 = 1 + len(params)][register u8]
                                       [params]                                                  (big endian)
                              response [transaction u16][protocol u16][length u16 = 2 + len(data)][register u8]
                                       [status u8][data]; status bits 0x40 error, 0x20 warning, 0x10 not ready
                                       to move, 0x08 command refused; floats are little-endian fp32
    report socket, port 30002 ("rich"): every 200 ms a 245-byte frame [length u32][state | mode << 4][cmdnum u16]
                                       [7 joint fp32][6 pose fp32: mm, rad][7 torque fp32][brakes][enables]
                                       [error code][warning code] ... (offsets in _report)

Only what the backend uses is modelled: version, clean_error, motion_enable, set_mode, set_state, get_state,
get_err_warn_code, relative moves, get_position; any other register is acknowledged with no data. The arm it moves
is a point that reaches each commanded pose at once, or the simulator's gripper (`scene=`): then the pymunk scene
steps at the control rate in wall-clock time, as a real arm moves whether or not anyone asks.

Faults a lab sees, to test against: raise_error / raise_warning (codes from the SDK's own tables), refuse (the next
command of a register is answered "refused"), latency_s (a slow controller), drop() (the cable pulled).
"""
from __future__ import annotations

import math
import socket
import struct
import threading
import time

CONTROL_PORT, REPORT_PORT = 502, 30002          # the SDK's XCONF.SocketConf: fixed ports, no way to choose others
REPORT_HZ = 5.0                                 # the controller's normal/rich report rate
REPORT_SIZE = 245
VERSION = "6,6,XF1304FAKE01,AC1303FAKE01,v2.5.5"   # axis, type, arm SN, control box SN, firmware (>= 1.11.100:
                                                   # the SDK sends relative moves as MOVE_RELATIVE)
# registers (XCONF.UxbusReg)
GET_VERSION, GET_ROBOT_SN, MOTION_EN, SET_STATE, GET_STATE, GET_CMDNUM, GET_ERROR, CLEAN_ERR, CLEAN_WAR, SET_MODE = (
    1, 2, 11, 12, 13, 14, 15, 16, 17, 19)
GET_TCP_POSE, GET_JOINT_POS, MOVE_RELATIVE = 41, 42, 83
# xArm states: 1 moving, 2 ready (idle), 3 paused, 4 stopped
MOVING, READY, STOPPED = 1, 2, 4


class PointArm:
    """The simplest arm: each relative move lands at once. Pose in mm and rad, as the controller reports it."""

    def __init__(self, pose=(200.0, 0.0, 150.0, math.pi, 0.0, 0.0)):
        self._pose = list(pose)

    def pose(self) -> list[float]:
        return list(self._pose)

    def move(self, delta: list[float]):
        self._pose = [p + d for p, d in zip(self._pose, delta)]

    def tick(self):
        pass


class SimArm:
    """The simulator's gripper as the arm: moves accumulate and the scene steps once per control period with them
    (x, y, z in mm; yaw is the task's phi). Physics only: the scene renders no camera."""

    def __init__(self, task: str = "pouring", seed: int = 0, **params):
        import sim
        self.env = sim.make(task, sensors={"enabled": ("pose",)}, **params)
        self.env.reset(seed)
        self.pending = [0.0, 0.0, 0.0, 0.0]
        self.lock = threading.Lock()
        self._pose = self._read()

    def _read(self) -> list[float]:
        x, y, z, phi = self.env.render("pose")
        return [x * 1000, y * 1000, z * 1000, math.pi, 0.0, phi]

    def pose(self) -> list[float]:
        with self.lock:
            return list(self._pose)

    def move(self, delta):
        with self.lock:
            for i, d in zip(range(4), (delta[0], delta[1], delta[2], delta[5])):
                self.pending[i] += d

    def tick(self):
        with self.lock:
            dx, dy, dz, dphi = self.pending
            self.pending = [0.0, 0.0, 0.0, 0.0]
        _, _, terminated, truncated, _ = self.env.step([dx / 1000, dy / 1000, dz / 1000, dphi])
        if terminated or truncated:
            self.env.reset(0)
        with self.lock:
            self._pose = self._read()


class FakeXArm:
    """The controller: serves the control and report sockets on `host` until close()."""

    def __init__(self, host: str = "127.0.0.1", arm=None, latency_s: float = 0.0,
                 control_port: int = CONTROL_PORT, report_port: int = REPORT_PORT):
        self.host, self.arm, self.latency_s = host, arm or PointArm(), latency_s
        self.state, self.mode, self.enabled = STOPPED, 0, False
        self.error_code = self.warn_code = 0
        self.sticky_error = False          # an E-stop: clean_error does not clear it
        self.refused: dict[int, int] = {}  # register -> how many of its next commands are refused
        self.commands: list[tuple[int, bytes]] = []   # every request received (register, params), for tests
        self.lock = threading.Lock()
        self._clients: list[socket.socket] = []
        self._stop = threading.Event()
        self._listeners = [self._listen(control_port), self._listen(report_port)]
        self._threads = [threading.Thread(target=self._accept, args=(self._listeners[0], self._serve), daemon=True),
                         threading.Thread(target=self._accept, args=(self._listeners[1], self._report), daemon=True),
                         threading.Thread(target=self._motion, daemon=True)]
        for t in self._threads:
            t.start()

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.settimeout(0.2)                  # explicit: the SDK sets a process-wide default timeout of 1 s
        try:
            s.bind((self.host, port))
        except PermissionError:
            s.close()
            raise PermissionError(f"fake xArm: port {port} on {self.host} needs root (the SDK always connects to "
                                  f"502), or: sysctl net.ipv4.ip_unprivileged_port_start=0") from None
        except OSError as e:
            s.close()
            raise OSError(f"fake xArm: cannot listen on {self.host}:{port} ({e.strerror})") from None
        s.listen(4)
        return s

    # ---------------------------------------------------------------- faults
    def raise_error(self, code: int, sticky: bool = False):
        """The controller reports an error: the arm stops and refuses moves until the error is cleaned."""
        with self.lock:
            self.error_code, self.sticky_error, self.state = code, sticky, STOPPED

    def raise_warning(self, code: int):
        with self.lock:
            self.warn_code = code

    def refuse(self, register: int = MOVE_RELATIVE, times: int = 1):
        with self.lock:
            self.refused[register] = self.refused.get(register, 0) + times

    def drop(self):
        """The connection is gone (cable pulled, controller off): every socket closes, nothing answers."""
        self._stop.set()
        for s in self._listeners + self._clients:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    close = drop

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- sockets
    def _accept(self, listener: socket.socket, handler):
        while not self._stop.is_set():
            try:
                conn, _ = listener.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                return
            conn.settimeout(None)
            self._clients.append(conn)
            threading.Thread(target=handler, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket):
        buf = b""
        try:
            while not self._stop.is_set():
                data = conn.recv(1024)
                if not data:
                    return
                buf += data
                while len(buf) >= 6 and len(buf) >= 6 + (length := struct.unpack(">H", buf[4:6])[0]):
                    frame, buf = buf[:6 + length], buf[6 + length:]
                    reply = self._answer(frame)
                    if self.latency_s:
                        time.sleep(self.latency_s)
                    if self._stop.is_set():
                        return
                    conn.sendall(reply)
        except OSError:
            return

    def _answer(self, frame: bytes) -> bytes:
        trans, proto, _ = struct.unpack(">HHH", frame[:6])
        register, params = frame[6], frame[7:]
        with self.lock:
            self.commands.append((register, params))
            refused = self.refused.get(register, 0) > 0
            if refused:
                self.refused[register] -= 1
            data = b"" if refused else self._execute(register, params)
            status = ((0x40 if self.error_code else 0) | (0x20 if self.warn_code else 0)
                      | (0x10 if self.state >= STOPPED else 0) | (0x08 if refused else 0))
        return struct.pack(">HHHBB", trans, proto, 2 + len(data), register, status) + data

    def _execute(self, register: int, params: bytes) -> bytes:
        """Apply one command (under the lock); the reply's data."""
        if register in (GET_VERSION, GET_ROBOT_SN):
            text = VERSION if register == GET_VERSION else "XF1304FAKE01\0AC1303FAKE01"
            return text.encode().ljust(40, b"\0")
        if register == CLEAN_ERR:
            if not self.sticky_error:
                self.error_code = 0
        elif register == CLEAN_WAR:
            self.warn_code = 0
        elif register == MOTION_EN:
            self.enabled = bool(params[1])
            if not self.enabled:
                self.state = STOPPED
        elif register == SET_MODE:
            self.mode = params[0]
        elif register == SET_STATE:
            wanted = params[0]
            if wanted == 0 and self.enabled and not self.error_code:
                self.state = READY
            elif wanted in (3, 4):
                self.state = wanted
        elif register == GET_STATE:
            return bytes([self.state])
        elif register == GET_ERROR:
            return bytes([self.error_code, self.warn_code])
        elif register == GET_CMDNUM:
            return struct.pack(">H", 0)
        elif register == GET_TCP_POSE:
            return struct.pack("<6f", *self.arm.pose())
        elif register == GET_JOINT_POS:
            return struct.pack("<7f", *[0.0] * 7)
        elif register == MOVE_RELATIVE:
            # 7 floats of pose (x, y, z mm; roll, pitch, yaw rad; unused), speed, acc, time, radius, then 2 flags
            delta = struct.unpack("<7f", params[:28])
            if not self.error_code and self.state in (READY, MOVING):
                self.arm.move(list(delta[:6]))
                self.state = MOVING
        return b""

    def _report(self, conn: socket.socket):
        period = 1.0 / REPORT_HZ
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                conn.sendall(self._report_frame())
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
        except OSError:
            return

    def _report_frame(self) -> bytes:
        with self.lock:
            state, mode, err, warn = self.state, self.mode, self.error_code, self.warn_code
            motors = 0xFF if self.enabled else 0
        f = bytearray(REPORT_SIZE)
        struct.pack_into(">I", f, 0, REPORT_SIZE)
        f[4] = (state & 0x0F) | (mode << 4)
        struct.pack_into("<6f", f, 35, *self.arm.pose())          # joints [7:35] and torques [59:87] stay zero
        f[87], f[88], f[89], f[90] = motors, motors, err, warn     # brakes released, motors enabled, codes
        f[131], f[132] = 3, 3                                      # collision / teach sensitivity (0..5)
        f[145], f[146] = 6, 6                                      # arm type, axes
        struct.pack_into("<5f", f, 181, 0.0, 0.0, 50000.0, 0.1, 1000.0)   # TCP jerk, min/max acc, min/max speed
        return bytes(f)

    def _motion(self):
        """The arm's own clock: the scene advances every control period; a move finishes within one."""
        period, next_t = 0.2, time.monotonic()
        while not self._stop.is_set():
            self.arm.tick()
            with self.lock:
                if self.state == MOVING:
                    self.state = READY
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))


def main(argv=None):
    """`msbot fake-xarm`: serve a fake controller until Ctrl-C."""
    import argparse
    p = argparse.ArgumentParser(prog="python -m collector.record.devices.xarm_fake")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--task", default="pouring")
    args = p.parse_args(argv)
    serve(args.host, args.task)


def serve(host: str, task: str | None, latency_s: float = 0.0, say=print):
    arm = SimArm(task) if task else PointArm()
    with FakeXArm(host, arm, latency_s=latency_s) as fake:
        say(f"fake xArm controller on {host} (ports {CONTROL_PORT}, {REPORT_PORT}), arm: "
            f"{'simulator ' + task if task else 'a point'}; record with: msbot collect DATASET --robot xarm "
            f"--xarm-ip {host} --teleop keyboard --sensors none; Ctrl-C stops")
        try:
            while not fake._stop.wait(1.0):
                pass
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
