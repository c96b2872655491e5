"""Non-blocking UDP publisher of the feedback datagram (:mod:`stvision.protocol`).

- Sends one datagram per :meth:`UdpSink.write` to the address asked for (default
  ``udp://127.0.0.1:9870``), from a *connected* socket: the kernel picks the source
  address on the route to the destination (127.0.0.1 for loopback), so nothing is bound
  on a wildcard address and only the destination can talk back. ``bind=`` pins the
  source address/port explicitly.
- Never blocks: the socket is non-blocking; a datagram the kernel cannot take at once
  (full send buffer, no route, nobody listening) is dropped and counted in
  :attr:`UdpSink.stats`. A slow or absent consumer therefore never stalls the pipeline.
- :meth:`UdpSink.close` (and :meth:`UdpSink.end`) sends ``final_datagrams`` datagrams
  with ``FLAG_END_OF_STREAM`` and every target invalid, so the consumer knows the
  stream stopped on purpose (``FLAG_SOURCE_ERROR`` too when ``end(error=True)``).
- Every sink is one session (a random id in the header): receivers accept a new session
  only after the previous one ended or fell silent. ``key=`` adds an HMAC-SHA256 tag.
- A wildcard, broadcast or multicast destination is warned about (by parsing the address).
"""

from __future__ import annotations

import errno
import logging
import socket
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType

from stvision.errors import UserError
from stvision.protocol import (
    DEFAULT_HOST,
    DEFAULT_PORT,
    FLAG_END_OF_STREAM,
    FLAG_PREDICTED,
    FLAG_SOURCE_ERROR,
    Encoder,
    address_warning,
    parse_udp_url,
)
from stvision.records import Feedback, Observation

__all__ = ["UdpSink", "UdpStats", "DEFAULT_URL"]

log = logging.getLogger(__name__)

DEFAULT_URL = f"udp://{DEFAULT_HOST}:{DEFAULT_PORT}"

_DROP_ERRNOS = {
    errno.EAGAIN,
    errno.EWOULDBLOCK,
    errno.ENOBUFS,
    errno.ECONNREFUSED,
    errno.EHOSTUNREACH,
    errno.ENETUNREACH,
    errno.EHOSTDOWN,
    errno.ENETDOWN,
    errno.EMSGSIZE,
}


@dataclass
class UdpStats:
    """Counters of a :class:`UdpSink`."""

    sent: int = 0
    dropped: int = 0
    last_error: str = ""
    #: of the dropped: refused by the receiving host (ICMP port unreachable: nobody is
    #: listening there, e.g. the receiver stopped first); logged once at INFO level
    refused: int = 0


class UdpSink:
    """Publish feedback datagrams over UDP without ever blocking (see module docstring).

    Parameters
    ----------
    url : str
        Destination ``udp://HOST:PORT``.
    target_names : sequence of str
        Targets in targets-file order (the datagram's record order).
    reference : str or None
        Name of the reference target (its records carry ``TS_REFERENCE``).
    bind : str or None
        Optional source address ``HOST[:PORT]`` to send from.
    predicted : bool
        Set ``FLAG_PREDICTED`` (the states are predicted to the publish time).
    final_datagrams : int
        End-of-stream datagrams sent by :meth:`close`.
    sndbuf : int or None
        ``SO_SNDBUF`` size in bytes (default: the system's).
    key : bytes or None
        Shared key: every datagram carries an HMAC-SHA256 tag (:mod:`stvision.protocol`).
    session : int or None
        Session id (default: a random one per sink, i.e. per publisher run).
    """

    #: A target whose observation is invalid is sent as not measured.
    wants_observations = True

    def __init__(
        self,
        url: str = DEFAULT_URL,
        target_names: Sequence[str] = (),
        *,
        reference: str | None = None,
        bind: str | None = None,
        predicted: bool = False,
        final_datagrams: int = 3,
        sndbuf: int | None = None,
        key: bytes | None = None,
        session: int | None = None,
    ) -> None:
        host, port = parse_udp_url(url)
        if port == 0:
            raise UserError(f"{url!r}: give a destination port")
        warning = address_warning(host, role="publish")
        if warning:  # found by parsing the address, before anything is sent
            log.warning("%s", warning)
        self.warnings = [warning] if warning else []
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise UserError(f"{url!r}: cannot resolve {host!r} ({exc.strerror})") from None
        family, _, _, _, addr = infos[0]
        self.address = addr
        self.encoder = Encoder(target_names, reference=reference, key=key, session=session)
        self.stats = UdpStats()
        self._flags = FLAG_PREDICTED if predicted else 0
        self._final = int(final_datagrams)
        self._last: Feedback | None = None
        self._ended = False
        #: CLOCK_MONOTONIC ns right after the last successful send (0: none yet)
        self.last_send_ns = 0
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            if sndbuf:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, int(sndbuf))
            if bind:
                bh, bp = parse_udp_url(bind if ":" in bind else f"{bind}:0", default_host=host)
                self._sock.bind((bh, bp))
            if _is_broadcast(addr[0]):
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            self._sock.connect(addr)
        except OSError as exc:
            self._sock.close()
            raise UserError(f"{url!r}: cannot send there ({exc.strerror or exc})") from None
        log.info(
            "publishing session %#010x to %s:%d from %s",
            self.encoder.session,
            addr[0],
            addr[1],
            self._sock.getsockname(),
        )

    @property
    def local_address(self) -> tuple[str, int]:
        """The socket's own (source) address."""
        return self._sock.getsockname()[:2]

    def send_bytes(self, data: bytes) -> bool:
        """Send one datagram now; False (and counted as dropped) if it could not go at once."""
        try:
            self._sock.send(data)
        except OSError as exc:
            if exc.errno not in _DROP_ERRNOS:
                raise
            self.stats.dropped += 1
            if exc.errno == errno.ECONNREFUSED:
                # not a fault of the sender: the destination has no socket bound (yet, or
                # any more); the stream goes on and a receiver may come (back)
                if not self.stats.refused:
                    log.info(
                        "nobody is listening at %s:%d (the host answers 'port unreachable'): "
                        "datagrams are refused until a receiver binds there; counting them",
                        self.address[0],
                        self.address[1],
                    )
                self.stats.refused += 1
                return False
            if self.stats.last_error != exc.strerror:
                log.warning("UDP datagram dropped: %s (counting further drops)", exc.strerror)
            self.stats.last_error = exc.strerror or str(exc)
            return False
        self.last_send_ns = time.monotonic_ns()
        self.stats.sent += 1
        return True

    def write(
        self,
        feedback: Feedback,
        observations: Mapping[str, Observation] | None = None,
        *,
        age_ms: Mapping[str, float] | None = None,
        measured: Sequence[str] | None = None,
    ) -> None:
        """Encode and send one datagram (publish time stamped just before sending).

        When ``observations`` is given, targets whose observation is invalid are sent
        without ``TS_MEASURED`` (coasting) unless ``measured`` says otherwise.
        """
        if self._ended:
            raise ValueError("UdpSink has ended")
        if measured is None and observations:
            measured = [n for n, o in observations.items() if o.valid]
        data = self.encoder.encode(
            feedback,
            t_publish_ns=time.monotonic_ns(),
            flags=self._flags,
            measured=measured,
            age_ms=dict(age_ms) if age_ms is not None else None,
        )
        self._last = feedback  # before sending: end() numbers past it even if interrupted
        self.send_bytes(data)

    def end(self, *, error: bool = False) -> None:
        """Send the end-of-stream datagrams (all targets invalid); idempotent."""
        if self._ended:
            return
        self._ended = True
        last = self._last
        seq = last.seq + 1 if last is not None else 0
        frame = last.frame if last is not None else -1
        t_s = last.t_s if last is not None else float("nan")
        flags = self._flags | FLAG_END_OF_STREAM | (FLAG_SOURCE_ERROR if error else 0)
        for k in range(self._final):
            fb = Feedback(seq + k, frame, t_s, {}, last.t_capture_ns if last else 0)
            self.send_bytes(self.encoder.encode(fb, t_publish_ns=time.monotonic_ns(), flags=flags))

    def close(self) -> None:
        """Send the end-of-stream datagrams and close the socket; idempotent."""
        if self._sock.fileno() < 0:
            return
        try:
            self.end()
        finally:
            self._sock.close()
            log.info(
                "UDP sink closed: %d sent, %d dropped (%d refused: nobody listening)",
                self.stats.sent,
                self.stats.dropped,
                self.stats.refused,
            )

    def __enter__(self) -> UdpSink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is not None and not issubclass(exc_type, KeyboardInterrupt):
            self.end(error=True)
        self.close()


def _is_broadcast(host: str) -> bool:
    return host == "255.255.255.255" or host.endswith(".255")
