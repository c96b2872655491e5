"""UDP publisher and receiver on loopback: delivery, binding, never blocking, faults."""

from __future__ import annotations

import errno
import math
import socket
import time

import numpy as np
import pytest

from stvision import protocol as P
from stvision.errors import UserError
from stvision.feedback_client import FeedbackReceiver
from stvision.records import Feedback, Observation, State
from stvision.sinks.base import Sink
from stvision.sinks.udp import UdpSink

NAMES = ["table", "floor1"]


def _fb(i: int) -> Feedback:
    st = {
        n: State(i, i / 100, n, float(i), -float(i), 1.0, 2.0, 3.0, 4.0, np.ones(6)) for n in NAMES
    }
    return Feedback(i, i, i / 100, st, time.monotonic_ns())


def _recv_all(rx: FeedbackReceiver, n: int, timeout_s: float = 30.0) -> list[P.Datagram]:
    """The first ``n`` datagrams (fewer only if they do not come within ``timeout_s``, a
    safety net: loopback delivers them at once)."""
    out = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        got = rx.recv(timeout_s=0.05)
        if got:
            out.append(got[0])
    return out


def test_delivery_order_latency_and_end_of_stream() -> None:
    with FeedbackReceiver("udp://127.0.0.1:0") as rx:
        host, port = rx.address
        sink = UdpSink(f"udp://{host}:{port}", NAMES, final_datagrams=2)
        assert isinstance(sink, Sink)
        with sink:
            assert sink.local_address[0] == "127.0.0.1"  # bound nowhere else
            for i in range(50):
                obs = {"floor1": Observation(i, 0.0, "floor1", 1.0, 1.0, valid=i % 2 == 0)}
                sink.write(_fb(i), obs)
        got = _recv_all(rx, 52)
        assert [d.seq for d in got] == list(range(52))
        assert all(not d.end_of_stream for d in got[:50])
        assert all(d.end_of_stream and not any(t.valid for t in d.targets) for d in got[50:])
        assert got[49].frame == 49 and got[49].targets[0].x_mm == 49.0
        assert [bool(d.targets[1].status & P.TS_MEASURED) for d in got[:4]] == [1, 0, 1, 0]
        for d in got[:50]:
            assert d.t_capture_ns <= d.t_publish_ns <= time.monotonic_ns()
        st = rx.stats
        assert st.received == 52 and st.lost == 0 and st.end_of_stream == 2
        lat = st.latency_summary()
        assert lat["n"] == 50 and 0 < lat["median"] <= lat["max"] < math.inf


def test_error_exit_flags_source_error() -> None:
    with FeedbackReceiver() as rx:
        with pytest.raises(RuntimeError):
            with UdpSink(f"udp://127.0.0.1:{rx.address[1]}", NAMES, final_datagrams=1) as s:
                s.write(_fb(0))
                raise RuntimeError("camera unplugged")
        got = _recv_all(rx, 2)
        assert got[-1].flags & P.FLAG_END_OF_STREAM and got[-1].flags & P.FLAG_SOURCE_ERROR


def test_receiver_counts_foreign_malformed_and_loss() -> None:
    with FeedbackReceiver() as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            enc = P.Encoder(NAMES)
            seqs = [0, 1, 2, 5, 6, 4, 9]  # 3, 7, 8 never sent; 4 arrives late
            for k, s in enumerate(seqs):
                tx.sendto(enc.encode(_fb(s)), rx.address)
                if k == 2:
                    tx.sendto(b"GET / HTTP/1.1\r\n\r\n", rx.address)  # foreign
                    tx.sendto(enc.encode(_fb(99))[:-8], rx.address)  # malformed (truncated)
                    bad = bytearray(enc.encode(_fb(98)))
                    bad[90] ^= 0xFF  # corrupted (CRC)
                    tx.sendto(bytes(bad), rx.address)
        finally:
            tx.close()
        # the late datagram (4) is rejected: a consumer never sees a sequence number go back
        got = _recv_all(rx, len(seqs) - 1)
        assert [d.seq for d in got] == [0, 1, 2, 5, 6, 9]
        st = rx.stats
        assert (st.foreign, st.malformed, st.received) == (1, 2, len(seqs) - 1)
        assert st.lost == 4 and st.duplicate_or_late == 1  # 3, 4, 7, 8 never used
        assert st.loss_pct == pytest.approx(40.0)


def test_slow_consumer_never_blocks_publisher() -> None:
    """A receiver that never reads, with a tiny buffer: every write returns, the excess is
    dropped (by us on EAGAIN, or by the kernel) and counted, nothing queues up."""
    slow = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.bind(("127.0.0.1", 0))
        names = [f"t{k}" for k in range(8)]
        st = {n: State(0, 0.0, n, 1.0, 2.0) for n in names}
        with UdpSink(f"udp://127.0.0.1:{slow.getsockname()[1]}", names, sndbuf=4096) as sink:
            assert not sink._sock.getblocking()  # a full buffer raises EAGAIN, never waits
            for i in range(3000):
                sink.write(Feedback(i, i, 0.0, st))
            assert sink.stats.sent + sink.stats.dropped == 3000
        n_queued = 0
        slow.setblocking(False)
        while True:
            try:
                slow.recv(65536)
                n_queued += 1
            except BlockingIOError:
                break
        assert n_queued < 100
    finally:
        slow.close()


class _FullSocket:
    """A socket whose send buffer is always full (``send`` raises EAGAIN)."""

    def __init__(self) -> None:
        self.fd = 99

    def send(self, data: bytes) -> int:
        raise BlockingIOError(errno.EAGAIN, "Resource temporarily unavailable")

    def fileno(self) -> int:
        return self.fd

    def close(self) -> None:
        self.fd = -1


def test_full_send_buffer_drops_and_counts() -> None:
    """EAGAIN: the datagram is dropped and counted, the write returns at once."""
    sink = UdpSink("udp://127.0.0.1:9", NAMES, final_datagrams=2)
    sink._sock.close()
    sink._sock = _FullSocket()
    for i in range(5):
        sink.write(_fb(i))
    sink.close()
    assert (sink.stats.sent, sink.stats.dropped) == (0, 7)
    assert "temporarily unavailable" in sink.stats.last_error


def test_nobody_listening_is_not_an_error() -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # now nothing listens there: ICMP port unreachable -> ECONNREFUSED
    with UdpSink(f"udp://127.0.0.1:{port}", NAMES) as sink:
        for i in range(20):
            sink.write(_fb(i))
            time.sleep(0.001)
    assert sink.stats.sent + sink.stats.dropped == 23
    assert sink.stats.dropped >= 1


def test_binds_only_where_asked() -> None:
    with FeedbackReceiver() as rx:
        with UdpSink(f"udp://127.0.0.1:{rx.address[1]}", NAMES) as s:
            assert s.local_address[0] == "127.0.0.1"
            # a connected socket only accepts datagrams from its peer: a stranger
            # sending to the publisher's port gets nothing in
            stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            stranger.sendto(b"x", s.local_address)
            stranger.close()
            time.sleep(0.02)
            with pytest.raises(BlockingIOError):
                s._sock.recv(16)
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        free = probe.getsockname()[1]
        probe.close()
        with UdpSink(f"udp://127.0.0.1:{rx.address[1]}", NAMES, bind=f"127.0.0.1:{free}") as s:
            assert s.local_address == ("127.0.0.1", free)
            s.write(_fb(0))
        got = _recv_all(rx, 1)
        assert got and got[0].seq == 0
    # receiver binds loopback by default
    with FeedbackReceiver("udp://:0") as rx:
        assert rx.address[0] == "127.0.0.1"
    with pytest.raises(UserError):
        UdpSink("tcp://127.0.0.1:1", NAMES)
    with pytest.raises(UserError):
        UdpSink("udp://127.0.0.1:0", NAMES)
