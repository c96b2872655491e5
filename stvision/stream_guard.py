"""What a feedback receiver accepts: one sender, one session at a time, plausible values.

A :class:`StreamGuard` sits between the datagram decoder (:mod:`stvision.protocol`) and
the consumer (a controller, ``stvision listen``). For every well-formed datagram it decides
``accept`` or ``reject`` (with a reason, counted in :class:`GuardStats`), and it marks
implausible target values invalid before they can reach a controller:

Sender
    Only datagrams from the configured sender (``--from HOST[:PORT]``) are accepted. Without
    one, the first sender of a well-formed datagram is pinned (its host and port); a later
    session may come from another port of the same host (a restarted publisher gets a new
    ephemeral port) but never from another host.
Session
    The header's session id (a random number per publisher run) identifies a stream.
    Within the current session sequence numbers must increase; a duplicate or older one is
    rejected (a replay, or a late datagram a controller must not use). A datagram of
    another session is rejected while the current one is alive; a new session is accepted
    once the current one ended (end-of-stream) or has been silent for
    ``session_timeout_s``, and is announced. A session seen before is never accepted again
    (a replay of an earlier run). Session id 0 (a publisher older than sessions) may start
    again after its end or silence.
End of stream
    Accepted only within the current session and in sequence, so a stray end-of-stream
    datagram (another session's, or an old sequence number) cannot stop a consumer.
Plausibility
    A valid target whose value is not finite or exceeds the limits (:class:`Limits`,
    per target or for all) is passed on as invalid (NaN values, ``TS_VALID`` cleared), so
    a controller's watchdog treats it as missing data.

References
----------
Threat model and operating advice: ``docs/live.md`` ("Security of the feedback stream").
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from stvision.errors import UserError
from stvision.protocol import TS_MEASURED, TS_VALID, Datagram, TargetRecord, name_hash

__all__ = ["Limits", "GuardStats", "StreamGuard", "parse_limit", "DEFAULT_LIMITS"]

log = logging.getLogger(__name__)

_NAN6 = (math.nan,) * 6


@dataclass(frozen=True)
class Limits:
    """Largest plausible magnitude of each component of a target's state.

    Attributes
    ----------
    x_mm : float
        Largest ``|x_mm|`` and ``|y_mm|``.
    v_mm_s : float
        Largest ``|vx_mm_s|`` and ``|vy_mm_s|``.
    a_mm_s2 : float
        Largest ``|ax_mm_s2|`` and ``|ay_mm_s2|``.
    """

    x_mm: float = 1000.0
    v_mm_s: float = 10_000.0
    a_mm_s2: float = 200_000.0

    def __post_init__(self) -> None:
        for k in ("x_mm", "v_mm_s", "a_mm_s2"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and v > 0 and not math.isnan(v)):
                raise UserError(f"plausibility limit {k} must be > 0, got {v!r}")

    def violation(self, r: TargetRecord) -> str:
        """Why ``r``'s values are implausible ("" when they are not)."""
        checks = (
            ("x_mm", r.x_mm, self.x_mm),
            ("y_mm", r.y_mm, self.x_mm),
            ("vx_mm_s", r.vx_mm_s, self.v_mm_s),
            ("vy_mm_s", r.vy_mm_s, self.v_mm_s),
            ("ax_mm_s2", r.ax_mm_s2, self.a_mm_s2),
            ("ay_mm_s2", r.ay_mm_s2, self.a_mm_s2),
        )
        for name, v, lim in checks:
            if not math.isfinite(v):
                return f"{name} = {v}"
            if abs(v) > lim:
                return f"|{name}| = {abs(v):.6g} > {lim:g}"
        return ""


#: the default limits (about 1 m, 10 m/s, 20 g: beyond any shake-table floor)
DEFAULT_LIMITS = Limits()


def parse_limit(text: str) -> tuple[str, Limits]:
    """``NAME:X_MM:V_MM_S:A_MM_S2`` (a ``--limit`` option) -> ``(name, Limits)``.

    Raises
    ------
    UserError
        Malformed, or a limit that is not a positive number.
    """
    parts = text.split(":")
    if len(parts) != 4 or not parts[0]:
        raise UserError(f"--limit {text!r}: expected NAME:X_MM:V_MM_S:A_MM_S2")
    try:
        x, v, a = (float(p) for p in parts[1:])
    except ValueError:
        raise UserError(f"--limit {text!r}: the limits must be numbers") from None
    if not all(math.isfinite(q) and q > 0 for q in (x, v, a)):
        raise UserError(f"--limit {text!r}: the limits must be finite and > 0")
    return parts[0], Limits(x, v, a)


@dataclass
class GuardStats:
    """Datagrams a :class:`StreamGuard` rejected, by reason, and the sessions it saw."""

    wrong_sender: int = 0  # from another address than the configured or pinned sender
    stale: int = 0  # sequence number not above the last of the session (replay, late)
    wrong_session: int = 0  # another session while the current one is alive, or an old one
    implausible: int = 0  # target values marked invalid (not finite or over a limit)
    sessions: int = 0  # sessions accepted
    session_ids: list[int] = field(default_factory=list)

    @property
    def rejected(self) -> int:
        """Datagrams rejected (implausible values are target-level, not counted)."""
        return self.wrong_sender + self.stale + self.wrong_session


class StreamGuard:
    """Decide which datagrams reach the consumer (see the module docstring).

    Parameters
    ----------
    sender : (host, port or None) or None
        The only accepted sender (port None: any port of that host); None: pin the first.
    limits : Limits or None
        Limits for every target (None: no plausibility check).
    per_target : mapping of str to Limits
        Limits of named targets (matched by the name's hash, or by ``target<index>``).
    session_timeout_s : float
        Silence after which another session may take over.
    """

    def __init__(
        self,
        sender: tuple[str, int | None] | None = None,
        *,
        limits: Limits | None = DEFAULT_LIMITS,
        per_target: Mapping[str, Limits] | None = None,
        session_timeout_s: float = 1.0,
    ) -> None:
        self.sender = sender
        self.fixed_sender = sender is not None
        self.limits = limits
        self._by_hash = {name_hash(n): lim for n, lim in (per_target or {}).items()}
        self._by_label = dict(per_target or {})
        self.session_timeout_s = float(session_timeout_s)
        self.stats = GuardStats()
        self.session: int | None = None
        self.last_seq: int | None = None
        self.ended = False
        self._t_last = -math.inf
        self._silent = True
        self._seen: set[int] = set()
        self._warned: set[str] = set()
        #: what the guard announced (new sessions, pinning), for the caller to show
        self.events: list[str] = []

    # -- sender --------------------------------------------------------------------------
    def _sender_ok(self, addr: tuple[str, int], new_session: bool) -> bool:
        host, port = addr[0], addr[1]
        if self.sender is None:
            self.sender = (host, port)
            self._event(
                f"pinned the sender {host}:{port} (the first one; --from to choose)", logging.INFO
            )
            return True
        s_host, s_port = self.sender
        if host != s_host:
            return False
        if s_port is None or s_port == port:
            return True
        if not self.fixed_sender and new_session and self._may_take_over():
            self.sender = (host, port)  # a restarted publisher: same host, new port
            return True
        return False

    # -- sessions ------------------------------------------------------------------------
    def _may_take_over(self) -> bool:
        return self.session is None or self.ended or self._silent

    def _event(self, text: str, level: int = logging.WARNING) -> None:
        self.events.append(text)
        log.log(level, "feedback stream: %s", text)

    def check(self, dg: Datagram, addr: tuple[str, int], now_s: float) -> str:
        """``""`` to accept ``dg`` from ``addr`` received at ``now_s``, else the reason
        (``"sender"``, ``"stale"``, ``"session"``); updates the statistics."""
        st = self.stats
        self._silent = now_s - self._t_last > self.session_timeout_s
        same = dg.session == self.session
        # a publisher older than sessions (id 0) starts again from seq 0 after its end
        legacy_restart = (
            same
            and dg.session == 0
            and (self.ended or self._silent)
            and self.last_seq is not None
            and dg.seq <= self.last_seq
        )
        new_session = not same or legacy_restart
        if not self._sender_ok(addr, new_session):
            st.wrong_sender += 1
            self._warn_once(
                "sender",
                f"ignoring datagrams from {addr[0]}:{addr[1]} (not the "
                f"sender {self._sender_text()})",
            )
            return "sender"
        if new_session:
            if not self._may_take_over():
                st.wrong_session += 1
                self._warn_once(
                    "session",
                    f"ignoring datagrams of session {dg.session:#010x}"
                    f" while session {self.session:#010x} is live",
                )
                return "session"
            if dg.session in self._seen and dg.session != 0:
                st.wrong_session += 1
                self._warn_once(
                    "old",
                    f"ignoring datagrams of the earlier session {dg.session:#010x} (a replay?)",
                )
                return "session"
            if self.session is not None:
                why = "ended" if self.ended else "fell silent"
                self._event(
                    f"new session {dg.session:#010x} from {addr[0]}:{addr[1]} (session "
                    f"{self.session:#010x} {why} at seq {self.last_seq}): the publisher "
                    "restarted"
                )
            self.session, self.last_seq, self.ended = dg.session, None, False
            self._seen.add(dg.session)
            st.sessions += 1
            st.session_ids.append(dg.session)
        elif self.last_seq is not None and dg.seq <= self.last_seq:
            st.stale += 1
            return "stale"
        elif self.ended and not dg.end_of_stream:
            st.stale += 1  # only more end-of-stream datagrams follow an end of stream
            return "stale"
        self.last_seq = dg.seq
        self._t_last = now_s
        if dg.end_of_stream:
            self.ended = True
        return ""

    def _sender_text(self) -> str:
        if self.sender is None:
            return "(none yet)"
        h, p = self.sender
        return f"{h}:{p}" if p is not None else f"{h} (any port)"

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning("feedback stream: %s (counting further ones)", text)

    # -- plausibility --------------------------------------------------------------------
    def _limits_for(self, r: TargetRecord) -> Limits | None:
        lim = self._by_hash.get(r.name_hash)
        if lim is None:
            lim = self._by_label.get(f"target{r.index}")
        return lim if lim is not None else self.limits

    def screen(self, dg: Datagram, names: Sequence[str] | None = None) -> Datagram:
        """``dg`` with every implausible valid target marked invalid (values NaN)."""
        out: list[TargetRecord] | None = None
        for i, r in enumerate(dg.targets):
            if not r.valid:
                continue
            lim = self._limits_for(r)
            why = lim.violation(r) if lim is not None else _non_finite(r)
            if not why:
                continue
            if out is None:
                out = list(dg.targets)
            out[i] = dataclasses.replace(
                r,
                status=r.status & ~(TS_VALID | TS_MEASURED),
                x_mm=math.nan,
                y_mm=math.nan,
                vx_mm_s=math.nan,
                vy_mm_s=math.nan,
                ax_mm_s2=math.nan,
                ay_mm_s2=math.nan,
                std=_NAN6,
            )
            self.stats.implausible += 1
            label = names[r.index] if names and r.index < len(names) else f"target{r.index}"
            self._warn_once(
                f"lim{r.index}", f"{label}: implausible value ({why}): passed on as invalid"
            )
        return dg if out is None else dataclasses.replace(dg, targets=tuple(out))


def _non_finite(r: TargetRecord) -> str:
    vals = (r.x_mm, r.y_mm, r.vx_mm_s, r.vy_mm_s, r.ax_mm_s2, r.ay_mm_s2)
    return "" if all(math.isfinite(v) for v in vals) else "a value is not finite"
