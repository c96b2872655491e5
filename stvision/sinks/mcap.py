"""MCAP sink: one channel per target, JSON-schema messages, crash-tolerant writing.

Layout of a file written by :class:`McapSink`
--------------------------------------------
- One channel per target, topic ``/stvision/<name>`` (:data:`TOPIC_PREFIX`), message
  encoding ``json``, schema ``stvision.TargetState`` (encoding ``jsonschema``,
  :data:`STATE_SCHEMA`), so Foxglove plots every field directly.
- One message per frame and target with the fields of :data:`STATE_SCHEMA`: ``seq``,
  ``frame``, ``t_s``, ``x_mm`` ... ``ay_mm_s2``, the six standard deviations
  ``x_std_mm`` ... ``ay_std_mm_s2``, ``valid``, ``t_capture_ns``, ``t_publish_ns`` and,
  when the pipeline passes the raw observation, ``u_px``, ``v_px``, ``corners_px``
  (``[[u, v] x 4]`` or null), ``quality`` and ``obs_valid``. Non-finite numbers are
  written as ``null`` (JSON has no NaN).
- ``log_time`` = the frame's capture time on the Unix epoch (wall clock, ns) when known:
  its ``CLOCK_MONOTONIC`` capture time (kept in the message as ``t_capture_ns``) plus the
  monotonic-to-wall offset measured when the sink opened (metadata record ``clock``), so a
  recording lines up with the lab's data acquisition; else ``t_s`` in ns (offline files:
  the stream's own time from 0, ``clock.log_time`` says which); ``publish_time`` likewise
  from the publication time. ``time_base="monotonic"`` keeps the monotonic times.
- Optional Foxglove channels (:mod:`stvision.sinks.foxglove_msgs`): ``positions=True``
  adds ``/stvision-view/positions`` (every target in one plot-ready message per frame);
  :meth:`McapSink.attach_images` adds ``foxglove.CompressedImage`` frames with
  ``foxglove.ImageAnnotations`` of the tracked targets (:mod:`stvision.sinks.images`);
  :meth:`McapSink.log_event` writes ``foxglove.Log`` messages. They have their own topics
  (not under ``/stvision/``), so readers of the target channels see what they saw before.
- Metadata records: ``stvision`` (version, target names, topic prefix) and every entry of
  the ``metadata`` argument (``stvision extract`` and ``stvision live`` pass ``targets``,
  ``camera`` and, offline, ``geometry``: :func:`stvision.recording.mcap_metadata`).

Safe writing: the file is written as ``NAME.part`` and renamed to ``NAME`` by
:meth:`McapSink.close` once the summary and footer are written and fsynced; a failed
write raises :class:`~stvision.outputs.OutputError` (the sink that failed never leaves a
half file under the real name).

Crash tolerance: messages are collected in small chunks (32 KiB by default) and each
chunk is handed to the operating system (unbuffered write) as soon as it is complete; a
chunk is also closed after :attr:`McapSink.max_chunk_age_s` seconds so slow streams are
not held back. After a SIGKILL, ``NAME.part`` is left: mcap's ``NonSeekingReader`` (and
:func:`stvision.recording.read_messages`) reads every complete chunk of it;
``stvision recover NAME.part -o NAME`` rewrites it into a complete, indexed file.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from stvision.outputs import is_special, output_error
from stvision.records import Feedback, Observation, State
from stvision.sinks import foxglove_msgs as fx

__all__ = [
    "McapSink",
    "STATE_SCHEMA",
    "SCHEMA_NAME",
    "TOPIC_PREFIX",
    "topic_for",
    "state_message",
]

log = logging.getLogger(__name__)

TOPIC_PREFIX = "/stvision/"
SCHEMA_NAME = "stvision.TargetState"

_NUM = {"type": ["number", "null"]}
_STATE_FIELDS = ("x_mm", "y_mm", "vx_mm_s", "vy_mm_s", "ax_mm_s2", "ay_mm_s2")
_STD_FIELDS = (
    "x_std_mm",
    "y_std_mm",
    "vx_std_mm_s",
    "vy_std_mm_s",
    "ax_std_mm_s2",
    "ay_std_mm_s2",
)

#: JSON schema of one message (one target, one frame).
STATE_SCHEMA: dict[str, Any] = {
    "title": SCHEMA_NAME,
    "description": "Estimated state of one target in one frame (stvision); mm in the "
    "reference plane, x toward image-right, y toward image-up; null = not available.",
    "type": "object",
    "properties": {
        "target": {"type": "string"},
        "seq": {"type": "integer", "description": "publication sequence number"},
        "frame": {"type": "integer", "description": "frame index from 0"},
        "t_s": {"type": "number", "description": "time the state refers to, s"},
        **{k: {**_NUM, "description": k} for k in _STATE_FIELDS},
        **{k: {**_NUM, "description": "standard deviation, " + k} for k in _STD_FIELDS},
        "valid": {"type": "boolean"},
        "t_capture_ns": {"type": "integer", "description": "CLOCK_MONOTONIC ns, 0=unknown"},
        "t_publish_ns": {"type": "integer", "description": "CLOCK_MONOTONIC ns, 0=unknown"},
        "u_px": {**_NUM, "description": "observed centre, image column (OpenCV convention)"},
        "v_px": {**_NUM, "description": "observed centre, image row (OpenCV convention)"},
        "corners_px": {
            "type": ["array", "null"],
            "description": "tag corners TL, TR, BR, BL as seen in the image",
            "items": {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2},
        },
        "quality": _NUM,
        "obs_valid": {"type": ["boolean", "null"]},
    },
    "required": ["target", "frame", "t_s", "x_mm", "y_mm", "valid"],
}


def topic_for(name: str) -> str:
    """The MCAP topic of target ``name``."""
    return TOPIC_PREFIX + name


def _f(x: Any) -> float | None:
    """A JSON-safe float: non-finite -> None."""
    x = float(x)
    return x if math.isfinite(x) else None


def state_message(
    feedback: Feedback, state: State, observation: Observation | None = None
) -> dict[str, Any]:
    """The JSON-ready dict written for one target of one frame (see :data:`STATE_SCHEMA`)."""
    std = state.std
    msg: dict[str, Any] = {
        "target": state.target,
        "seq": int(feedback.seq),
        "frame": int(state.frame),
        "t_s": _f(state.t_s),
        "x_mm": _f(state.x_mm),
        "y_mm": _f(state.y_mm),
        "vx_mm_s": _f(state.vx_mm_s),
        "vy_mm_s": _f(state.vy_mm_s),
        "ax_mm_s2": _f(state.ax_mm_s2),
        "ay_mm_s2": _f(state.ay_mm_s2),
    }
    for i, k in enumerate(_STD_FIELDS):
        msg[k] = _f(std[i]) if std is not None and len(std) > i else None
    msg["valid"] = bool(state.valid)
    msg["t_capture_ns"] = int(feedback.t_capture_ns)
    msg["t_publish_ns"] = int(feedback.t_publish_ns)
    if observation is not None:
        msg["u_px"] = _f(observation.u_px)
        msg["v_px"] = _f(observation.v_px)
        c = observation.corners_px
        msg["corners_px"] = None if c is None else [[_f(u), _f(v)] for u, v in c]
        msg["quality"] = _f(observation.quality)
        msg["obs_valid"] = bool(observation.valid)
    return msg


class _WriteThrough:
    """Minimal binary stream for ``mcap.Writer``: unbuffered ``os.write`` and a position,
    into ``NAME.part`` (or straight into a special file such as ``/dev/null``)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.direct = is_special(path)
        self._existed = path.exists() and not self.direct
        try:
            if self.direct:
                self.tmp = path
                self._fd = os.open(path, os.O_WRONLY)
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                self.tmp = path.with_name(path.name + ".part")
                self._fd = os.open(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise output_error(path, exc, self._existed) from None
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        n = len(view)
        while view:
            try:
                k = os.write(self._fd, view)
            except OSError as exc:
                raise output_error(self.path, exc, self._existed) from None
            view = view[k:]
        self._pos += n
        return n

    def commit(self) -> None:
        """fsync, close and rename ``NAME.part`` to ``NAME``."""
        try:
            if not self.direct:
                os.fsync(self._fd)
            self.close()
            if not self.direct:
                os.replace(self.tmp, self.path)
        except OSError as exc:
            raise output_error(self.path, exc, self._existed) from None

    def discard(self) -> None:
        """Close and remove ``NAME.part``."""
        self.close()
        if not self.direct:
            with contextlib.suppress(OSError):
                os.unlink(self.tmp)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:  # every write already reached the OS
        return None

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class McapSink:
    """Write :class:`~stvision.records.Feedback` records to an MCAP file (see module doc).

    Parameters
    ----------
    path : str or Path
        Output file, written as ``path.part`` until :meth:`close`.
    target_names : sequence of str
        Names of the targets; one channel each (``/stvision/<name>``), in this order.
        States for names not listed get a channel on first sight.
    metadata : mapping of str to mapping of str to str
        Extra MCAP metadata records (e.g. ``{"camera": {...}, "targets": {...}}``);
        values are converted with ``str``.
    chunk_size : int
        Uncompressed chunk size in bytes; each complete chunk is written at once, so
        after a crash at most about this much is lost.
    time_base : {"unix", "monotonic"}
        ``log_time`` of frames with a capture time: on the Unix epoch (wall clock at
        capture) or the raw ``CLOCK_MONOTONIC`` capture time.
    positions : bool
        Also write the plot-ready ``/stvision-view/positions`` channel.

    Examples
    --------
    >>> with McapSink("run.mcap", ["table", "floor1"]) as sink:  # doctest: +SKIP
    ...     sink.write(feedback, observations)
    """

    #: Each message carries the target's raw observation.
    wants_observations = True

    #: a chunk older than this (s) is closed and written even if it is not full
    max_chunk_age_s: float = 1.0

    def __init__(
        self,
        path: str | os.PathLike[str],
        target_names: Sequence[str],
        *,
        metadata: Mapping[str, Mapping[str, str]] = {},  # noqa: B006 (read-only)
        chunk_size: int = 32 * 1024,
        time_base: str = "unix",
        positions: bool = False,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        from stvision import __version__

        if time_base not in ("unix", "monotonic"):
            raise ValueError(f"time_base must be 'unix' or 'monotonic', got {time_base!r}")
        self.path = Path(path)
        #: added to CLOCK_MONOTONIC capture/publish times to make log times (0: monotonic)
        self.mono_to_log_ns = time.time_ns() - time.monotonic_ns() if time_base == "unix" else 0
        self._lock = threading.Lock()  # image messages come from the encoder's thread
        self._json_channels: dict[str, int] = {}
        self._positions = bool(positions)
        self._images: Any = None
        self._stream = _WriteThrough(self.path)
        try:
            self._writer = Writer(
                self._stream, chunk_size=int(chunk_size), compression=CompressionType.ZSTD
            )
            self._writer.start(profile="", library=f"stvision {__version__}")
            self._schema_id = self._writer.register_schema(
                SCHEMA_NAME, "jsonschema", json.dumps(STATE_SCHEMA).encode()
            )
            self._channels: dict[str, int] = {}
            names = list(target_names)
            self._writer.add_metadata(
                "stvision",
                {
                    "version": __version__,
                    "targets": ",".join(names),
                    "topic_prefix": TOPIC_PREFIX,
                    "schema": SCHEMA_NAME,
                },
            )
            self._writer.add_metadata("clock", self._clock_metadata(time_base))
            for name, rec in metadata.items():
                self._writer.add_metadata(str(name), {str(k): str(v) for k, v in rec.items()})
            for name in names:
                self._channel(name)
        except BaseException:
            self._stream.discard()
            raise
        self._closed = False
        self._count = 0
        self._chunk_t0 = time.monotonic()
        self._pending = 0

    def _channel(self, name: str) -> int:
        cid = self._channels.get(name)
        if cid is None:
            cid = self._writer.register_channel(
                topic_for(name), "json", self._schema_id, metadata={"target": name}
            )
            self._channels[name] = cid
        return cid

    @property
    def message_count(self) -> int:
        """Number of messages written so far."""
        return self._count

    def _clock_metadata(self, time_base: str) -> dict[str, str]:
        if time_base == "unix":
            text = (
                "unix_ns: wall clock at capture = t_capture_ns (CLOCK_MONOTONIC) + "
                "monotonic_to_unix_ns; frames without a capture time (offline files): "
                "t_s in ns (stream time from 0)"
            )
        else:
            text = "monotonic_ns: t_capture_ns; frames without one: t_s in ns"
        return {"log_time": text, "monotonic_to_unix_ns": str(self.mono_to_log_ns)}

    def log_time_ns(self, feedback: Feedback, state: State | None = None) -> int:
        """``log_time`` of a frame's messages (see the module docstring)."""
        if feedback.t_capture_ns:
            return int(feedback.t_capture_ns) + self.mono_to_log_ns
        t = state.t_s if state is not None and math.isfinite(state.t_s) else feedback.t_s
        return max(0, int(round(float(t) * 1e9))) if math.isfinite(t) else 0

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        """Record one frame: one message per target state (with its observation if given),
        and the frame's positions and image messages when asked for."""
        if self._closed:
            raise ValueError("McapSink is closed")
        dumps = json.dumps
        pub_mono = int(feedback.t_publish_ns)
        with self._lock:
            for name, state in feedback.states.items():
                obs = observations.get(name) if observations else None
                msg = state_message(feedback, state, obs)
                log_ns = self.log_time_ns(feedback, state)
                pub_ns = pub_mono + self.mono_to_log_ns if pub_mono else log_ns
                self._writer.add_message(
                    self._channel(name),
                    log_time=log_ns,
                    data=dumps(msg, separators=(",", ":"), allow_nan=False).encode(),
                    publish_time=pub_ns,
                    sequence=int(feedback.seq) & 0xFFFFFFFF,
                )
                self._count += 1
                self._pending += 1
            if self._positions:
                log_ns = self.log_time_ns(feedback)
                self._write_json(fx.TOPIC_POSITIONS, log_ns, fx.positions_message(feedback, log_ns))
        if self._images is not None:
            self._images.annotate(feedback.frame, self.log_time_ns(feedback), observations)
        if self._pending and time.monotonic() - self._chunk_t0 > self.max_chunk_age_s:
            self.flush()

    def _write_json(self, topic: str, log_ns: int, msg: Mapping[str, Any] | bytes) -> None:
        """Write one message on a Foxglove channel of :data:`foxglove_msgs.SCHEMAS`
        (the caller holds the lock)."""
        cid = self._json_channels.get(topic)
        if cid is None:
            schema = fx.SCHEMAS[topic]
            sid = self._writer.register_schema(
                schema["title"], "jsonschema", json.dumps(schema).encode()
            )
            cid = self._writer.register_channel(topic, "json", sid)
            self._json_channels[topic] = cid
        if isinstance(msg, (bytes, bytearray)):
            data = bytes(msg)
        else:
            data = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(cid, log_time=log_ns, data=data, publish_time=log_ns)
        self._count += 1
        self._pending += 1

    def write_json(self, topic: str, log_ns: int, msg: Mapping[str, Any] | bytes) -> None:
        """Thread-safe :meth:`_write_json` (an :data:`stvision.sinks.images.Emit`); ignored
        once the sink is closed."""
        with self._lock:
            if not self._closed:
                self._write_json(topic, log_ns, msg)

    def attach_images(self, images: Any) -> None:
        """Write the image channels of a :class:`~stvision.sinks.images.FrameImages`
        (its messages come through :meth:`write_json`; offline, the spooled image of each
        frame is emitted when its states are written)."""
        self._images = images
        images.emit.append(self.write_json)

    def log_event(self, level: str, text: str, t_mono_ns: int | None = None) -> None:
        """A ``foxglove.Log`` message on ``/stvision-view/log`` (level: a logging name)."""
        t = (time.monotonic_ns() if t_mono_ns is None else int(t_mono_ns)) + self.mono_to_log_ns
        self.write_json(fx.TOPIC_LOG, t, fx.log_message(level, text, t))

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (does not fsync)."""
        if self._closed:
            return
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        flush = getattr(self._writer, "flush", None)
        if flush is not None:
            flush()
        else:  # pragma: no cover - mcap < 1.2 has no public flush
            self._writer._Writer__finalize_chunk()
        self._pending = 0
        self._chunk_t0 = time.monotonic()

    def close(self) -> None:
        """Write the last chunk, the indexes and the summary, fsync and rename
        ``NAME.part`` to ``NAME``; idempotent.

        Raises
        ------
        OutputError
            The file could not be completed (``NAME.part`` is removed, an earlier ``NAME``
            is untouched).
        """
        if getattr(self, "_closed", True):
            return
        if self._images is not None:
            self._images.wait()  # the image being encoded goes in
        with self._lock:
            self._closed = True
        try:
            self._writer.finish()
            self._stream.commit()
        except BaseException as exc:
            self._stream.discard()
            if isinstance(exc, OSError):
                raise output_error(self.path, exc) from None
            raise
        log.info("MCAP %s: %d messages", self.path, self._count)

    def abort(self, *, keep_part: bool = False) -> None:
        """Stop writing without completing the file: ``NAME.part`` is removed, or kept
        with ``keep_part`` (its complete chunks are readable: ``stvision recover``)."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        if keep_part:
            self._stream.close()
        else:
            self._stream.discard()

    @property
    def part_path(self) -> Path:
        """Where the recording is written until :meth:`close` renames it."""
        return self._stream.tmp

    def __enter__(self) -> McapSink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.close()  # Ctrl-C / SIGTERM: what was recorded is kept
        else:
            self.abort()

    def __del__(self) -> None:  # a forgotten sink keeps its NAME.part (recoverable)
        try:
            self.abort(keep_part=True)
        except Exception:  # pragma: no cover
            pass
