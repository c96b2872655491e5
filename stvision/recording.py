"""Reading stvision MCAP recordings, including interrupted ones, and recovering them.

A recording written by :class:`stvision.sinks.mcap.McapSink` holds one JSON channel per
target (``/stvision/<name>``) and metadata records (``stvision``, ``camera``,
``targets``). Everything here reads the file *sequentially*, record by record, so a
file cut short by a crash or SIGKILL (no summary, no footer, a half-written last chunk)
reads up to its last complete chunk; :func:`recover` rewrites it into a complete,
indexed file that any MCAP tool (Foxglove, ``mcap`` CLI, the seeking reader) opens.

Examples
--------
>>> from stvision.recording import read_messages, recover
>>> for topic, log_time_ns, msg in read_messages("run.mcap"):  # doctest: +SKIP
...     print(topic, msg["frame"], msg["x_mm"])
>>> recover("killed.mcap", "fixed.mcap")  # doctest: +SKIP
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.decoder import DecoderFactory

from stvision.errors import InputError
from stvision.records import RESULT_COLUMNS

__all__ = [
    "JsonDecoderFactory",
    "RecordingContents",
    "RecoverReport",
    "read_recording",
    "read_messages",
    "read_metadata",
    "iter_result_rows",
    "recover",
    "camera_metadata",
    "targets_metadata",
    "mcap_metadata",
    "RESULT_COLUMNS",
]

log = logging.getLogger(__name__)


class JsonDecoderFactory(DecoderFactory):  # type: ignore[misc]
    """mcap ``DecoderFactory`` for JSON-encoded messages (mcap has none built in).

    Use with any mcap reader::

        reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])
        for schema, channel, message, obj in reader.iter_decoded_messages(): ...
    """

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


@dataclass
class RecordingContents:
    """Everything readable from a (possibly truncated) recording, in file order.

    Attributes
    ----------
    header_profile, header_library : str
    schemas, channels : dict
        mcap ``Schema`` / ``Channel`` records by id.
    messages : list
        mcap ``Message`` records (raw bytes), in file order.
    metadata : dict[str, dict[str, str]]
    complete : bool
        True when the file ended with a footer and magic (it was closed properly).
    error : str
        Why reading stopped early ("" when complete).
    """

    header_profile: str = ""
    header_library: str = ""
    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    messages: list[Any] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[Any] = field(default_factory=list)
    complete: bool = False
    error: str = ""


def _iter_records(path: Path) -> Iterator[Any]:
    """Records of an MCAP file, stopping quietly (with a final ``Exception`` item) at damage."""
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30)
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except Exception as exc:  # truncated or damaged tail
                yield exc
                return
            yield rec


def read_recording(path: str | os.PathLike[str]) -> RecordingContents:
    """Read every complete record of ``path`` (see :class:`RecordingContents`).

    Raises
    ------
    InputError
        The file is missing or is not an MCAP file at all.
    """
    from mcap.exceptions import InvalidMagic
    from mcap.records import (
        Attachment,
        Channel,
        Footer,
        Header,
        Message,
        Metadata,
        Schema,
    )

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such recording")
    out = RecordingContents()
    for rec in _iter_records(p):
        if isinstance(rec, Exception):
            if isinstance(rec, InvalidMagic) and not out.header_library and not out.messages:
                raise InputError(f"{p}: not an MCAP file")
            out.error = f"{type(rec).__name__}: {rec}" if str(rec) else type(rec).__name__
            break
        if isinstance(rec, Message):
            out.messages.append(rec)
        elif isinstance(rec, Schema):
            out.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            out.channels[rec.id] = rec
        elif isinstance(rec, Metadata):
            out.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Header):
            out.header_profile, out.header_library = rec.profile, rec.library
        elif isinstance(rec, Attachment):
            out.attachments.append(rec)
        elif isinstance(rec, Footer):
            out.complete = True
    if not out.complete and not out.error:
        out.error = "no footer"
    if out.error and not out.complete:
        log.info("%s: read up to damage (%s): %d messages", p, out.error, len(out.messages))
    return out


def read_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Decoded JSON messages of a recording as ``(topic, log_time_ns, message)``, file order.

    Works on truncated files (stops at the last complete chunk).
    """
    rec = read_recording(path)
    wanted = None if topics is None else set(topics)
    for m in rec.messages:
        ch = rec.channels.get(m.channel_id)
        if ch is None or ch.message_encoding != "json":
            continue
        if wanted is not None and ch.topic not in wanted:
            continue
        yield ch.topic, int(m.log_time), json.loads(m.data)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records of a recording by name (``stvision``, ``camera``, ``targets``...)."""
    return read_recording(path).metadata


def iter_result_rows(path: str | os.PathLike[str]) -> Iterator[dict[str, Any]]:
    """Rows in the result-CSV layout (:data:`RESULT_COLUMNS`), sorted by frame then target order.

    ``None`` (JSON null) becomes NaN; ``valid`` is 1/0.
    """
    nan = float("nan")
    rows = []
    for _topic, _t, msg in read_messages(path):
        if "frame" not in msg or "target" not in msg:
            continue
        row = {
            "frame": int(msg["frame"]),
            "time_s": nan if msg.get("t_s") is None else float(msg["t_s"]),
            "target": msg["target"],
        }
        for k in RESULT_COLUMNS[3:-1]:
            v = msg.get(k)
            row[k] = nan if v is None else float(v)
        row["valid"] = 1 if msg.get("valid") else 0
        rows.append(row)
    order: dict[str, int] = {}
    for r in rows:
        order.setdefault(r["target"], len(order))
    rows.sort(key=lambda r: (r["frame"], order[r["target"]]))
    yield from rows


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover` did."""

    messages: int
    channels: int
    metadata: int
    was_complete: bool
    stopped_because: str


def recover(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], *, chunk_size: int = 1 << 20
) -> RecoverReport:
    """Rewrite a (possibly interrupted) recording into a complete, indexed MCAP file.

    Every record readable in ``src`` (up to its last complete chunk) is copied to ``dst``
    with the same schemas, channels, metadata, attachments and message times; messages
    keep their file order. ``src`` is never modified.

    Raises
    ------
    InputError
        ``src`` is missing or not an MCAP file, or ``dst`` is ``src``.
    """
    from mcap.writer import Writer

    s, d = Path(src), Path(dst)
    if d.exists() and s.exists() and os.path.samefile(s, d):
        raise InputError(f"{d}: output must differ from the input")
    rec = read_recording(s)
    tmp = d.with_name(d.name + ".part")
    with open(tmp, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        w.start(profile=rec.header_profile, library=rec.header_library or "stvision recover")
        schema_map: dict[int, int] = {}
        for sid, sc in rec.schemas.items():
            schema_map[sid] = w.register_schema(sc.name, sc.encoding, sc.data)
        chan_map: dict[int, int] = {}
        for cid, ch in rec.channels.items():
            chan_map[cid] = w.register_channel(
                ch.topic, ch.message_encoding, schema_map.get(ch.schema_id, 0), dict(ch.metadata)
            )
        for name, md in rec.metadata.items():
            w.add_metadata(name, md)
        for a in rec.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        n = 0
        for m in rec.messages:
            cid = chan_map.get(m.channel_id)
            if cid is None:
                continue
            w.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
            n += 1
        w.finish()
    os.replace(tmp, d)
    return RecoverReport(
        messages=n,
        channels=len(chan_map),
        metadata=len(rec.metadata),
        was_complete=rec.complete,
        stopped_because="" if rec.complete else rec.error,
    )


def camera_metadata(camera: Any) -> dict[str, str]:
    """A :class:`~stvision.camera.CameraModel` as an MCAP metadata record (str -> str)."""
    import numpy as np

    out = {
        "image_width": str(int(camera.width)),
        "image_height": str(int(camera.height)),
        "camera_matrix": json.dumps(np.asarray(camera.K, float).reshape(3, 3).tolist()),
        "distortion_coefficients": json.dumps(np.asarray(camera.dist, float).ravel().tolist()),
        "model": str(camera.model),
    }
    if camera.rms_px is not None:
        out["rms_px"] = repr(float(camera.rms_px))
    return out


def targets_metadata(config: Any) -> dict[str, str]:
    """A :class:`~stvision.targets.TargetsConfig` as an MCAP metadata record (str -> str)."""
    out: dict[str, str] = {"family": str(config.family)}
    if config.scale_mm_per_px is not None:
        out["scale_mm_per_px"] = repr(float(config.scale_mm_per_px))
    for t in config.targets:
        d: dict[str, Any] = {"kind": t.kind, "role": t.role}
        for k in ("tag_id", "size_mm", "center_px", "size_px"):
            v = getattr(t, k)
            if v is not None:
                d[k] = list(v) if isinstance(v, tuple) else v
        out[t.name] = json.dumps(d)
    out["names"] = ",".join(t.name for t in config.targets)
    return out


def mcap_metadata(
    config: Any, camera: Any = None, geometry: Mapping[str, Any] | None = None
) -> dict[str, dict[str, str]]:
    """The metadata records a recording of this measurement carries (for
    :class:`~stvision.sinks.mcap.McapSink`): ``targets``, ``camera`` when there is one,
    and ``geometry`` (the plane mapping's description) when given."""
    meta: dict[str, dict[str, str]] = {"targets": targets_metadata(config)}
    if camera is not None:
        meta["camera"] = camera_metadata(camera)
    if geometry is not None:
        meta["geometry"] = {k: str(v) for k, v in geometry.items()}
    return meta
