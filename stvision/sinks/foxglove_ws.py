"""Live view: the recording's channels served over the Foxglove WebSocket protocol.

:class:`FoxgloveLive` (``stvision live --foxglove [HOST:]PORT``) starts a Foxglove
WebSocket server (the ``foxglove-sdk`` package, an optional extra: ``pip install
"stvision[foxglove]"``) bound to loopback unless told otherwise, and publishes what the
MCAP recording holds: each target's state on ``/stvision/<name>`` (``stvision.TargetState``),
``/stvision-view/positions``, low-rate frames with annotations (``foxglove.CompressedImage``,
``foxglove.ImageAnnotations``) and ``/stvision-view/log`` (:mod:`stvision.sinks.foxglove_msgs`).
Foxglove (the app, or ``app.foxglove.dev``) connects to ``ws://HOST:PORT``.

The UDP datagram is sent before any of this: the sink runs after the UDP sink; with no
client subscribed a channel costs one check per frame; states go out at most ``states_hz``
times per second (60: a screen's refresh; the recording keeps every frame), without the
observation's pixel fields (the annotations show them), their JSON taking ~35 µs per target
on the pipeline's thread (the server's own I/O runs in the SDK's
threads); the images are encoded in a thread of their own. The server is a secondary sink
of the live run: a failure disables it, the feed goes on. ``benchmarks/bench_live.py``
measures the latency without and with the view.

References
----------
Foxglove WebSocket protocol, https://github.com/foxglove/ws-protocol
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

from stvision.errors import InputError, UserError
from stvision.records import Feedback, Frame, Observation
from stvision.sinks import foxglove_msgs as fx
from stvision.sinks.images import FrameImages
from stvision.sinks.mcap import STATE_SCHEMA, state_message, topic_for

__all__ = ["FoxgloveLive", "ProbeClient", "parse_host_port", "DEFAULT_PORT"]

log = logging.getLogger(__name__)

#: Foxglove's default WebSocket port.
DEFAULT_PORT = 8765


def parse_host_port(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``"8765"``, ``":8765"``, ``"HOST:8765"`` or ``"[::1]:8765"`` -> ``(host, port)``.

    Raises
    ------
    InputError
        On a malformed address or a port outside 0..65535.
    """
    t = text.strip()
    host, port_s = default_host, t
    if t.startswith("["):
        end = t.find("]")
        if end < 0 or not t[end + 1 :].startswith(":"):
            raise InputError(f"--foxglove {text!r}: expected [HOST]:PORT")
        host, port_s = t[1:end], t[end + 2 :]
    elif ":" in t:
        h, port_s = t.rsplit(":", 1)
        host = h or default_host
    try:
        port = int(port_s)
    except ValueError:
        raise InputError(f"--foxglove {text!r}: the port must be a number") from None
    if not 0 <= port <= 65535:
        raise InputError(f"--foxglove {text!r}: port {port} is out of range")
    return host, port


def _import_foxglove() -> Any:
    try:
        import foxglove
    except ImportError:
        raise UserError(
            "--foxglove needs the foxglove-sdk package: pip install 'stvision[foxglove]' "
            "(or pip install foxglove-sdk)"
        ) from None
    return foxglove


class FoxgloveLive:
    """Serve the live run's channels to Foxglove (see module docstring).

    Parameters
    ----------
    target_names : sequence of str
        Targets, one channel each.
    host, port : str, int
        Address to listen on (loopback by default; port 0: any free port, see :attr:`port`).
    images_hz : float
        Frames per second of the image channel (0: no images).
    states_hz : float
        Most frames per second whose states are sent (a person watching needs no more than
        the screen's refresh; the recording keeps every frame). 0: every frame.
    name : str
        Server name shown by Foxglove.
    """

    #: The image annotations use the observations.
    wants_observations = True

    def __init__(
        self,
        target_names: Sequence[str],
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        images_hz: float = 2.0,
        states_hz: float = 60.0,
        name: str = "stvision",
    ) -> None:
        foxglove = _import_foxglove()
        self.names = list(target_names)
        self.mono_to_log_ns = time.time_ns() - time.monotonic_ns()
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=int(port), context=self._ctx
            )
        except Exception as exc:  # the SDK raises its own error types
            raise UserError(f"--foxglove {host}:{port}: cannot listen there ({exc})") from None
        self.host = host
        self.port = int(self._server.port)
        chan = foxglove.Channel
        self._states = {
            n: chan(topic_for(n), schema=STATE_SCHEMA, context=self._ctx) for n in self.names
        }
        self._json = {
            t: chan(t, schema=schema, context=self._ctx) for t, schema in fx.SCHEMAS.items()
        }
        self._images = None
        if images_hz and images_hz > 0:
            self._images = FrameImages(images_hz, self.names, [self._emit])
        self._last: tuple[Feedback, Mapping[str, Observation] | None] | None = None
        self._period_s = 1.0 / states_hz if states_hz and states_hz > 0 else 0.0
        self._next_t = -math.inf
        self.messages = 0
        self._closed = False
        log.info("Foxglove live view on ws://%s:%d", host, self.port)

    def subscribed(self) -> int:
        """How many of the view's channels a client subscribed to (states and JSON)."""
        chans = [*self._states.values(), *self._json.values()]
        return sum(1 for ch in chans if ch.has_sinks())

    @property
    def url(self) -> str:
        """The WebSocket URL a Foxglove client connects to."""
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{h}:{self.port}"

    def _log_ns(self, feedback: Feedback) -> int:
        if feedback.t_capture_ns:
            return int(feedback.t_capture_ns) + self.mono_to_log_ns
        return time.time_ns()

    def _emit(self, topic: str, log_ns: int, msg: Mapping[str, Any] | bytes) -> None:
        ch = self._json.get(topic)
        if ch is not None and ch.has_sinks():
            data = (
                msg if isinstance(msg, bytes) else json.dumps(msg, separators=(",", ":")).encode()
            )
            ch.log(data, log_time=int(log_ns))
            self.messages += 1

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        """Publish one frame's states (only on channels a client subscribed to)."""
        if self._closed:
            return
        self._last = (feedback, observations)
        t = feedback.t_s
        if self._period_s and math.isfinite(t):
            if t < self._next_t:
                return
            nxt = self._next_t + self._period_s
            self._next_t = nxt if t < nxt else t + self._period_s
        log_ns = None
        for name, state in feedback.states.items():
            ch = self._states.get(name)
            if ch is None or not ch.has_sinks():
                continue
            if log_ns is None:
                log_ns = self._log_ns(feedback)
            # without the observation's pixel fields (half the JSON time; the recording has
            # them, the annotations show them)
            data = json.dumps(state_message(feedback, state, None), separators=(",", ":"))
            ch.log(data.encode(), log_time=log_ns)
            self.messages += 1
        pos = self._json[fx.TOPIC_POSITIONS]
        if pos.has_sinks():
            ns = self._log_ns(feedback) if log_ns is None else log_ns
            self._emit(fx.TOPIC_POSITIONS, ns, fx.positions_message(feedback, ns))

    def offer_frame(self, frame: Frame) -> None:
        """After the frame's datagram went out: hand it to the image encoder if due."""
        if self._images is None or self._last is None or self._closed:
            return
        fb, obs = self._last
        if fb.frame != frame.index:
            return
        img = self._json[fx.TOPIC_IMAGE]
        ann = self._json[fx.TOPIC_ANNOTATIONS]
        if not (img.has_sinks() or ann.has_sinks()):
            return
        self._images.offer(frame, self._log_ns(fb), obs or {})

    def log_event(self, level: str, text: str, t_mono_ns: int | None = None) -> None:
        """A ``foxglove.Log`` message on ``/stvision-view/log``."""
        t = (time.monotonic_ns() if t_mono_ns is None else int(t_mono_ns)) + self.mono_to_log_ns
        self._emit(fx.TOPIC_LOG, t, fx.log_message(level, text, t))

    def close(self) -> None:
        """Stop the image encoder and the server; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._images is not None:
            self._images.close()
        try:
            self._server.stop()
        finally:
            log.info("Foxglove live view stopped (%d messages)", self.messages)


class ProbeClient:
    """A minimal Foxglove WebSocket client for checks on this machine (tests, benchmarks):
    connects to a loopback server, subscribes to every channel advertised and counts what it
    receives in a thread of its own. Not a viewer: use Foxglove for that.

    Parameters
    ----------
    port : int
        The server's port on ``host``.
    host : str
        Loopback only (``127.0.0.1`` or ``::1``).
    """

    SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")

    def __init__(self, port: int, host: str = "127.0.0.1", timeout_s: float = 5.0) -> None:
        import base64 as b64
        import os
        import socket
        import threading

        if host not in ("127.0.0.1", "::1", "localhost"):
            raise ValueError("ProbeClient connects to loopback only")
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        key = b64.b64encode(os.urandom(16)).decode()
        req = (
            f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {', '.join(self.SUBPROTOCOLS)}"
            "\r\n\r\n"
        )
        self._sock.sendall(req.encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self._sock.recv(4096)
            if not chunk:
                raise ConnectionError("the server closed the connection during the handshake")
            head += chunk
        status, _, rest = head.partition(b"\r\n\r\n")
        if b" 101 " not in status.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"handshake refused: {status.splitlines()[0]!r}")
        self._buf = rest
        self.channels: dict[int, dict[str, Any]] = {}
        self.server_info: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.last: dict[str, bytes] = {}
        self.log_times: dict[str, int] = {}
        self._sub = 0
        self._subs: dict[int, str] = {}
        self._lock = threading.Lock()
        self._stop = False
        #: the server closed the connection
        self.eof = False
        self._sock.settimeout(0.2)
        self._thread = threading.Thread(target=self._run, name="foxglove-probe", daemon=True)
        self._thread.start()

    def _read_frame(self) -> tuple[int, bytes] | None:
        import struct

        def need(n: int) -> bytes | None:
            while len(self._buf) < n:
                try:
                    chunk = self._sock.recv(65536)
                except TimeoutError:
                    if self._stop:
                        return None
                    continue
                except OSError:
                    self.eof = True
                    return None
                if not chunk:
                    self.eof = True
                    return None
                self._buf += chunk
            out, self._buf = self._buf[:n], self._buf[n:]
            return out

        h = need(2)
        if h is None:
            return None
        op, ln = h[0] & 0x0F, h[1] & 0x7F
        if ln == 126:
            b = need(2)
            ln = struct.unpack(">H", b)[0] if b else 0
        elif ln == 127:
            b = need(8)
            ln = struct.unpack(">Q", b)[0] if b else 0
        payload = need(ln) if ln else b""
        return None if payload is None else (op, payload)

    def _send_text(self, text: str) -> None:
        import os
        import struct

        data = text.encode()
        mask = os.urandom(4)
        n = len(data)
        head = bytes([0x81])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        self._sock.sendall(head + mask + masked)

    def _run(self) -> None:
        import struct

        while not self._stop:
            fr = self._read_frame()
            if fr is None:
                if self._stop or self.eof:
                    return
                continue
            op, payload = fr
            if op == 0x1:  # text: JSON control messages
                msg = json.loads(payload)
                if msg.get("op") == "serverInfo":
                    self.server_info = msg
                elif msg.get("op") == "advertise":
                    subs = []
                    with self._lock:
                        for ch in msg.get("channels", []):
                            self.channels[int(ch["id"])] = ch
                            self._sub += 1
                            self._subs[self._sub] = ch["topic"]
                            subs.append({"id": self._sub, "channelId": int(ch["id"])})
                    if subs:
                        self._send_text(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif op == 0x2 and payload[:1] == b"\x01":  # binary message data
                sub, t_ns = struct.unpack("<IQ", payload[1:13])
                topic = self._subs.get(sub, "?")
                with self._lock:
                    self.counts[topic] = self.counts.get(topic, 0) + 1
                    self.last[topic] = payload[13:]
                    self.log_times[topic] = t_ns
            elif op == 0x8:  # close
                self.eof = True
                return

    @property
    def connected(self) -> bool:
        """Whether the connection is open (the server did not close it)."""
        return self._thread.is_alive() and not self.eof

    def wait_for(self, topic: str, n: int = 1, timeout_s: float = 5.0) -> bool:
        """Wait until ``n`` messages of ``topic`` arrived."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.counts.get(topic, 0) >= n:
                return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        """Send a close frame (status 1000) and close the connection."""
        import os

        self._stop = True
        try:
            mask = os.urandom(4)
            code = b"\x03\xe8"  # 1000: normal closure
            self._sock.sendall(
                bytes([0x88, 0x80 | 2]) + mask + bytes(b ^ mask[i] for i, b in enumerate(code))
            )
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        try:
            self._sock.close()
        except OSError:
            pass

    def __enter__(self) -> ProbeClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
