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
    "Damage",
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


@dataclass(frozen=True)
class Damage:
    """A damaged stretch of a recording that reading skipped.

    Attributes
    ----------
    offset : int
        Byte offset where the damage was found.
    skipped_bytes : int
        Bytes skipped to the next valid record.
    chunk : int or None
        1-based number of the damaged chunk (when the damage is a chunk whose record
        framing held), else None.
    messages_lost : int or None
        Messages of the damaged chunk, counted from the message indexes written after it
        (None when they are not readable).
    reason : str
    """

    offset: int
    skipped_bytes: int
    chunk: int | None
    messages_lost: int | None
    reason: str


@dataclass
class RecordingContents:
    """Everything readable from a (possibly truncated or damaged) recording, in file order.

    Attributes
    ----------
    header_profile, header_library : str
    schemas, channels : dict
        mcap ``Schema`` / ``Channel`` records by id (from the chunks and the summary).
    messages : list
        mcap ``Message`` records (raw bytes), in file order.
    metadata : dict[str, dict[str, str]]
    complete : bool
        True when the file ended with a footer and magic (it was closed properly).
    error : str
        Why reading stopped early ("" when it read to the footer).
    damage : list of Damage
        Damaged stretches skipped (reading resynchronises on the next valid chunk).
    chunks : int
        Chunks in the file: the summary's count when readable, else those seen.
    expected_messages : int or None
        Message count of the summary's statistics (None without a readable summary).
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
    damage: list[Damage] = field(default_factory=list)
    chunks: int = 0
    expected_messages: int | None = None


_MAGIC = b"\x89MCAP0\r\n"
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_FOOTER = 0x06, 0x07, 0x02
_KNOWN_OPS = frozenset(range(0x01, 0x10))


def _parse(op: int, body: bytes) -> Any:
    """One top-level record from its body (a chunk: ``(chunk, its records)``, CRC checked)."""
    from io import BytesIO

    from mcap import records as r
    from mcap.data_stream import ReadDataStream
    from mcap.stream_reader import breakup_chunk

    classes = {
        0x01: r.Header, 0x02: r.Footer, 0x03: r.Schema, 0x04: r.Channel, 0x06: r.Chunk,
        0x07: r.MessageIndex, 0x08: r.ChunkIndex, 0x09: r.Attachment, 0x0A: r.AttachmentIndex,
        0x0B: r.Statistics, 0x0C: r.Metadata, 0x0D: r.MetadataIndex, 0x0E: r.SummaryOffset,
        0x0F: r.DataEnd,
    }  # fmt: skip
    stream = ReadDataStream(BytesIO(body))
    if op == 0x05:
        return r.Message.read(stream, len(body))
    rec = classes[op].read(stream)
    if op == _OP_CHUNK:
        if rec.uncompressed_crc == 0:
            raise ValueError("chunk without CRC")
        return rec, breakup_chunk(rec, validate_crc=True)
    return rec


def _resync(data: Any, start: int) -> int | None:
    """Offset of the next valid chunk (CRC checked) or data-end record (followed by a known
    record) at or after ``start``; None when there is none."""
    n = len(data)
    q = start
    while q < n - 9:
        cands = [i for i in (data.find(b"\x06", q), data.find(b"\x0f", q)) if i >= 0]
        if not cands:
            return None
        q = min(cands)
        length = int.from_bytes(data[q + 1 : q + 9], "little")
        end = q + 9 + length
        if end <= n:
            if data[q] == _OP_CHUNK:
                try:
                    _parse(_OP_CHUNK, bytes(data[q + 9 : end]))
                    return q
                except Exception:  # noqa: BLE001 - not a chunk here: keep looking
                    pass
            elif length == 4 and end < n and data[end] in _KNOWN_OPS:
                return q
        q += 1
    return None


def _count_index(data: Any, pos: int) -> int | None:
    """Messages listed by the message-index records at ``pos`` (those written right after
    a chunk); None when there are none."""
    n, total, found = len(data), 0, False
    while pos + 9 <= n and data[pos] == _OP_MESSAGE_INDEX:
        end = pos + 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
        if end > n:
            break
        try:
            total += len(_parse(_OP_MESSAGE_INDEX, bytes(data[pos + 9 : end])).records)
        except Exception:  # noqa: BLE001 - a damaged index: stop counting
            break
        found, pos = True, end
    return total if found else None


def _add(out: RecordingContents, rec: Any) -> None:
    from mcap.records import (
        Attachment,
        Channel,
        Footer,
        Header,
        Message,
        Metadata,
        Schema,
        Statistics,
    )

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
    elif isinstance(rec, Statistics):
        out.expected_messages = int(rec.message_count)
        out.chunks = max(out.chunks, int(rec.chunk_count))
    elif isinstance(rec, Footer):
        out.complete = True


def _walk(data: Any, out: RecordingContents) -> None:
    """Read every record of ``data`` (after the magic) into ``out``, skipping damage."""
    n, pos, seen_chunks = len(data), len(_MAGIC), 0
    while pos < n:
        if n - pos < 9:
            out.error = f"truncated record at byte {pos} (the file was cut short)"
            break
        op = data[pos]
        end = pos + 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
        rec, reason = None, ""
        if op in _KNOWN_OPS and end <= n:
            try:
                rec = _parse(op, bytes(data[pos + 9 : end]))
            except Exception as exc:  # noqa: BLE001 - any parse failure is damage
                reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        if rec is not None:
            if op == _OP_CHUNK:
                seen_chunks += 1
                for r in rec[1]:
                    _add(out, r)
            else:
                _add(out, rec)
            pos = end
            if op == _OP_FOOTER:
                if bytes(data[pos : pos + 8]) != _MAGIC:
                    out.error = "no closing magic after the footer"
                break
            continue
        nxt = _resync(data, pos + 1)
        if nxt is None:  # nothing valid after it: a cut (killed writer) or a damaged tail
            cut = op in _KNOWN_OPS and end > n
            out.error = (
                f"truncated record at byte {pos} (the file was cut short)"
                if cut
                else f"damaged record at byte {pos} ({reason or 'bad record framing'}); "
                "nothing valid after it"
            )
            break
        chunk_no, lost = None, None
        if op == _OP_CHUNK and end <= n:
            seen_chunks += 1
            chunk_no, lost = seen_chunks, _count_index(data, end)
        out.damage.append(Damage(pos, nxt - pos, chunk_no, lost, reason or "bad record framing"))
        log.info("damage at byte %d (%s): skipped %d bytes", pos, reason, nxt - pos)
        pos = nxt
    out.chunks = max(out.chunks, seen_chunks)


def read_recording(path: str | os.PathLike[str]) -> RecordingContents:
    """Read every complete record of ``path`` (see :class:`RecordingContents`).

    Reading is sequential, so a file cut short (a killed writer) reads up to its last
    complete record; a damaged record in the middle (a flipped byte in a chunk) is skipped
    and reading resynchronises on the next valid chunk (CRC checked), recorded in
    :attr:`RecordingContents.damage`.

    Raises
    ------
    InputError
        The file is missing, empty or is not an MCAP file at all.
    """
    import mmap

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such recording")
    size = p.stat().st_size
    if size == 0:
        raise InputError(f"{p}: empty file (0 bytes): not an MCAP recording")
    out = RecordingContents()
    with open(p, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
        if size < len(_MAGIC) or bytes(data[: len(_MAGIC)]) != _MAGIC:
            raise InputError(f"{p}: not an MCAP file (no MCAP magic at its start)")
        _walk(data, out)
    if not out.complete and not out.error:
        out.error = "no footer"
    if out.error or out.damage:
        log.info(
            "%s: %s, %d damaged stretches: %d messages read",
            p,
            out.error or "complete",
            len(out.damage),
            len(out.messages),
        )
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
    damage: tuple[Damage, ...] = ()
    chunks: int = 0
    #: messages known to be lost (damaged chunks' indexes, or the summary's count minus the
    #: messages recovered); None when the file says nothing about it
    messages_lost: int | None = None
    #: messages whose channel record was lost (not written)
    orphans: int = 0

    def text(self) -> str:
        """One line per damaged stretch, then the totals (e.g. ``chunk 4 of 67 corrupt: 41
        messages lost; 2,660 recovered``)."""
        lines = []
        for d in self.damage:
            lost = (
                "messages lost unknown"
                if d.messages_lost is None
                else (f"{d.messages_lost:,} messages lost")
            )
            where = (
                f"chunk {d.chunk} of {self.chunks} corrupt"
                if d.chunk is not None
                else f"damaged records at byte {d.offset:,} ({d.skipped_bytes:,} bytes skipped)"
            )
            lines.append(f"{where}: {lost}; {d.reason}")
        total = f"{self.messages:,} recovered"
        if self.messages_lost:
            total = f"{self.messages_lost:,} messages lost in all; " + total
        if self.orphans:
            total += f" ({self.orphans:,} more without a channel record, not written)"
        lines.append(total)
        return "\n".join(lines)


def recover(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], *, chunk_size: int = 1 << 20
) -> RecoverReport:
    """Rewrite a (possibly interrupted or damaged) recording into a complete, indexed MCAP file.

    Every record readable in ``src`` is copied to ``dst`` with the same schemas, channels,
    metadata, attachments and message times; messages keep their file order. Damaged
    chunks are skipped (reading resynchronises on the next valid chunk) and reported.
    ``dst`` is written as ``dst.part`` and renamed once complete; ``src`` is never modified.

    Raises
    ------
    InputError
        ``src`` is missing, empty or not an MCAP file, or ``dst`` is ``src``.
    OutputError
        ``dst`` could not be written (no partial file is left).
    """
    from mcap.writer import Writer

    from stvision.outputs import AtomicFile

    s, d = Path(src), Path(dst)
    if d.exists() and s.exists() and os.path.samefile(s, d):
        raise InputError(f"{d}: output must differ from the input")
    if d.is_dir():
        raise InputError(f"{d}: is a folder; give the recovered file's name")
    rec = read_recording(s)
    n = orphans = 0
    with AtomicFile(d, "wb", part=True) as out:
        w = Writer(out.file, chunk_size=chunk_size)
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
        for m in rec.messages:
            cid = chan_map.get(m.channel_id)
            if cid is None:
                orphans += 1
                continue
            w.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
            n += 1
        try:
            w.finish()
        except OSError as exc:
            from stvision.outputs import output_error

            raise output_error(d, exc) from None
    lost: int | None = None
    if rec.expected_messages is not None:
        lost = max(0, rec.expected_messages - len(rec.messages))
    elif rec.damage and all(x.messages_lost is not None for x in rec.damage):
        lost = sum(x.messages_lost or 0 for x in rec.damage)
    return RecoverReport(
        messages=n,
        channels=len(chan_map),
        metadata=len(rec.metadata),
        was_complete=rec.complete,
        stopped_because="" if rec.complete else rec.error,
        damage=tuple(rec.damage),
        chunks=rec.chunks,
        messages_lost=lost,
        orphans=orphans,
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
