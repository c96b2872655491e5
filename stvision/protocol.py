"""The live feedback datagram: a fixed, little-endian UDP layout (version 1).

One datagram per published frame. All integers and IEEE-754 floats are
**little-endian**; there is no padding other than the fields listed. The same layout is
in the C header ``stvision/stvision_feedback.h`` (:func:`c_header_path`).

Header (``HEADER_SIZE`` = 72 bytes)::

    offset size type     name            meaning
         0    4 char[4]  magic           b"STVF"
         4    2 uint16   version         1 (PROTOCOL_VERSION)
         6    2 uint16   header_size     72: targets start at this offset
         8    2 uint16   target_count    N
        10    2 uint16   target_size     112: bytes per target record
        12    4 uint32   flags           FLAG_* bits below
        16    8 uint64   seq             publication sequence number, from 0, +1 per datagram
        24    8 int64    frame           frame index the states refer to (-1: none)
        32    8 uint64   t_capture_ns    CLOCK_MONOTONIC ns when the frame became available
        40    8 uint64   t_publish_ns    CLOCK_MONOTONIC ns when this datagram was sent
        48    8 int64    t_wall_ns       CLOCK_REALTIME ns (Unix epoch) when sent
        56    8 float64  t_s             time the states refer to, s, source clock
                                         (= mid-exposure time + prediction horizon)
        64    4 uint32   crc32           CRC-32 (zlib/IEEE 802.3) of the whole datagram
                                         computed with this field set to 0; 0 = not computed
        68    4 uint32   reserved        0

Target record ``i`` at offset ``72 + 112 * i``::

    offset size type       name          meaning
         0    4 uint32     index         position of the target in the targets file
         4    4 uint32     name_hash     FNV-1a 32-bit hash of the UTF-8 name (name_hash())
         8    2 uint16     status        TS_* bits below
        10    2 uint16     reserved      0
        12    4 float32    age_ms        ms since the target was last measured (coasting)
        16    8 float64    x_mm          displacement in the reference plane
        24    8 float64    y_mm
        32    8 float64    vx_mm_s
        40    8 float64    vy_mm_s
        48    8 float64    ax_mm_s2
        56    8 float64    ay_mm_s2
        64   48 float64[6] std           standard deviations of x, y, vx, vy, ax, ay

Flags (header): ``FLAG_END_OF_STREAM`` (1) the source ended or the publisher stops: this
and any later datagram carries no valid target; ``FLAG_SOURCE_ERROR`` (2) it ended on an
error (camera disconnected); ``FLAG_PREDICTED`` (4) states are predicted to ``t_s`` later
than the frame's mid-exposure time. Target status: ``TS_VALID`` (1) use the values;
``TS_MEASURED`` (2) measured in this frame (not coasting); ``TS_REFERENCE`` (4) the
reference target. A target without ``TS_VALID`` has NaN values: never use them.

Clocks: ``t_capture_ns`` and ``t_publish_ns`` are ``CLOCK_MONOTONIC`` of the publishing
host, so ``receive_time - t_capture_ns`` is the end-to-end latency when the receiver runs
on the same host (``time.monotonic_ns()`` / ``clock_gettime(CLOCK_MONOTONIC)``); across
hosts use ``t_wall_ns`` with synchronised clocks (PTP/NTP).
"""

from __future__ import annotations

import math
import struct
import time
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stvision.errors import UserError
from stvision.records import Feedback, State

__all__ = [
    "MAGIC",
    "PROTOCOL_VERSION",
    "HEADER_SIZE",
    "TARGET_SIZE",
    "MAX_TARGETS",
    "HEADER",
    "TARGET",
    "FLAG_END_OF_STREAM",
    "FLAG_SOURCE_ERROR",
    "FLAG_PREDICTED",
    "TS_VALID",
    "TS_MEASURED",
    "TS_REFERENCE",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "ProtocolError",
    "ForeignDatagram",
    "TargetRecord",
    "Datagram",
    "name_hash",
    "encode",
    "decode",
    "Encoder",
    "parse_udp_url",
    "c_header_path",
]

MAGIC = b"STVF"
PROTOCOL_VERSION = 1
#: ``struct`` format of the header (see module docstring for the offsets)
HEADER = struct.Struct("<4sHHHHIQqQQqdII")
#: ``struct`` format of one target record
TARGET = struct.Struct("<IIHHf6d6d")
HEADER_SIZE = HEADER.size
TARGET_SIZE = TARGET.size
#: largest target count a datagram may carry (fits the 65507-byte UDP limit)
MAX_TARGETS = 512
_CRC_OFFSET = 64

FLAG_END_OF_STREAM = 1
FLAG_SOURCE_ERROR = 2
FLAG_PREDICTED = 4

TS_VALID = 1
TS_MEASURED = 2
TS_REFERENCE = 4

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 9870

assert HEADER_SIZE == 72 and TARGET_SIZE == 112  # the documented layout
assert HEADER_SIZE + MAX_TARGETS * TARGET_SIZE <= 65507


class ProtocolError(ValueError):
    """A datagram that is not a well-formed stvision feedback datagram."""


class ForeignDatagram(ProtocolError):
    """A datagram of some other protocol (wrong magic)."""


def name_hash(name: str) -> int:
    """FNV-1a 32-bit hash of a target name's UTF-8 bytes (the ``name_hash`` field)."""
    h = 0x811C9DC5
    for b in name.encode("utf-8"):
        h = ((h ^ b) * 0x01000193) & 0xFFFFFFFF
    return h


@dataclass(frozen=True, slots=True)
class TargetRecord:
    """One decoded target record (units in names; NaN when not valid)."""

    index: int
    name_hash: int
    status: int
    age_ms: float
    x_mm: float
    y_mm: float
    vx_mm_s: float
    vy_mm_s: float
    ax_mm_s2: float
    ay_mm_s2: float
    std: tuple[float, float, float, float, float, float]

    @property
    def valid(self) -> bool:
        return bool(self.status & TS_VALID)

    @property
    def measured(self) -> bool:
        return bool(self.status & TS_MEASURED)


@dataclass(frozen=True, slots=True)
class Datagram:
    """One decoded datagram."""

    version: int
    flags: int
    seq: int
    frame: int
    t_capture_ns: int
    t_publish_ns: int
    t_wall_ns: int
    t_s: float
    targets: tuple[TargetRecord, ...] = field(default_factory=tuple)

    @property
    def end_of_stream(self) -> bool:
        return bool(self.flags & FLAG_END_OF_STREAM)

    def to_feedback(self, names: Sequence[str] | None = None) -> Feedback:
        """As a :class:`~stvision.records.Feedback`; target names from ``names`` by index.

        Names not given (or whose hash does not match) are ``target<index>``.
        """
        states: dict[str, State] = {}
        for r in self.targets:
            name = f"target{r.index}"
            if names is not None and r.index < len(names):
                if name_hash(names[r.index]) == r.name_hash:
                    name = names[r.index]
            states[name] = State(
                self.frame,
                self.t_s,
                name,
                r.x_mm,
                r.y_mm,
                r.vx_mm_s,
                r.vy_mm_s,
                r.ax_mm_s2,
                r.ay_mm_s2,
                np.array(r.std),
                r.valid,
            )
        return Feedback(
            self.seq, self.frame, self.t_s, states, self.t_capture_ns, self.t_publish_ns
        )


_NAN6 = (math.nan,) * 6


class Encoder:
    """Encode :class:`~stvision.records.Feedback` records for a fixed list of targets.

    Parameters
    ----------
    target_names : sequence of str
        Targets in targets-file order; the record index is the position here.
    reference : str or None
        Name of the reference target (``TS_REFERENCE`` bit).
    crc : bool
        Fill the CRC-32 field (about 1 µs per datagram).
    """

    def __init__(
        self, target_names: Sequence[str], *, reference: str | None = None, crc: bool = True
    ) -> None:
        names = list(target_names)
        if len(names) > MAX_TARGETS:
            raise UserError(f"at most {MAX_TARGETS} targets fit a datagram, got {len(names)}")
        if len(set(names)) != len(names):
            raise UserError("target names must be unique")
        self.names = tuple(names)
        self._index = {n: i for i, n in enumerate(names)}
        self._hash = [name_hash(n) for n in names]
        self._ref = reference
        self._crc = crc
        self._buf = bytearray(HEADER_SIZE + TARGET_SIZE * len(names))

    def encode(
        self,
        feedback: Feedback,
        *,
        t_publish_ns: int | None = None,
        t_wall_ns: int | None = None,
        flags: int = 0,
        measured: Iterable[str] | None = None,
        age_ms: dict[str, float] | None = None,
    ) -> bytes:
        """Encode one datagram.

        Parameters
        ----------
        feedback : Feedback
            States by name (names not in ``target_names`` are ignored; missing ones are
            sent as invalid).
        t_publish_ns, t_wall_ns : int, optional
            Publication times; default: now (``CLOCK_MONOTONIC`` / ``CLOCK_REALTIME``), or
            ``feedback.t_publish_ns`` when set.
        flags : int
            ``FLAG_*`` bits. With ``FLAG_END_OF_STREAM`` every target is sent invalid.
        measured : iterable of str, optional
            Targets measured in this frame (``TS_MEASURED``); default: every valid one.
        age_ms : dict, optional
            Per target ms since last measurement (default 0 if measured else NaN).
        """
        if t_publish_ns is None:
            t_publish_ns = feedback.t_publish_ns or time.monotonic_ns()
        if t_wall_ns is None:
            t_wall_ns = time.time_ns()
        buf = self._buf
        HEADER.pack_into(
            buf,
            0,
            MAGIC,
            PROTOCOL_VERSION,
            HEADER_SIZE,
            len(self.names),
            TARGET_SIZE,
            flags & 0xFFFFFFFF,
            feedback.seq & 0xFFFFFFFFFFFFFFFF,
            int(feedback.frame),
            int(feedback.t_capture_ns),
            int(t_publish_ns),
            int(t_wall_ns),
            float(feedback.t_s),
            0,
            0,
        )
        meas = None if measured is None else set(measured)
        eos = bool(flags & FLAG_END_OF_STREAM)
        states = feedback.states
        off = HEADER_SIZE
        for i, name in enumerate(self.names):
            st = states.get(name)
            status = TS_REFERENCE if name == self._ref else 0
            if st is None or eos or not st.valid:
                vals = (math.nan,) * 6
                std = _NAN6
                age = math.nan if age_ms is None else float(age_ms.get(name, math.nan))
            else:
                status |= TS_VALID
                is_meas = meas is None or name in meas
                if is_meas:
                    status |= TS_MEASURED
                vals = (st.x_mm, st.y_mm, st.vx_mm_s, st.vy_mm_s, st.ax_mm_s2, st.ay_mm_s2)
                s = st.std
                std = tuple(s.tolist()) if s is not None and len(s) == 6 else _NAN6
                default_age = 0.0 if is_meas else math.nan
                age = default_age if age_ms is None else float(age_ms.get(name, default_age))
            TARGET.pack_into(buf, off, i, self._hash[i], status, 0, age, *vals, *std)
            off += TARGET_SIZE
        if self._crc:
            struct.pack_into("<I", buf, _CRC_OFFSET, zlib.crc32(buf))
        return bytes(buf)


def encode(
    feedback: Feedback,
    target_names: Sequence[str] | None = None,
    **kwargs: object,
) -> bytes:
    """Encode one datagram (convenience wrapper of :class:`Encoder`; see its ``encode``).

    ``target_names`` defaults to the feedback's own state order.
    """
    names = list(feedback.states) if target_names is None else target_names
    return Encoder(names).encode(feedback, **kwargs)  # type: ignore[arg-type]


def decode(data: bytes | bytearray | memoryview, *, check_crc: bool = True) -> Datagram:
    """Decode one datagram.

    Raises
    ------
    ForeignDatagram
        Wrong magic (another protocol).
    ProtocolError
        Right magic but unsupported version, inconsistent sizes or a bad CRC.
    """
    n = len(data)
    if n < 4 or bytes(data[:4]) != MAGIC:
        raise ForeignDatagram("not an stvision datagram (bad magic)")
    if n < HEADER_SIZE:
        raise ProtocolError(f"short datagram: {n} bytes < header {HEADER_SIZE}")
    (_m, ver, hsize, count, tsize, flags, seq, frame, t_cap, t_pub, t_wall, t_s, crc, _r) = (
        HEADER.unpack_from(data, 0)
    )
    if ver != PROTOCOL_VERSION:
        raise ProtocolError(f"unsupported protocol version {ver}")
    if hsize < HEADER_SIZE or tsize < TARGET_SIZE or count > MAX_TARGETS:
        raise ProtocolError("bad header sizes")
    if n != hsize + count * tsize:
        raise ProtocolError(f"length {n} != {hsize} + {count} x {tsize}")
    if check_crc and crc:
        buf = bytearray(data)
        struct.pack_into("<I", buf, _CRC_OFFSET, 0)
        if zlib.crc32(buf) != crc:
            raise ProtocolError("CRC mismatch")
    targets = []
    for i in range(count):
        r = TARGET.unpack_from(data, hsize + i * tsize)
        targets.append(TargetRecord(r[0], r[1], r[2], r[4], *r[5:11], tuple(r[11:17])))
    return Datagram(ver, flags, seq, frame, t_cap, t_pub, t_wall, t_s, tuple(targets))


def parse_udp_url(url: str, *, default_host: str = DEFAULT_HOST) -> tuple[str, int]:
    """``udp://HOST:PORT`` (or ``HOST:PORT``, ``:PORT``, ``udp://[::1]:PORT``) -> (host, port).

    Raises
    ------
    UserError
        Not a UDP address.
    """
    s = url.strip()
    if "://" in s:
        scheme, s = s.split("://", 1)
        if scheme.lower() != "udp":
            raise UserError(f"{url!r}: only udp://HOST:PORT is supported")
    s = s.rstrip("/")
    if s.startswith("["):
        host, _, rest = s[1:].partition("]")
        port_s = rest[1:] if rest.startswith(":") else ""
    else:
        host, sep, port_s = s.rpartition(":")
        if not sep:
            host, port_s = s, ""
    host = host or default_host
    if not port_s:
        raise UserError(f"{url!r}: give a port, e.g. udp://{host}:{DEFAULT_PORT}")
    try:
        port = int(port_s)
    except ValueError:
        raise UserError(f"{url!r}: bad port {port_s!r}") from None
    if not 0 <= port <= 65535:
        raise UserError(f"{url!r}: port out of range")
    return host, port


def c_header_path() -> Path:
    """Path of the C header describing this layout (shipped with the package)."""
    return Path(__file__).with_name("stvision_feedback.h")
