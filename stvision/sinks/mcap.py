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
- ``log_time`` = the frame's capture time (``CLOCK_MONOTONIC`` ns) when known, else
  ``t_s`` in ns; ``publish_time`` = the publication time when known, else ``log_time``.
- Metadata records: ``stvision`` (version, target names, topic prefix) and every entry of
  the ``metadata`` argument (``stvision extract`` and ``stvision live`` pass ``targets``,
  ``camera`` and, offline, ``geometry``: :func:`stvision.recording.mcap_metadata`).

Crash tolerance: messages are collected in small chunks (32 KiB by default) and each
chunk is handed to the operating system (unbuffered write) as soon as it is complete; a
chunk is also closed after :attr:`McapSink.max_chunk_age_s` seconds so slow streams are
not held back. After a SIGKILL, mcap's ``NonSeekingReader`` (and
:func:`stvision.recording.read_messages`) reads every complete chunk;
``stvision recover`` rewrites such a file into a complete, indexed one.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from stvision.records import Feedback, Observation, State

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
    """Minimal binary stream for ``mcap.Writer``: unbuffered ``os.write`` and a position."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        n = len(view)
        while view:
            k = os.write(self._fd, view)
            view = view[k:]
        self._pos += n
        return n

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
        Output file (created or truncated).
    target_names : sequence of str
        Names of the targets; one channel each (``/stvision/<name>``), in this order.
        States for names not listed get a channel on first sight.
    metadata : mapping of str to mapping of str to str
        Extra MCAP metadata records (e.g. ``{"camera": {...}, "targets": {...}}``);
        values are converted with ``str``.
    chunk_size : int
        Uncompressed chunk size in bytes; each complete chunk is written at once, so
        after a crash at most about this much is lost.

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
    ) -> None:
        from mcap.writer import CompressionType, Writer

        from stvision import __version__

        self.path = Path(path)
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
            for name, rec in metadata.items():
                self._writer.add_metadata(str(name), {str(k): str(v) for k, v in rec.items()})
            for name in names:
                self._channel(name)
        except BaseException:
            self._stream.close()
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

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        """Record one frame: one message per target state (with its observation if given)."""
        if self._closed:
            raise ValueError("McapSink is closed")
        dumps = json.dumps
        for name, state in feedback.states.items():
            obs = observations.get(name) if observations else None
            msg = state_message(feedback, state, obs)
            if feedback.t_capture_ns:
                log_ns = int(feedback.t_capture_ns)
            else:
                t = state.t_s if math.isfinite(state.t_s) else feedback.t_s
                log_ns = max(0, int(round(float(t) * 1e9))) if math.isfinite(t) else 0
            pub_ns = int(feedback.t_publish_ns) or log_ns
            self._writer.add_message(
                self._channel(name),
                log_time=log_ns,
                data=dumps(msg, separators=(",", ":"), allow_nan=False).encode(),
                publish_time=pub_ns,
                sequence=int(feedback.seq) & 0xFFFFFFFF,
            )
            self._count += 1
            self._pending += 1
        if self._pending and time.monotonic() - self._chunk_t0 > self.max_chunk_age_s:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (does not fsync)."""
        if self._closed:
            return
        flush = getattr(self._writer, "flush", None)
        if flush is not None:
            flush()
        else:  # pragma: no cover - mcap < 1.2 has no public flush
            self._writer._Writer__finalize_chunk()
        self._pending = 0
        self._chunk_t0 = time.monotonic()

    def close(self) -> None:
        """Write the last chunk, the indexes and the summary; idempotent."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()
        log.info("MCAP %s: %d messages", self.path, self._count)

    def __enter__(self) -> McapSink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:  # best effort: a forgotten sink still ends up readable
        try:
            self.close()
        except Exception:  # pragma: no cover
            pass
