"""The live feedback datagram: a fixed, little-endian UDP layout (version 1, revision 2).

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
        68    4 uint32   session         random id of this publisher run (0: a publisher
                                         older than sessions; the field was "reserved, 0")

Authentication extension (only with ``FLAG_AUTHENTICATED``; ``header_size`` = 96, so the
targets start at 96 and a receiver that does not know the extension skips it)::

        72    4 char[4]  auth_magic      b"HMAC"
        76    4 uint32   key_id          chosen by the user (tells which key; not secret)
        80   16 uint8    tag             HMAC-SHA256(key, datagram with crc32 and tag set
                                         to 0), first 16 bytes (RFC 2104, FIPS 180-4)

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
and any later datagram of the session carries no valid target; ``FLAG_SOURCE_ERROR`` (2)
it ended on an error (camera disconnected); ``FLAG_PREDICTED`` (4) states are predicted
to ``t_s`` later than the frame's mid-exposure time; ``FLAG_AUTHENTICATED`` (8) the
authentication extension follows the header. Target status: ``TS_VALID`` (1) use the values;
``TS_MEASURED`` (2) measured in this frame (not coasting); ``TS_REFERENCE`` (4) the
reference target. A target without ``TS_VALID`` has NaN values: never use them.

Compatibility: the layout is still version 1. A receiver written for the first revision
sees the session id as its "reserved" field (it ignores it) and, since it starts the targets
at ``header_size``, skips the authentication extension; it cannot verify the tag. A
receiver of this revision accepts a publisher of the first revision (session 0) but
requires a CRC unless told otherwise (the first revision always sent one).

Sessions: each publisher run draws a random non-zero session id; ``seq`` starts at 0 and
increases by one per datagram within it. Receivers (:mod:`stvision.feedback_client`) accept
only increasing sequence numbers within the current session, and a new session only once
the current one ended (end-of-stream) or fell silent.

Clocks: ``t_capture_ns`` and ``t_publish_ns`` are ``CLOCK_MONOTONIC`` of the publishing
host, so ``receive_time - t_capture_ns`` is the end-to-end latency when the receiver runs
on the same host (``time.monotonic_ns()`` / ``clock_gettime(CLOCK_MONOTONIC)``); across
hosts use ``t_wall_ns`` with synchronised clocks (PTP/NTP).

(About 630 lines: the datagram layout, its encoder, decoder and CRC/HMAC are one wire
format, kept in one file beside its C twin ``stvision_feedback.h``.)
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import math
import secrets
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
    "FLAG_AUTHENTICATED",
    "AUTH_MAGIC",
    "AUTH_HEADER_SIZE",
    "AUTH_TAG_SIZE",
    "MIN_KEY_BYTES",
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
    "parse_sender",
    "address_warning",
    "new_session_id",
    "check_key",
    "load_key",
    "auth_tag",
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
FLAG_AUTHENTICATED = 8

AUTH_MAGIC = b"HMAC"
#: ``struct`` format of the authentication extension (magic, key id, 16-byte tag)
AUTH = struct.Struct("<4sI16s")
AUTH_HEADER_SIZE = HEADER_SIZE + AUTH.size
AUTH_TAG_SIZE = 16
#: shortest key accepted for the HMAC mode, bytes
MIN_KEY_BYTES = 16
_SESSION_OFFSET = 68

TS_VALID = 1
TS_MEASURED = 2
TS_REFERENCE = 4

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 9870

assert HEADER_SIZE == 72 and TARGET_SIZE == 112 and AUTH_HEADER_SIZE == 96  # documented
assert AUTH_HEADER_SIZE + MAX_TARGETS * TARGET_SIZE <= 65507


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
    session: int = 0
    #: the HMAC tag was present and verified with the receiver's key
    authenticated: bool = False
    #: the datagram carried a CRC (checked)
    has_crc: bool = False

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
    session : int or None
        Session id (``uint32``); None draws a random non-zero one (:func:`new_session_id`).
    key : bytes or None
        Shared key of the HMAC mode (at least :data:`MIN_KEY_BYTES` bytes): every datagram
        carries the authentication extension.
    key_id : int
        Written beside the tag (lets receivers tell keys apart; not secret).
    """

    def __init__(
        self,
        target_names: Sequence[str],
        *,
        reference: str | None = None,
        crc: bool = True,
        session: int | None = None,
        key: bytes | None = None,
        key_id: int = 0,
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
        self.session = new_session_id() if session is None else int(session) & 0xFFFFFFFF
        self._key = check_key(key) if key is not None else None
        self._key_id = int(key_id) & 0xFFFFFFFF
        self._hsize = AUTH_HEADER_SIZE if self._key is not None else HEADER_SIZE
        self._buf = bytearray(self._hsize + TARGET_SIZE * len(names))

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
        if self._key is not None:
            flags |= FLAG_AUTHENTICATED
        else:
            flags &= ~FLAG_AUTHENTICATED
        HEADER.pack_into(
            buf,
            0,
            MAGIC,
            PROTOCOL_VERSION,
            self._hsize,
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
            self.session,
        )
        if self._key is not None:
            AUTH.pack_into(buf, HEADER_SIZE, AUTH_MAGIC, self._key_id, bytes(AUTH_TAG_SIZE))
        meas = None if measured is None else set(measured)
        eos = bool(flags & FLAG_END_OF_STREAM)
        states = feedback.states
        off = self._hsize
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
        if self._key is not None:  # tag over the datagram with crc32 and tag zero
            buf[HEADER_SIZE + 8 : AUTH_HEADER_SIZE] = auth_tag(self._key, buf)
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


def new_session_id() -> int:
    """A random non-zero 32-bit session id."""
    return secrets.randbelow(0xFFFFFFFF) + 1


def check_key(key: bytes) -> bytes:
    """The key of the HMAC mode, checked (:data:`MIN_KEY_BYTES` bytes or more).

    Raises
    ------
    UserError
        A key that is too short.
    """
    key = bytes(key)
    if len(key) < MIN_KEY_BYTES:
        raise UserError(f"the shared key must have at least {MIN_KEY_BYTES} bytes, got {len(key)}")
    return key


def load_key(path: str | Path) -> bytes:
    """Read a shared key file: its bytes, surrounding whitespace (a final newline) removed.

    Raises
    ------
    UserError
        Missing, unreadable or too short.
    """
    try:
        key = Path(path).read_bytes().strip()
    except OSError as exc:
        raise UserError(f"--key-file {path}: cannot read it ({exc.strerror})") from None
    try:
        return check_key(key)
    except UserError as exc:
        raise UserError(f"--key-file {path}: {exc}") from None


def auth_tag(key: bytes, datagram: bytes | bytearray | memoryview) -> bytes:
    """HMAC-SHA256 of ``datagram`` with its crc32 and tag fields taken as 0, first 16 bytes."""
    buf = bytearray(datagram)
    buf[_CRC_OFFSET : _CRC_OFFSET + 4] = bytes(4)
    buf[HEADER_SIZE + 8 : AUTH_HEADER_SIZE] = bytes(AUTH_TAG_SIZE)
    return hmac.new(key, bytes(buf), hashlib.sha256).digest()[:AUTH_TAG_SIZE]


def decode(
    data: bytes | bytearray | memoryview,
    *,
    check_crc: bool = True,
    require_crc: bool = False,
    key: bytes | None = None,
) -> Datagram:
    """Decode one datagram.

    Parameters
    ----------
    check_crc : bool
        Verify a CRC when one is present.
    require_crc : bool
        A datagram without a CRC (field 0) is an error.
    key : bytes, optional
        Shared key: the datagram must carry a valid authentication tag.

    Raises
    ------
    ForeignDatagram
        Wrong magic (another protocol).
    ProtocolError
        Right magic but unsupported version, inconsistent sizes, a bad or missing CRC, or
        (with ``key``) a missing or wrong authentication tag.
    """
    n = len(data)
    if n < 4 or bytes(data[:4]) != MAGIC:
        raise ForeignDatagram("not an stvision datagram (bad magic)")
    if n < HEADER_SIZE:
        raise ProtocolError(f"short datagram: {n} bytes < header {HEADER_SIZE}")
    (_m, ver, hsize, count, tsize, flags, seq, frame, t_cap, t_pub, t_wall, t_s, crc, session) = (
        HEADER.unpack_from(data, 0)
    )
    if ver != PROTOCOL_VERSION:
        raise ProtocolError(f"unsupported protocol version {ver}")
    if hsize < HEADER_SIZE or tsize < TARGET_SIZE or count > MAX_TARGETS:
        raise ProtocolError("bad header sizes")
    if n != hsize + count * tsize:
        raise ProtocolError(f"length {n} != {hsize} + {count} x {tsize}")
    if require_crc and not crc:
        raise ProtocolError("no CRC (the publisher did not compute one)")
    if check_crc and crc:
        buf = bytearray(data)
        struct.pack_into("<I", buf, _CRC_OFFSET, 0)
        if zlib.crc32(buf) != crc:
            raise ProtocolError("CRC mismatch")
    authenticated = False
    if key is not None:
        if not flags & FLAG_AUTHENTICATED or hsize < AUTH_HEADER_SIZE:
            raise ProtocolError("not authenticated (no HMAC tag) but a key is required")
        magic, _key_id, tag = AUTH.unpack_from(data, HEADER_SIZE)
        if magic != AUTH_MAGIC or not hmac.compare_digest(tag, auth_tag(key, data)):
            raise ProtocolError("authentication failed (wrong HMAC tag: forged or another key)")
        authenticated = True
    targets = []
    for i in range(count):
        r = TARGET.unpack_from(data, hsize + i * tsize)
        targets.append(TargetRecord(r[0], r[1], r[2], r[4], *r[5:11], tuple(r[11:17])))
    return Datagram(
        ver,
        flags,
        seq,
        frame,
        t_cap,
        t_pub,
        t_wall,
        t_s,
        tuple(targets),
        session,
        authenticated,
        bool(crc),
    )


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


def parse_sender(text: str) -> tuple[str, int | None]:
    """``HOST[:PORT]`` (``[::1]:PORT`` for IPv6) of a ``--from`` option -> (host, port or None).

    Raises
    ------
    UserError
        Malformed.
    """
    s = text.strip()
    if "://" in s:
        s = s.split("://", 1)[1]
    if s.startswith("["):
        host, _, rest = s[1:].partition("]")
        port_s = rest[1:] if rest.startswith(":") else ""
    elif s.count(":") == 1:
        host, port_s = s.split(":")
    else:
        host, port_s = s, ""
    if not host:
        raise UserError(f"--from {text!r}: give a host, e.g. 127.0.0.1 or 127.0.0.1:9871")
    if not port_s:
        return host, None
    try:
        port = int(port_s)
    except ValueError:
        raise UserError(f"--from {text!r}: bad port {port_s!r}") from None
    if not 1 <= port <= 65535:
        raise UserError(f"--from {text!r}: port out of range")
    return host, port


def address_warning(host: str, *, role: str) -> str | None:
    """A warning for a wildcard, broadcast or multicast address, found by parsing it
    (never by sending): ``role`` is ``"listen"`` (an address bound) or ``"publish"`` (a
    destination). None for an ordinary unicast address or a host name."""
    try:
        ip = ipaddress.ip_address(host.strip("[]").split("%")[0])
    except ValueError:
        return None
    if role == "listen" and ip.is_unspecified:
        return (
            f"listening on {host}, every interface: any host that reaches this port can send "
            "datagrams; give --from HOST[:PORT] (and a --key-file on untrusted networks)"
        )
    if ip.is_multicast:
        return (
            f"{host} is a multicast group: every member receives the stream and any host can "
            "send to it; use a unicast address, or --key-file on both sides"
        )
    if ip.version == 4 and (str(ip) == "255.255.255.255" or str(ip).endswith(".255")):
        return (
            f"{host} looks like a broadcast address: every host on the segment receives the "
            "stream (and can send forged datagrams to receivers); use a unicast address, or "
            "--key-file on both sides"
        )
    if role == "publish" and ip.is_unspecified:
        return f"{host} is not a destination (the unspecified address)"
    return None


def c_header_path() -> Path:
    """Path of the C header describing this layout (shipped with the package)."""
    return Path(__file__).with_name("stvision_feedback.h")
