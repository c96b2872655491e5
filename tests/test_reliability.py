"""Fault injection: forged, replayed and stray datagrams, SIGTERM, a full disk, a damaged
recording. Every datagram is sent to loopback (127.0.0.1) only."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from stvision import protocol as P
from stvision.feedback_client import FeedbackReceiver
from stvision.recording import read_recording, recover
from stvision.records import Feedback, State
from stvision.sinks.mcap import McapSink
from stvision.sinks.udp import UdpSink
from stvision.stream_guard import Limits

NAMES = ["floor1", "floor2"]


def _fb(i: int, a: float = 100.0) -> Feedback:
    st = {n: State(i, i / 240, n, 1.0, 0.0, 10.0, 0.0, a, 0.0, np.full(6, 0.1)) for n in NAMES}
    return Feedback(i, i, i / 240, st, time.monotonic_ns())


def _drain(rx: FeedbackReceiver, idle_s: float = 0.3) -> list[P.Datagram]:
    out = []
    while (got := rx.recv(timeout_s=idle_s)) is not None:
        out.append(got[0])
    return out


def test_forged_datagrams_from_another_sender_never_reach_the_consumer() -> None:
    """The attack of the issue: seq from 1, 1e7 mm/s², CRC 0, from another local socket."""
    with FeedbackReceiver(require_crc=True) as rx:
        forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fenc = P.Encoder(NAMES, crc=False)
        with UdpSink(f"udp://127.0.0.1:{rx.address[1]}", NAMES, final_datagrams=0) as real:
            for i in range(50):
                real.write(_fb(i))
                forger.sendto(fenc.encode(_fb(i + 1, a=1e7)), rx.address)
            got = _drain(rx)
        forger.close()
    assert len(got) == 50
    assert all(abs(t.ax_mm_s2) < 1e3 for d in got for t in d.targets)
    st = rx.stats
    assert st.malformed == 50  # no CRC: refused before the sender is even looked at
    assert st.received == 50 and st.lost == 0


def test_forged_datagrams_with_crc_and_the_wrong_port_are_rejected() -> None:
    with FeedbackReceiver() as rx:
        forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fenc = P.Encoder(NAMES)
        with UdpSink(f"udp://127.0.0.1:{rx.address[1]}", NAMES, final_datagrams=0) as real:
            real.write(_fb(0))
            _drain(rx, 0.1)
            for i in range(20):
                forger.sendto(fenc.encode(_fb(1000 + i, a=1e7)), rx.address)
                real.write(_fb(i + 1))
            got = _drain(rx)
        forger.close()
    assert [d.seq for d in got] == list(range(1, 21))
    assert rx.stats.wrong_sender == 20


def test_replayed_and_duplicated_datagrams_are_rejected() -> None:
    with FeedbackReceiver() as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        enc = P.Encoder(NAMES)
        sent = [enc.encode(_fb(i)) for i in range(30)]
        for d in sent[:20]:
            tx.sendto(d, rx.address)
        for d in sent[5:10]:  # a replay of what was already used
            tx.sendto(d, rx.address)
        tx.sendto(sent[19], rx.address)  # a duplicate
        for d in sent[20:]:
            tx.sendto(d, rx.address)
        got = _drain(rx)
        tx.close()
    assert [d.seq for d in got] == list(range(30))
    assert rx.stats.duplicate_or_late == 6


def test_a_stray_end_of_stream_does_not_stop_the_stream() -> None:
    with FeedbackReceiver() as rx:
        with UdpSink(f"udp://127.0.0.1:{rx.address[1]}", NAMES) as real:
            other = P.Encoder(NAMES)  # another session (an earlier run's late datagram)
            for i in range(100):
                real.write(_fb(i))
                if i == 40:
                    stray = real.encoder.encode(
                        Feedback(3, 3, 0.0, {}), flags=P.FLAG_END_OF_STREAM
                    )  # this session, an old sequence number
                    real.send_bytes(stray)
                    real.send_bytes(
                        other.encode(Feedback(41, 41, 0.0, {}), flags=P.FLAG_END_OF_STREAM)
                    )
        got = _drain(rx)
    eos = [d for d in got if d.end_of_stream]
    assert len(got) - len(eos) == 100 and len(eos) == 3  # the real end: 3 datagrams
    assert all(d.seq >= 100 for d in eos)
    assert rx.stats.duplicate_or_late == 1 and rx.stats.wrong_session == 1


def test_a_restarted_publisher_is_a_new_announced_session_and_old_ones_stay_out() -> None:
    with FeedbackReceiver(session_timeout_s=0.2) as rx:
        url = f"udp://127.0.0.1:{rx.address[1]}"
        first = UdpSink(url, NAMES)
        for i in range(10):
            first.write(_fb(i))
        first.close()  # end of stream
        old = [first.encoder.encode(_fb(i)) for i in range(3)]
        with UdpSink(url, NAMES, final_datagrams=0) as second:  # a new port, a new session
            for i in range(10):
                second.write(_fb(i))
            # the first run's datagrams replayed from the second's socket: refused
            for d in old:
                second.send_bytes(d)
            # a third publisher while the second is live: refused
            with UdpSink(url, NAMES, final_datagrams=0) as third:
                third.write(_fb(0))
            got = _drain(rx)
    data = [d for d in got if not d.end_of_stream]
    assert len(data) == 20 and rx.stats.sessions == 2
    assert rx.stats.wrong_session == 3 and rx.stats.wrong_sender == 1
    assert any("new session" in e for e in rx.guard.events)


def test_implausible_values_are_passed_on_invalid() -> None:
    lim = Limits(x_mm=500, v_mm_s=5000, a_mm_s2=50_000)
    with FeedbackReceiver(limits=lim, per_target={"floor2": Limits(500, 5000, 1000)}) as rx:
        with UdpSink(f"udp://127.0.0.1:{rx.address[1]}", NAMES, final_datagrams=0) as tx:
            tx.write(_fb(0, a=100.0))
            tx.write(_fb(1, a=1e7))
            tx.write(_fb(2, a=math.inf))
            tx.write(_fb(3, a=5000.0))  # floor1 fine, floor2 over its own limit
            got = _drain(rx)
    assert [[t.valid for t in d.targets] for d in got] == [
        [True, True],
        [False, False],
        [False, False],
        [True, False],
    ]
    assert math.isnan(got[1].targets[0].ax_mm_s2) and rx.stats.implausible == 5


def test_hmac_mode_accepts_only_the_right_key() -> None:
    key = b"0123456789abcdef-shared-key"
    with FeedbackReceiver(key=key) as rx:
        url = f"udp://127.0.0.1:{rx.address[1]}"
        with UdpSink(url, NAMES, final_datagrams=0, key=b"another key of 16+ bytes") as wrong:
            wrong.write(_fb(0))
        with UdpSink(url, NAMES, final_datagrams=0) as plain:
            plain.write(_fb(0))
        _drain(rx, 0.2)
        with UdpSink(url, NAMES, final_datagrams=0, key=key, session=7) as good:
            for i in range(5):
                good.write(_fb(i))
            tampered = bytearray(good.encoder.encode(_fb(5)))
            tampered[P.AUTH_HEADER_SIZE + 48] ^= 0x01  # floor1's ax_mm_s2, CRC fixed up
            tampered[64:68] = bytes(4)
            import struct
            import zlib

            struct.pack_into("<I", tampered, 64, zlib.crc32(bytes(tampered)))
            good.send_bytes(bytes(tampered))
            got = _drain(rx)
    assert [d.seq for d in got] == list(range(5)) and all(d.authenticated for d in got)
    assert rx.stats.unauthenticated == 3


def test_old_receivers_read_the_new_layout() -> None:
    """The first revision's checks (version 1, header_size >= 72, targets at header_size)
    accept both plain and authenticated datagrams, and read the same values."""
    for key in (None, b"k" * 16):
        data = P.Encoder(NAMES, key=key).encode(_fb(3, a=123.5))
        ver, hsize, count, tsize = np.frombuffer(data[4:12], "<u2")
        assert ver == 1 and hsize >= 72 and len(data) == hsize + count * tsize
        ax = np.frombuffer(data[hsize + 48 : hsize + 56], "<f8")[0]
        assert ax == 123.5


_VALID = P.Encoder(NAMES, reference="floor1").encode(_fb(7))


@settings(max_examples=400, deadline=None)
@given(hs.binary(max_size=600))
def test_random_bytes_are_rejected_cleanly(data: bytes) -> None:
    try:
        dg = P.decode(data, require_crc=True)
    except P.ProtocolError:
        return
    assert dg.version == 1 and len(dg.targets) <= P.MAX_TARGETS  # pragma: no cover


@settings(max_examples=400, deadline=None)
@given(hs.lists(hs.tuples(hs.integers(0, len(_VALID) - 1), hs.integers(1, 255)), max_size=4),
       hs.integers(0, len(_VALID)))  # fmt: skip
def test_mutations_of_a_valid_datagram_are_rejected_or_exact(flips, cut: int) -> None:
    data = bytearray(_VALID)
    for i, x in flips:
        data[i] ^= x
    data = bytes(data[:cut]) if cut < len(_VALID) else bytes(data)
    try:
        dg = P.decode(data, require_crc=True)
    except P.ProtocolError:
        return
    # accepted only when the CRC still matches: then it is the datagram as sent
    assert data == _VALID and dg.seq == 7 and len(dg.targets) == 2


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _stvision(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "stvision.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


@pytest.mark.slow
def test_sigterm_on_live_finalises_the_recording_and_ends_the_stream(tmp_path: Path) -> None:
    rec = tmp_path / "run.mcap"
    with FeedbackReceiver() as rx:
        p = _stvision(
            "live", "--source", "synthetic", "--synthetic-frames", "8", "--synthetic-size",
            "320x240", "--fps", "60", "--publish", f"udp://127.0.0.1:{rx.address[1]}",
            "--record", str(rec),
        )  # fmt: skip
        try:
            t0 = time.monotonic()
            n = 0
            while n < 30 and time.monotonic() - t0 < 120:
                if rx.recv(timeout_s=1.0) is not None:
                    n += 1
            p.send_signal(signal.SIGTERM)
            out, err = p.communicate(timeout=60)
        finally:
            p.kill()
        got = _drain(rx, 1.0)
    assert n == 30, err
    assert p.returncode == 143, err
    assert "ended by interrupt" in out
    assert sum(d.end_of_stream for d in got) == 3
    assert read_recording(rec).complete and not (tmp_path / "run.mcap.part").exists()


@pytest.mark.slow
def test_live_record_on_a_full_disk_keeps_the_feed(full_fs: Path) -> None:
    rec = full_fs / "run.mcap"
    with FeedbackReceiver() as rx:
        p = _stvision(
            "live", "--source", "synthetic", "--synthetic-frames", "8", "--synthetic-size",
            "320x240", "--fps", "120", "--max-frames", "400", "--publish",
            f"udp://127.0.0.1:{rx.address[1]}", "--record", str(rec),
        )  # fmt: skip
        got = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            r = rx.recv(timeout_s=2.0)
            if r is None and p.poll() is not None:
                break
            if r is not None:
                got.append(r[0])
                if r[0].end_of_stream and sum(d.end_of_stream for d in got) == 3:
                    break
        out, err = p.communicate(timeout=60)
    assert sum(not d.end_of_stream for d in got) == 400, err  # every frame was published
    assert p.returncode == 2 and "the feed went on" in err
    assert "source error" not in out + err
    assert not rec.exists()


def _synth_video(tmp: Path, seconds: float) -> Path:
    code = subprocess.run(
        [sys.executable, "-m", "stvision.cli", "synth", "-o", str(tmp / "scene"), "--duration-s",
         str(seconds), "--fps", "30", "--resolution", "640x480", "--size-mm", "120",
         "--no-progress"],
        capture_output=True, timeout=600,
    ).returncode  # fmt: skip
    assert code == 0
    return tmp / "scene"


@pytest.mark.slow
def test_sigterm_on_extract_writes_what_was_measured(tmp_path: Path) -> None:
    scene = _synth_video(tmp_path, 40.0)
    out = tmp_path / "r.csv"
    p = _stvision(
        "-v", "extract", str(scene / "video.mkv"), "--camera", str(scene / "camera.yaml"),
        "--targets", str(scene / "targets.yaml"), "-o", str(out),
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        # the signal is sent once the video is open (its INFO line), so it lands while the
        # frames are tracked on any machine: 1200 frames take several seconds
        head = []
        for line in p.stderr:
            head.append(line)
            if "video.mkv:" in line:
                break
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        stdout, err = p.communicate(timeout=300)
    finally:
        p.kill()
    err = "".join(head) + err
    if p.returncode == 0:
        pytest.skip("the extraction finished before the signal")
    assert p.returncode == 143, err
    rows = out.read_text().splitlines()
    frames = {int(r.split(",")[0]) for r in rows[1:]}
    assert 0 < len(frames) < 1200 and frames == set(range(len(frames)))
    assert "INTERRUPTED" in stdout


def test_recover_skips_a_damaged_chunk_and_counts_what_was_lost(tmp_path: Path) -> None:
    names = ["a", "b", "c"]
    good = tmp_path / "good.mcap"
    with McapSink(good, names) as sink:
        for i in range(900):
            st = {n: State(i, i / 240, n, 0.1 * i, 0.2, 1.0, 2.0, 3.0, 4.0) for n in names}
            sink.write(Feedback(i, i, i / 240, st, 10**9 + i))
    data = bytearray(good.read_bytes())
    chunks, pos = [], 8
    while data[pos] != 0x0F:  # up to the data-end record
        length = int.from_bytes(data[pos + 1 : pos + 9], "little")
        if data[pos] == 0x06:
            chunks.append(pos)
        pos += 9 + length
    bad = bytearray(data)
    bad[chunks[3] + 80] ^= 0xFF  # one flipped byte inside chunk 4
    (tmp_path / "bad.mcap").write_bytes(bad)
    rep = recover(tmp_path / "bad.mcap", tmp_path / "fixed.mcap")
    fixed = read_recording(tmp_path / "fixed.mcap")
    import json

    # independent truth: the messages missing from the copy, in the order they were written
    order = sorted(
        3 * (m := json.loads(x.data))["frame"] + names.index(m["target"]) for x in fixed.messages
    )
    missing = sorted(set(range(2700)) - set(order))
    assert missing == list(range(missing[0], missing[-1] + 1)) and order[-1] == 2699
    lost = len(missing)
    assert rep.messages == len(fixed.messages) == 2700 - lost
    assert len(rep.damage) == 1 and rep.damage[0].chunk == 4 and rep.chunks == len(chunks)
    assert rep.damage[0].messages_lost == lost == rep.messages_lost
    assert f"chunk 4 of {len(chunks)} corrupt: {lost} messages lost" in rep.text()


def test_recover_clear_errors(tmp_path: Path, capsys) -> None:
    from stvision.cli import main

    (tmp_path / "empty.mcap").write_bytes(b"")
    assert main(["recover", str(tmp_path / "empty.mcap"), "-o", str(tmp_path / "o.mcap")]) == 2
    assert "empty" in capsys.readouterr().err
    good = tmp_path / "g.mcap"
    with McapSink(good, ["a"]) as s:
        s.write(Feedback(0, 0, 0.0, {"a": State(0, 0.0, "a", 1.0, 2.0)}))
    d = tmp_path / "D"
    d.mkdir()
    assert main(["recover", str(good), "-o", str(d), "--force"]) == 2
    assert "folder" in capsys.readouterr().err and list(d.iterdir()) == []
    assert not list(tmp_path.glob("*.part"))
