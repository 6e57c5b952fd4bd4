"""The live view while recording (`msbot collect --display foxglove`): every stream of the take as it is captured,
served on loopback by foxglove-sdk's WebSocket server, which the Foxglove app (or any client of the Foxglove
WebSocket protocol) connects to.

    /rgb, /tactile          the recorded messages themselves (h264 video or JPEG): nothing is encoded twice
    /depth/colour           depth colour-mapped (TURBO over the first frame's range), downscaled, JPEG, <= depth_hz
    /audio/level            {"rms", "dbfs"} per audio chunk
    /pose                   the recorded foxglove.PoseInFrame
    /action, /stage         the action of each step; the stage so far (the simulator's, where it reports one)

The display never slows recording: the recorder's threads hand each frame over with a non-blocking put, and when
the display's queue is full the frame is dropped for the display (counted), never for the file. A video stream that
lost a frame for the display waits for its next keyframe (a P-frame without its reference would show garbage).
Channels cost nothing while no client is connected: frames for channels without a subscriber are skipped.
"""
from __future__ import annotations

import json
import queue
import threading

import cv2
import numpy as np

from ..errors import UserError
from ..format.codecs import CODECS, Encoding, StreamEncoder, is_keyframe
from ..format.episode import DEFAULT_KINDS

DISPLAYS = ("foxglove", "none")


def _proto_schema(cls):
    import foxglove
    from mcap_protobuf.schema import build_file_descriptor_set
    return foxglove.Schema(name=cls.DESCRIPTOR.full_name, encoding="protobuf",
                           data=build_file_descriptor_set(cls).SerializeToString())


class FoxgloveDisplay:
    def __init__(self, spec, host: str = "127.0.0.1", port: int = 8765, depth_hz: float = 5.0,
                 depth_width: int = 160, queue_size: int = 256):
        try:
            import foxglove
        except ImportError:
            raise UserError("--display foxglove needs the foxglove-sdk package (pip install foxglove-sdk)") from None
        try:
            self.server = foxglove.start_server(name=f"msbot {spec.name}", host=host, port=port)
        except Exception as e:   # the port is taken (another recording's live view?): any free one will do
            try:
                self.server = foxglove.start_server(name=f"msbot {spec.name}", host=host, port=0)
            except Exception:
                raise UserError(f"--display foxglove: cannot serve on {host} ({e})") from None
        self.spec, self.host = spec, host
        self.depth_period_ns, self.depth_width = int(1e9 / depth_hz), depth_width
        self.sent = self.dropped = 0
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._channels: dict[str, object] = {}
        self._broken: set[str] = set()      # video streams waiting for a keyframe after a display drop
        self._last_depth: dict[str, int] = {}
        self._depth_range: dict[str, tuple[float, float]] = {}
        self._jpeg = StreamEncoder(Encoding("jpeg", (("quality", 80),)), depth_hz)
        self._known_channels(spec)
        self._thread = threading.Thread(target=self._loop, name="display", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.server.port}"

    def describe(self) -> str:
        return f"live view: Foxglove, open connection {self.url}"

    # -- producers (the recorder's threads): never block
    def offer(self, stream: str, kind: str, codec: str, t_ns: int, payload: bytes, value=None):
        self._put((stream, kind, codec, t_ns, payload, value))

    def control(self, stream: str, t_ns: int, obj: dict):
        if stream in ("action", "truth"):
            self._put((stream, "json", "", t_ns, None, obj))

    def _put(self, item):
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            if item[2] == "h264":
                self._broken.add(item[0])

    def _known_channels(self, spec):
        """Every channel whose schema the spec fixes exists before a client connects, so each client is told of it
        on connecting: a channel created while the server is still registering a client is never advertised to
        that client (seen under load). Colour and tactile follow when their first frame names the codec."""
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
        for m in spec.modalities:
            kind = DEFAULT_KINDS.get(m)
            if kind == "depth":
                self._channel(f"/{m}/colour", CODECS["jpeg"][1])
            elif kind == "audio":
                self._channel("/audio/level")
        self._channel("/pose", PoseInFrame)
        self._channel("/action")
        self._channel("/stage")

    # -- the display thread
    def _channel(self, topic: str, schema_cls=None):
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove
            if schema_cls is None:
                ch = foxglove.Channel(topic, message_encoding="json")
            else:
                ch = foxglove.Channel(topic, schema=_proto_schema(schema_cls), message_encoding="protobuf")
            self._channels[topic] = ch
        return ch

    def _loop(self):
        while True:
            item = self._q.get()
            if item is None:
                return
            try:
                self._show(*item)
            except Exception:   # a frame the display cannot show must never touch the recording
                self.dropped += 1

    def _show(self, stream, kind, codec, t_ns, payload, value):
        if kind == "image":
            ch = self._channel(f"/{stream}", CODECS[codec][1])
            if codec == "h264":
                if stream in self._broken:
                    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
                    msg = CompressedVideo()
                    msg.ParseFromString(payload)
                    if not is_keyframe(msg.data):
                        self.dropped += 1
                        return
                    self._broken.discard(stream)
            self._log(ch, payload, t_ns)
        elif kind == "depth":
            ch = self._channel(f"/{stream}/colour", CODECS["jpeg"][1])
            if t_ns - self._last_depth.get(stream, -1 << 62) < self.depth_period_ns or not ch.has_sinks():
                return
            self._last_depth[stream] = t_ns
            self._log(ch, self._depth_jpeg(stream, np.asarray(value), t_ns), t_ns)
        elif kind == "audio":
            pcm = np.asarray(value, np.float64) / 32768.0
            rms = float(np.sqrt(np.mean(pcm ** 2))) if pcm.size else 0.0
            self._log(self._channel("/audio/level"), json.dumps(
                {"rms": rms, "dbfs": 20 * np.log10(max(rms, 1e-6))}), t_ns)
        elif kind == "pose":
            from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
            self._log(self._channel(f"/{stream}", PoseInFrame), payload, t_ns)
        elif stream == "action":
            self._log(self._channel("/action"), json.dumps(value), t_ns)
        elif stream == "truth":
            s = int(value.get("stage", 0))
            name = self.spec.stages[s] if 0 <= s < len(self.spec.stages) else str(s)
            self._log(self._channel("/stage"), json.dumps({"step": value.get("step"), "stage": s, "name": name}),
                      t_ns)

    def _log(self, ch, data, t_ns: int):
        ch.log(data, log_time=int(t_ns))
        self.sent += 1

    def _depth_jpeg(self, stream: str, mm: np.ndarray, t_ns: int) -> bytes:
        h, w = mm.shape
        small = cv2.resize(mm, (self.depth_width, max(1, h * self.depth_width // w)), interpolation=cv2.INTER_NEAREST)
        if stream not in self._depth_range:
            valid = small[small > 0]
            lo, hi = np.percentile(valid, [2, 98]) if valid.size else (0, 1)
            self._depth_range[stream] = (float(lo), float(max(hi, lo + 1)))
        lo, hi = self._depth_range[stream]
        scaled = np.clip((small.astype(np.float32) - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
        rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
        rgb[small == 0] = 0
        return self._jpeg.encode(rgb, t_ns, stream)

    def close(self):
        self._q.put(None)
        self._thread.join(timeout=2.0)
        self.server.stop()


def open_display(kind: str, spec, host: str = "127.0.0.1", port: int = 8765):
    if kind == "none":
        return None
    if kind == "foxglove":
        return FoxgloveDisplay(spec, host, port)
    raise UserError(f"--display {kind!r}: choose one of {', '.join(DISPLAYS)}")


# ---------------------------------------------------------------- a client, to check a live view from a terminal

class LiveClient:
    """A minimal client of the Foxglove WebSocket protocol: subscribes to every channel the server advertises and
    keeps, per topic, the messages' log times and when they arrived (for latency: the recorder's clock is UNIX
    time). `python -m collector.record.display ws://127.0.0.1:8765 [SECONDS]` prints each topic's rate and delay."""

    def __init__(self, url: str, keep_payloads: bool = False):
        import time

        from websockets.sync.client import connect
        self._time = time
        self.ws = connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=5, max_size=None)
        self.keep = keep_payloads
        self.topics: dict[int, str] = {}
        self.subs: dict[int, int] = {}
        self.got: dict[str, list] = {}      # topic -> [(log time, arrival ns, payload or None)]
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        # the server counts a client from its serverInfo on: channels created before that are never advertised to it
        self._ready.wait(5)

    def _loop(self):
        import struct
        try:
            for m in self.ws:
                now = self._time.time_ns()
                if isinstance(m, str):
                    msg = json.loads(m)
                    if msg.get("op") == "serverInfo":
                        self._ready.set()
                    if msg.get("op") == "advertise":
                        subs = []
                        for ch in msg["channels"]:
                            sid = len(self.subs) + 1
                            self.topics[ch["id"]], self.subs[sid] = ch["topic"], ch["id"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif m[:1] == b"\x01":
                    sid, t = struct.unpack_from("<IQ", m, 1)
                    topic = self.topics.get(self.subs.get(sid, -1), "?")
                    with self._lock:
                        self.got.setdefault(topic, []).append((t, now, bytes(m[13:]) if self.keep else None))
        except Exception:
            return   # closed

    def summary(self) -> dict[str, dict]:
        with self._lock:
            got = {k: list(v) for k, v in self.got.items()}
        out = {}
        for topic, items in sorted(got.items()):
            delay = sorted((a - t) / 1e6 for t, a, _ in items)
            span = (items[-1][0] - items[0][0]) / 1e9 if len(items) > 1 else 0.0
            out[topic] = {"messages": len(items), "rate_hz": (len(items) - 1) / span if span > 0 else 0.0,
                          "delay_p50_ms": delay[len(delay) // 2], "delay_p95_ms": delay[int(0.95 * (len(delay) - 1))]}
        return out

    def close(self):
        self.ws.close()
        self._thread.join(timeout=2)


def _main(argv):
    import time
    url, seconds = argv[0], float(argv[1]) if len(argv) > 1 else 5.0
    client = LiveClient(url)
    time.sleep(seconds)
    client.close()
    print(json.dumps(client.summary()))


if __name__ == "__main__":
    import sys
    _main(sys.argv[1:])
