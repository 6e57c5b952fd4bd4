"""A microphone through sounddevice: mono int16 at 44.1 kHz in 50 ms chunks, stamped at the chunk's first sample."""
from __future__ import annotations

import queue

from ..clock import Clock
from .base import DeviceError, Frame, next_frame, require


class Microphone:
    name, kind = "audio", "audio"

    def __init__(self, device=None, rate_hz: int = 44100, chunk: int = 2205):
        self.device = int(device) if device is not None and str(device).isdigit() else device
        self.rate_hz, self.chunk = float(rate_hz), chunk
        self._chunks: queue.Queue = queue.Queue(maxsize=int(2 * rate_hz / chunk))
        self.stream = None
        self.n = 0

    def connect(self, clock: Clock):
        try:
            sd = require("sounddevice", "sounddevice")
        except OSError as e:          # the package is there, the PortAudio library is not
            raise DeviceError(f"microphone: PortAudio is missing ({e}; apt-get install libportaudio2)") from None
        self.clock = clock
        if not any(d["max_input_channels"] > 0 for d in sd.query_devices()):
            raise DeviceError("microphone: PortAudio lists no audio input on this machine (plugged in? "
                              "python -m sounddevice lists the devices)")
        try:
            sd.check_input_settings(device=self.device, channels=1, dtype="int16", samplerate=self.rate_hz)
            self.stream = sd.InputStream(device=self.device, channels=1, dtype="int16", samplerate=self.rate_hz,
                                         blocksize=self.chunk, callback=self._callback)
            self.stream.start()
        except (ValueError, sd.PortAudioError) as e:
            raise DeviceError(f"microphone {self.device if self.device is not None else '(default)'}: {e} "
                              "(see --mic-device; python -m sounddevice lists the devices)") from None

    def _callback(self, indata, frames, time_info, status):
        t = self.clock.now_ns() - int(frames * 1e9 / self.rate_hz)
        self.n += 2 if status.input_overflow else 1     # an overflow lost at least a chunk: a gap in seq
        try:
            self._chunks.put_nowait(Frame(indata[:, 0].copy(), t, seq=self.n))
        except queue.Full:
            pass

    def read(self) -> Frame:
        return next_frame(self._chunks, "microphone: no audio")

    def disconnect(self):
        if self.stream is not None:
            self.stream.stop()
            self.stream.close()

    def describe(self) -> dict:
        return {"rate_hz": self.rate_hz, "chunks_per_s": self.rate_hz / self.chunk, "shape": [self.chunk],
                "device": f"microphone {self.device if self.device is not None else 'default'}"}
