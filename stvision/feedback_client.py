"""The consumer side of the feedback stream: a receiver and a watchdog for controllers.

:class:`FeedbackReceiver` binds one UDP address (loopback by default), decodes datagrams
(:mod:`stvision.protocol`), ignores and counts foreign or malformed ones, passes the rest
through a :class:`~stvision.stream_guard.StreamGuard` (one sender, one session at a time,
increasing sequence numbers, CRC required, optional HMAC, plausible values only), and
tracks loss from sequence gaps and latency from the capture time.

:class:`VisionWatchdog` protects a controller from a stalled stream: the controller feeds
it every fresh vision-dependent term (e.g. the specimen accelerations that form the MRAC
regressor) and asks it, at every control tick, for the value to use. While datagrams
arrive it passes them through; once none (or only invalid ones) has come for
``timeout_s`` it holds the last value and fades it linearly to zero over ``fade_s``;
when fresh data returns it cross-fades from the faded value to the live one over
``fade_s``. The output is continuous (never a jump) and the state is reported
(:attr:`VisionWatchdog.status`, logged warnings on every transition).

Example
-------
>>> wd = VisionWatchdog(n=2, timeout_s=0.02, fade_s=0.2)
>>> with FeedbackReceiver("udp://127.0.0.1:9870") as rx:  # doctest: +SKIP
...     while running:
...         for dg in rx.poll():
...             wd.feed(accels_from(dg), valid=valid_from(dg))
...         term = wd.output()
"""

from __future__ import annotations

import logging
import select
import socket
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np

from stvision.errors import UserError
from stvision.protocol import (
    DEFAULT_HOST,
    HEADER_SIZE,
    MAX_TARGETS,
    TARGET_SIZE,
    Datagram,
    ForeignDatagram,
    ProtocolError,
    address_warning,
    check_key,
    decode,
    parse_sender,
    parse_udp_url,
)
from stvision.stats import summary_ms
from stvision.stream_guard import DEFAULT_LIMITS, Limits, StreamGuard

__all__ = ["FeedbackReceiver", "ReceiverStats", "VisionWatchdog", "WatchdogStatus"]

log = logging.getLogger(__name__)


@dataclass
class ReceiverStats:
    """Counters of a :class:`FeedbackReceiver`.

    ``received`` counts the datagrams accepted (passed to the consumer); every other
    datagram is counted under the reason it was ignored.
    """

    received: int = 0  # accepted stvision datagrams (end-of-stream ones included)
    foreign: int = 0  # other protocols (wrong magic)
    malformed: int = 0  # right magic, bad length/version/CRC, or no CRC when one is required
    unauthenticated: int = 0  # HMAC mode: missing or wrong tag
    wrong_sender: int = 0  # not from the configured (or pinned) sender
    wrong_session: int = 0  # another session while the current one is live, or an old one
    lost: int = 0  # sequence numbers skipped within the sessions
    duplicate_or_late: int = 0  # rejected: sequence number not above the last one (replays)
    implausible: int = 0  # target values passed on as invalid (not finite, over a limit)
    sessions: int = 0  # sessions accepted (a restarted publisher is a new one)
    end_of_stream: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    latencies_ms: list[float] = field(default_factory=list)

    @property
    def loss_pct(self) -> float:
        """Lost datagrams as a percentage of those expected (accepted + lost)."""
        expected = self.received + self.lost
        return 100.0 * self.lost / expected if expected > 0 else 0.0

    @property
    def rejected(self) -> int:
        """Well-formed stvision datagrams that were not accepted (sender, session, replay,
        authentication)."""
        return (
            self.unauthenticated + self.wrong_sender + self.wrong_session + self.duplicate_or_late
        )

    def rejected_text(self) -> str:
        """The rejections by reason, for a summary line."""
        return (
            f"rejected {self.wrong_sender} from another sender, {self.wrong_session} of "
            f"another session, {self.duplicate_or_late} replayed/late, {self.unauthenticated}"
            f" unauthenticated; {self.implausible} implausible values passed on as invalid"
        )

    def latency_summary(self) -> dict[str, float]:
        """Latency in ms: see :func:`stvision.stats.summary_ms` (NaN statistics when none)."""
        return summary_ms(self.latencies_ms)


class FeedbackReceiver:
    """Receive and decode feedback datagrams on one UDP address.

    Parameters
    ----------
    url : str
        ``udp://HOST:PORT`` to bind (HOST defaults to 127.0.0.1; port 0 picks a free one,
        see :attr:`address`).
    rcvbuf : int or None
        ``SO_RCVBUF`` in bytes.
    clock_ns : callable
        Receive clock (``time.monotonic_ns``), for latency = receive - capture time.
    keep_latencies : bool
        Keep every latency in :attr:`stats` (for the end-of-run statistics).
    sender : str or None
        ``HOST[:PORT]``: accept datagrams only from there (no port: any port of HOST).
        None: pin the first sender (:class:`~stvision.stream_guard.StreamGuard`).
    require_crc : bool
        Ignore datagrams without a CRC (default; publishers always send one).
    key : bytes or None
        Shared key of the HMAC mode: only datagrams with a valid tag are accepted.
    limits : Limits or None
        Plausibility limits of every target (default
        :data:`~stvision.stream_guard.DEFAULT_LIMITS`; None: only non-finite values).
    per_target : mapping of str to Limits, optional
        Limits of named targets.
    session_timeout_s : float
        Silence after which a new session (a restarted publisher) may take over.

    Only datagrams that pass the guard are returned by :meth:`recv` and :meth:`poll`; the
    others are counted in :attr:`stats` by reason (see the module docstring of
    :mod:`stvision.stream_guard`).
    """

    def __init__(
        self,
        url: str = f"udp://{DEFAULT_HOST}:0",
        *,
        rcvbuf: int | None = 1 << 20,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        keep_latencies: bool = True,
        sender: str | None = None,
        require_crc: bool = True,
        key: bytes | None = None,
        limits: Limits | None = DEFAULT_LIMITS,
        per_target: Mapping[str, Limits] | None = None,
        session_timeout_s: float = 1.0,
    ) -> None:
        host, port = parse_udp_url(url)
        warning = address_warning(host, role="listen")
        self.warnings = [warning] if warning else []
        for w in self.warnings:
            logging.getLogger("stvision.stream_guard").warning("%s", w)
        pinned = None
        if sender is not None:
            s_host, s_port = parse_sender(sender)
            try:
                s_host = socket.getaddrinfo(s_host, None, type=socket.SOCK_DGRAM)[0][4][0]
            except socket.gaierror as exc:
                raise UserError(f"--from {sender!r}: cannot resolve ({exc.strerror})") from None
            pinned = (s_host, s_port)
        self.guard = StreamGuard(
            pinned, limits=limits, per_target=per_target, session_timeout_s=session_timeout_s
        )
        self._require_crc = bool(require_crc)
        self._key = check_key(key) if key is not None else None
        try:
            family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        except socket.gaierror as exc:
            raise UserError(f"{url!r}: cannot resolve {host!r} ({exc.strerror})") from None
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if rcvbuf:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf))
            self._sock.bind(addr)
        except OSError as exc:
            self._sock.close()
            raise UserError(f"{url!r}: cannot listen there ({exc.strerror or exc})") from None
        self._sock.setblocking(False)
        self._clock = clock_ns
        self._keep = keep_latencies
        self._bufsize = HEADER_SIZE + MAX_TARGETS * TARGET_SIZE + 64
        self.stats = ReceiverStats()

    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        return self._sock.getsockname()[:2]

    def fileno(self) -> int:
        return self._sock.fileno()

    def _accept(
        self, data: bytes, addr: tuple[str, int], t_rx_ns: int
    ) -> tuple[Datagram, int] | None:
        st = self.stats
        try:
            dg = decode(data, require_crc=self._require_crc, key=self._key)
        except ForeignDatagram:
            st.foreign += 1
            return None
        except ProtocolError as exc:
            if self._key is not None and "authentic" in str(exc):
                st.unauthenticated += 1
            else:
                st.malformed += 1
            log.debug("datagram ignored: %s", exc)
            return None
        g = self.guard
        prev_session, prev_seq = g.session, g.last_seq
        why = g.check(dg, addr, t_rx_ns * 1e-9)
        if why:
            if why == "sender":
                st.wrong_sender += 1
            elif why == "session":
                st.wrong_session += 1
            else:
                st.duplicate_or_late += 1
            return None
        if g.session == prev_session and prev_seq is not None:
            st.lost += dg.seq - prev_seq - 1
        st.sessions = g.stats.sessions
        dg = g.screen(dg)
        st.implausible = g.stats.implausible
        st.received += 1
        if st.first_seq is None:
            st.first_seq = dg.seq
        st.last_seq = dg.seq
        if dg.end_of_stream:
            st.end_of_stream += 1
        if self._keep and dg.t_capture_ns and not dg.end_of_stream:
            st.latencies_ms.append((t_rx_ns - dg.t_capture_ns) * 1e-6)
        return dg, t_rx_ns

    def recv(self, timeout_s: float | None = 0.0) -> tuple[Datagram, int] | None:
        """Wait up to ``timeout_s`` (None: forever) for one well-formed datagram.

        Returns ``(datagram, receive_time_ns)`` or None on timeout. Foreign, malformed
        and rejected datagrams are counted and skipped.
        """
        deadline = None if timeout_s is None else time.monotonic() + max(0.0, timeout_s)
        while True:
            try:
                data, addr = self._sock.recvfrom(self._bufsize)
            except BlockingIOError:
                if deadline is None:
                    wait = None
                else:
                    wait = deadline - time.monotonic()
                    if wait <= 0:
                        return None
                select.select([self._sock], [], [], wait)
                continue
            got = self._accept(data, addr, self._clock())
            if got is not None:
                return got

    def poll(self) -> Iterator[tuple[Datagram, int]]:
        """Every datagram waiting now, without blocking."""
        while True:
            try:
                data, addr = self._sock.recvfrom(self._bufsize)
            except BlockingIOError:
                return
            got = self._accept(data, addr, self._clock())
            if got is not None:
                yield got

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> FeedbackReceiver:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class WatchdogStatus:
    """States of :class:`VisionWatchdog` (string constants)."""

    WAITING = "waiting"  # no fresh data yet: output 0
    LIVE = "live"  # fresh data within timeout_s
    HOLD = "hold"  # stale: holding the last value, fading it to 0
    FADED = "faded"  # stale for longer than timeout_s + fade_s: output 0
    RECOVERING = "recovering"  # fresh again: cross-fading back to the live value


class VisionWatchdog:
    """Hold-and-fade guard for a vision-dependent controller term (see module docstring).

    Parameters
    ----------
    n : int
        Number of elements of the term (each element has its own validity).
    timeout_s : float
        Time without a fresh valid value after which the element is stale (e.g. three
        frame periods).
    fade_s : float
        Duration of the linear fade to zero, and of the cross-fade back.
    clock : callable
        Time source in seconds (``time.monotonic``); pass ``now=`` to calls to drive it
        from a simulation clock instead.
    name : str
        Used in log messages.
    """

    def __init__(
        self,
        n: int = 1,
        *,
        timeout_s: float = 0.02,
        fade_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
        name: str = "vision feedback",
    ) -> None:
        if timeout_s <= 0 or fade_s <= 0:
            raise ValueError("timeout_s and fade_s must be positive")
        self.n = int(n)
        self.timeout_s = float(timeout_s)
        self.fade_s = float(fade_s)
        self._clock = clock
        self.name = name
        self._live = np.zeros(self.n)  # latest fresh value
        self._t_fresh = np.full(self.n, -np.inf)  # time of the latest fresh value
        self._held = np.zeros(self.n)  # value being faded (output when it went stale)
        self._stale_since = np.full(self.n, np.nan)  # time it went stale (NaN: not stale)
        self._xf_from = np.zeros(self.n)  # output at the start of a cross-fade
        self._xf_t0 = np.full(self.n, np.nan)  # cross-fade start (NaN: none)
        self._weight = np.zeros(self.n)
        self._ever = np.zeros(self.n, bool)
        self._status = WatchdogStatus.WAITING
        self.timeouts = 0  # how many times the term went stale
        self.stale_s = 0.0  # total time held or faded (measured between output() calls)
        self._t_last_out: float | None = None

    @property
    def status(self) -> str:
        """Overall status: the worst element's (:class:`WatchdogStatus`)."""
        return self._status

    @property
    def weight(self) -> np.ndarray:
        """Per element, the share of live data in the last output (0..1)."""
        return self._weight.copy()

    def feed(
        self,
        value: np.ndarray | float,
        valid: np.ndarray | bool = True,
        *,
        now: float | None = None,
    ) -> None:
        """Give fresh values (elements with ``valid`` False count as missing)."""
        t = self._clock() if now is None else float(now)
        v = np.broadcast_to(np.asarray(value, float), (self.n,))
        ok = np.broadcast_to(np.asarray(valid, bool), (self.n,)) & np.isfinite(v)
        if not ok.any():
            return
        cur = self._current(t)  # brings the stale bookkeeping up to t
        stale = ok & ~np.isnan(self._stale_since)
        # elements coming back from stale: cross-fade from what is being output now
        if stale.any():
            self._xf_from[stale] = cur[stale]
            self._xf_t0[stale] = t
            self._stale_since[stale] = np.nan
        first = ok & ~self._ever
        if first.any():  # the very first value also ramps in, from 0
            self._xf_from[first] = 0.0
            self._xf_t0[first] = t
        self._ever |= ok
        self._live[ok] = v[ok]
        self._t_fresh[ok] = t

    def _current(self, t: float) -> np.ndarray:
        """Output at time t (updates the stale bookkeeping)."""
        went_stale = self._ever & np.isnan(self._stale_since) & (t - self._t_fresh > self.timeout_s)
        if went_stale.any():
            # hold what was being output when the last fresh value came
            self._held[went_stale] = self._out_at_fresh(went_stale, t)
            self._stale_since[went_stale] = self._t_fresh[went_stale] + self.timeout_s
            self._xf_t0[went_stale] = np.nan
        out = np.zeros(self.n)
        w = np.zeros(self.n)
        stale = ~np.isnan(self._stale_since)
        if stale.any():
            f = np.clip(1.0 - (t - self._stale_since[stale]) / self.fade_s, 0.0, 1.0)
            out[stale] = self._held[stale] * f
        live = self._ever & ~stale
        if live.any():
            r = np.ones(self.n)
            xf = live & ~np.isnan(self._xf_t0)
            if xf.any():
                r[xf] = np.clip((t - self._xf_t0[xf]) / self.fade_s, 0.0, 1.0)
                done = xf & (r >= 1.0)
                self._xf_t0[done] = np.nan
            out[live] = (1.0 - r[live]) * self._xf_from[live] + r[live] * self._live[live]
            w[live] = r[live]
        self._weight = w
        return out

    def _out_at_fresh(self, mask: np.ndarray, t: float) -> np.ndarray:
        # the output just before going stale: the live value (or the cross-fade's state)
        r = np.ones(self.n)
        xf = mask & ~np.isnan(self._xf_t0)
        if xf.any():
            t_f = self._t_fresh[xf] + self.timeout_s
            r[xf] = np.clip((t_f - self._xf_t0[xf]) / self.fade_s, 0.0, 1.0)
        held = (1.0 - r) * self._xf_from + r * self._live
        return held[mask]

    def output(self, *, now: float | None = None) -> np.ndarray:
        """The value to use now (continuous in time), updating :attr:`status`."""
        t = self._clock() if now is None else float(now)
        out = self._current(t)
        stale = ~np.isnan(self._stale_since)
        if not self._ever.any():
            status = WatchdogStatus.WAITING
        elif stale.any():
            faded = stale & (t - self._stale_since >= self.fade_s)
            status = WatchdogStatus.FADED if faded.any() else WatchdogStatus.HOLD
        elif (~np.isnan(self._xf_t0)).any():
            status = WatchdogStatus.RECOVERING
        else:
            status = WatchdogStatus.LIVE
        if self._t_last_out is not None and status in (WatchdogStatus.HOLD, WatchdogStatus.FADED):
            self.stale_s += max(0.0, t - self._t_last_out)
        self._t_last_out = t
        if status != self._status:
            self._report(self._status, status, t)
            self._status = status
        return out

    def _report(self, old: str, new: str, t: float) -> None:
        if new == WatchdogStatus.HOLD:
            self.timeouts += 1
            log.warning(
                "%s: no fresh data for %.0f ms: holding the last value and fading it out "
                "over %.0f ms",
                self.name,
                self.timeout_s * 1e3,
                self.fade_s * 1e3,
            )
        elif new == WatchdogStatus.FADED:
            log.warning("%s: faded out: the vision-dependent term is 0", self.name)
        elif new == WatchdogStatus.RECOVERING:
            log.warning("%s: data is back: fading the term back in", self.name)
        elif new == WatchdogStatus.LIVE and old != WatchdogStatus.WAITING:
            log.info("%s: live again", self.name)
