"""What is attached (`msbot devices`) and whether it streams as it should (`msbot check`), before a lab records.

Every lookup says why it found nothing (package missing, no device, no PortAudio) instead of failing, so one run
shows the whole setup."""
from __future__ import annotations

import glob
import os
import threading
import time
from dataclasses import dataclass, field

from ..clock import Clock
from .base import DeviceError


# ---------------------------------------------------------------- msbot devices

def find_devices(xarm_ip: str | None = None) -> dict:
    """{"cameras": [...], "audio": [...], "xarm": {...} or None, "notes": [why a kind of device is missing]}."""
    found = {"cameras": [], "audio": [], "xarm": None, "notes": []}
    try:
        from .realsense import list_cameras
        found["cameras"] += list_cameras()
    except DeviceError as e:
        found["notes"].append(f"RealSense: {e}")
    found["cameras"] += uvc_cameras()
    if not found["cameras"]:
        found["notes"].append("no camera found (no RealSense, no /dev/video*)")
    try:
        found["audio"] = audio_inputs()
        if not found["audio"]:
            found["notes"].append("microphone: PortAudio lists no input device")
    except DeviceError as e:
        found["notes"].append(f"microphone: {e}")
    if xarm_ip:
        found["xarm"] = probe_xarm(xarm_ip)
    else:
        found["notes"].append("xArm: give --xarm-ip IP (or $MSBOT_XARM_IP) to look for the arm")
    return found


def uvc_cameras() -> list[dict]:
    """Video4Linux cameras (a GelSight Mini is one): device path, name, and the mode OpenCV opens it in."""
    out = []
    for path in sorted(glob.glob("/dev/video*"), key=lambda p: (len(p), p)):
        node = os.path.basename(path)
        try:
            with open(f"/sys/class/video4linux/{node}/name") as f:
                name = f.read().strip()
        except OSError:
            name = ""
        entry = {"kind": "uvc", "device": path, "name": name, "serial": "", "modes": []}
        import cv2
        cap = cv2.VideoCapture(path)
        if cap.isOpened():
            w, h, fps = (cap.get(p) for p in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT, cv2.CAP_PROP_FPS))
            entry["modes"] = [f"{int(w)}x{int(h)}@{fps:g}"]
            out.append(entry)
        cap.release()   # nodes that do not open are a camera's metadata nodes: not listed
    return out


def audio_inputs() -> list[dict]:
    from .base import require
    try:
        sd = require("sounddevice", "sounddevice")
    except OSError as e:      # sounddevice is installed but the PortAudio library is not
        raise DeviceError(f"PortAudio is missing ({e}; apt-get install libportaudio2)") from None
    return [{"index": i, "name": d["name"], "channels": d["max_input_channels"],
             "default_rate": d["default_samplerate"]}
            for i, d in enumerate(sd.query_devices()) if d["max_input_channels"] > 0]


def probe_xarm(ip: str) -> dict:
    """Connect through the SDK, read what the controller says about itself, disconnect (the arm does not move)."""
    import contextlib
    import io
    from .xarm import _sdk, controller_code
    try:
        wrapper = _sdk()
    except DeviceError as e:
        return {"ip": ip, "reachable": False, "why": str(e)}
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            arm = wrapper.XArmAPI(ip, is_radian=False)
        except Exception as e:
            return {"ip": ip, "reachable": False, "why": f"no controller answers ({e})"}
        try:
            code, (err, warn) = arm.get_err_warn_code()
            info = {"ip": ip, "reachable": True, "version": arm.version, "sn": arm.sn, "state": arm.state,
                    "error": controller_code(err) if err else "", "warning": controller_code(warn, "warning")
                    if warn else ""}
        finally:
            arm.disconnect()
    return info


# ---------------------------------------------------------------- msbot check

@dataclass
class StreamCheck:
    name: str
    device: str
    expected_hz: float
    unit: str = "frames"
    frames: int = 0
    units: int = 0
    dropped: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    longest_gap_s: float = 0.0
    error: str | None = None
    stamps: list = field(default_factory=list, repr=False)

    @property
    def rate_hz(self) -> float:
        """Units per second between the first frame and the last (each frame's units start at its stamp)."""
        if self.frames < 2 or self.last_ns == self.first_ns:
            return 0.0
        return (self.units - self._last_units) / ((self.last_ns - self.first_ns) / 1e9)

    _last_units: int = 0

    @property
    def ok(self) -> bool:
        return self.error is None and self.frames > 0

    def as_dict(self) -> dict:
        return {"stream": self.name, "device": self.device, "frames": self.frames, "rate_hz": round(self.rate_hz, 2),
                "expected_hz": self.expected_hz, "unit": self.unit, "dropped": self.dropped,
                "longest_gap_s": round(self.longest_gap_s, 3), "error": self.error}


def check_streams(sensors, clock: Clock, seconds: float) -> list[StreamCheck]:
    """Read every (connected) sensor in its own thread for `seconds`: frames, measured rate, device drops (gaps in
    the frame counter), the longest gap between frames and the error that ended a stream."""
    checks = [StreamCheck(s.name, s.describe().get("device", ""), s.rate_hz, "samples" if s.kind == "audio"
                          else "frames") for s in sensors]
    deadline = time.monotonic() + seconds

    def run(sensor, c: StreamCheck):
        last_seq = None
        while time.monotonic() < deadline:
            try:
                frame = sensor.read()
            except Exception as e:   # a device that fails is the finding, not a crash
                c.error = str(e) if isinstance(e, DeviceError) else f"{type(e).__name__}: {e}"
                return
            if frame.end:
                continue
            if frame.seq is not None and last_seq is not None and frame.seq > last_seq + 1:
                c.dropped += frame.seq - last_seq - 1
            last_seq = frame.seq
            n = len(frame.value) if sensor.kind == "audio" else 1
            if c.last_ns is not None:
                c.longest_gap_s = max(c.longest_gap_s, (frame.t_ns - c.last_ns) / 1e9)
            c.first_ns = frame.t_ns if c.first_ns is None else c.first_ns
            c.last_ns = frame.t_ns
            c.frames += 1
            c.units += n
            c._last_units = n
            c.stamps.append(frame.t_ns)

    threads = [threading.Thread(target=run, args=(s, c), daemon=True) for s, c in zip(sensors, checks)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=seconds + 5)
    for c in checks:
        if c.error is None and c.frames == 0:
            c.error = f"no frame in {seconds:g} s"
    return checks
