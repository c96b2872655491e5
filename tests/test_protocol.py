"""The feedback datagram: documented offsets, round trip, rejection, and a C decoder (gcc)."""

from __future__ import annotations

import math
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest

from stvision import protocol as P
from stvision.errors import UserError
from stvision.records import Feedback, State, nan_state

REPO = Path(__file__).resolve().parents[1]


def _random_feedback(rng: np.random.Generator, names: list[str], seq: int) -> Feedback:
    states = {}
    for n in names:
        if rng.random() < 0.25:
            states[n] = nan_state(seq, 0.0, n)
        else:
            v = rng.normal(0, 100, 6)
            states[n] = State(seq, 1.5, n, *v, np.abs(rng.normal(0, 1, 6)), True)
    cap = int(rng.integers(1, 2**62))
    return Feedback(seq, int(rng.integers(0, 10**9)), float(rng.normal()), states, cap, cap + 7)


def test_layout_matches_documented_offsets() -> None:
    """Independent of the Struct: bytes at the offsets the docs give."""
    st = State(3, 0.5, "b", 1.25, -2.5, 3.0, 4.0, 5.0, 6.0, np.arange(1, 7) / 8, True)
    fb = Feedback(41, 1234, 0.75, {"b": st}, 111_222_333, 0)
    data = P.encode(fb, ["a", "b"], t_publish_ns=999, t_wall_ns=-5, flags=P.FLAG_PREDICTED)
    assert len(data) == 72 + 2 * 112
    u = lambda fmt, off: struct.unpack_from("<" + fmt, data, off)[0]  # noqa: E731
    assert data[:4] == b"STVF" and u("H", 4) == 1 and u("H", 6) == 72
    assert u("H", 8) == 2 and u("H", 10) == 112 and u("I", 12) == P.FLAG_PREDICTED
    assert u("Q", 16) == 41 and u("q", 24) == 1234 and u("Q", 32) == 111_222_333
    assert u("Q", 40) == 999 and u("q", 48) == -5 and u("d", 56) == 0.75
    crc = u("I", 64)
    zeroed = bytearray(data)
    zeroed[64:68] = b"\0\0\0\0"
    assert crc == zlib.crc32(zeroed) != 0
    a, b = 72, 72 + 112
    assert u("I", a) == 0 and u("H", a + 8) == 0 and math.isnan(u("d", a + 16))  # missing
    assert u("I", b) == 1 and u("I", b + 4) == P.name_hash("b")
    assert u("H", b + 8) == P.TS_VALID | P.TS_MEASURED
    assert [u("d", b + 16 + 8 * k) for k in range(6)] == [1.25, -2.5, 3.0, 4.0, 5.0, 6.0]
    assert [u("d", b + 64 + 8 * k) for k in range(6)] == list(np.arange(1, 7) / 8)
    # FNV-1a reference values (published test vectors)
    assert P.name_hash("") == 0x811C9DC5 and P.name_hash("a") == 0xE40C292C


def test_roundtrip_random() -> None:
    rng = np.random.default_rng(7)
    names = ["ground", "table", "floor1", "floor2"]
    enc = P.Encoder(names, reference="ground")
    for seq in range(200):
        fb = _random_feedback(rng, names, seq)
        dg = P.decode(enc.encode(fb, t_wall_ns=seq))
        assert (dg.seq, dg.frame, dg.t_capture_ns, dg.t_publish_ns, dg.t_wall_ns) == (
            fb.seq,
            fb.frame,
            fb.t_capture_ns,
            fb.t_publish_ns,
            seq,
        )
        assert dg.t_s == fb.t_s
        back = dg.to_feedback(names)
        for i, n in enumerate(names):
            r, st = dg.targets[i], fb.states[n]
            assert r.index == i and bool(r.status & P.TS_REFERENCE) == (n == "ground")
            assert r.valid == st.valid == back.states[n].valid
            if st.valid:
                assert (r.x_mm, r.vy_mm_s, r.ay_mm_s2) == (st.x_mm, st.vy_mm_s, st.ay_mm_s2)
                assert np.array_equal(back.states[n].std, st.std)
            else:
                assert math.isnan(r.x_mm) and math.isnan(r.age_ms)


def test_end_of_stream_invalidates_everything() -> None:
    st = State(0, 0.0, "a", 1.0, 2.0)
    dg = P.decode(P.encode(Feedback(0, 0, 0.0, {"a": st}), ["a"], flags=P.FLAG_END_OF_STREAM))
    assert dg.end_of_stream and not dg.targets[0].valid


def test_rejects_foreign_and_malformed() -> None:
    good = P.encode(Feedback(5, 5, 0.0, {"a": State(5, 0.0, "a", 1.0, 2.0)}), ["a"])
    P.decode(good)
    with pytest.raises(P.ForeignDatagram):
        P.decode(b"hello world, not ours")
    with pytest.raises(P.ForeignDatagram):
        P.decode(b"")
    bad = []
    bad.append(good[:-1])  # truncated
    bad.append(good + b"\0")  # trailing byte
    bad.append(good[:40])  # short header
    flipped = bytearray(good)
    flipped[100] ^= 0x01  # payload corruption -> CRC
    bad.append(bytes(flipped))
    ver = bytearray(good)
    ver[4] = 2  # other version
    bad.append(bytes(ver))
    count = bytearray(good)
    count[8] = 3  # claims 3 targets
    bad.append(bytes(count))
    for b in bad:
        with pytest.raises(P.ProtocolError) as e:
            P.decode(b)
        assert not isinstance(e.value, P.ForeignDatagram)
    # CRC 0 means "not computed": accepted
    nocrc = P.Encoder(["a"], crc=False).encode(Feedback(5, 5, 0.0, {}))
    assert P.decode(nocrc).targets[0].valid is False


def test_parse_udp_url() -> None:
    assert P.parse_udp_url("udp://127.0.0.1:9870") == ("127.0.0.1", 9870)
    assert P.parse_udp_url("udp://:5000") == ("127.0.0.1", 5000)
    assert P.parse_udp_url("10.0.0.2:1") == ("10.0.0.2", 1)
    assert P.parse_udp_url("udp://[::1]:7") == ("::1", 7)
    for bad in ("tcp://a:1", "udp://host", "udp://h:x", "udp://h:70000"):
        with pytest.raises(UserError):
            P.parse_udp_url(bad)
    with pytest.raises(UserError):
        P.Encoder(["a", "a"])


@pytest.fixture(scope="module")
def c_reader(tmp_path_factory) -> Path:
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        pytest.skip("no C compiler")
    exe = tmp_path_factory.mktemp("c") / "udp_reader"
    src = REPO / "datasets" / "udp_reader_example.c"
    cmd = [gcc, "-O1", "-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic"]
    cmd += ["-I", str(P.c_header_path().parent), str(src), "-o", str(exe)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=60)
    return exe


def _parse_c_output(text: str) -> list[tuple]:
    out: list[tuple] = []
    for line in text.splitlines():
        f = line.split()
        if f[0] == "E":
            out.append(("E", int(f[1])))
        elif f[0] == "D":
            out.append(("D", *map(int, f[1:7]), float(f[7]), int(f[8]), []))
        elif f[0] == "T":
            out[-1][-1].append((*map(int, f[1:4]), *map(float, f[4:])))
    return out


def test_c_decoder_agrees_with_python(c_reader: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    names = ["ref", "table", "floor1", "floor2", "x" * 40]
    enc = P.Encoder(names, reference="ref")
    files, expect = [], []
    for seq in range(40):
        fb = _random_feedback(rng, names[: 1 + seq % 5], seq)
        data = enc.encode(fb, t_wall_ns=int(rng.integers(-(2**62), 2**62)), flags=seq % 8)
        if seq % 10 == 9:  # some malformed / foreign ones
            data = data[:-3] if seq % 20 == 9 else b"XXXX" + data[4:]
        p = tmp_path / f"{seq}.bin"
        p.write_bytes(data)
        files.append(str(p))
        try:
            expect.append(P.decode(data))
        except P.ProtocolError as exc:
            expect.append(exc)
    res = subprocess.run(
        [str(c_reader), "--file", *files], capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 0, res.stderr
    got = _parse_c_output(res.stdout)
    assert len(got) == len(expect)
    for g, e in zip(got, expect, strict=True):
        if isinstance(e, Exception):
            assert g[0] == "E"
            assert g[1] == (-1 if isinstance(e, P.ForeignDatagram) else -3)
            continue
        assert g[0] == "D"
        assert (g[1], g[2], g[3], g[4], g[5], g[6]) == (
            e.seq,
            e.frame,
            e.flags,
            e.t_capture_ns,
            e.t_publish_ns,
            e.t_wall_ns,
        )
        assert g[7] == e.t_s and g[8] == len(e.targets)
        for ct, pt in zip(g[9], e.targets, strict=True):
            assert ct[:3] == (pt.index, pt.name_hash, pt.status)
            pvals = (pt.x_mm, pt.y_mm, pt.vx_mm_s, pt.vy_mm_s, pt.ax_mm_s2, pt.ay_mm_s2, *pt.std)
            for a, b in zip(ct[4:], pvals, strict=True):
                assert (math.isnan(a) and math.isnan(b)) or a == b
    # the C FNV-1a hash agrees too (name hashes of the names above were compared)
    assert {t[1] for g in got if g[0] == "D" for t in g[9]} <= {P.name_hash(n) for n in names}


_C_AUTH = r"""
#include <stdio.h>
#include <stdlib.h>
#include "stvision_feedback.h"
/* argv: KEYFILE DATAGRAM... -> per datagram: "<verify> <hex HMAC-SHA256 of the raw bytes>"
   then the session filter's verdicts over the datagrams in order: "S <rc>" */
int main(int argc, char **argv)
{
    static uint8_t key[256], buf[STVF_MAX_DATAGRAM];
    FILE *f = fopen(argv[1], "rb");
    size_t kn = fread(key, 1, sizeof key, f);
    fclose(f);
    stvf_stream st;
    stvf_stream_init(&st, 1.0);
    for (int a = 2; a < argc; ++a) {
        f = fopen(argv[a], "rb");
        size_t n = fread(buf, 1, sizeof buf, f);
        fclose(f);
        uint8_t mac[32];
        stvf_hmac_sha256(key, kn, buf, n, 0, 0, mac);
        printf("%d ", stvf_verify_hmac(buf, n, key, kn));
        for (int i = 0; i < 32; ++i) printf("%02x", mac[i]);
        stvf_header h;
        stvf_target t[1];
        int rc = stvf_parse(buf, n, &h, t, 0);
        printf(" S %d\n", rc < 0 ? rc : stvf_stream_accept(&st, &h, 0.001 * a));
    }
    return 0;
}
"""


def test_c_hmac_and_session_filter_agree_with_python(tmp_path: Path) -> None:
    """The header's SHA-256/HMAC (written from FIPS 180-4 and RFC 2104) against Python's
    hmac module, and its session filter against stvision.stream_guard, on the same bytes."""
    import hashlib
    import hmac

    from stvision.stream_guard import StreamGuard

    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        pytest.skip("no C compiler")
    src = tmp_path / "auth.c"
    src.write_text(_C_AUTH)
    exe = tmp_path / "auth"
    cmd = [gcc, "-O1", "-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic"]
    subprocess.run(
        [*cmd, "-I", str(P.c_header_path().parent), str(src), "-o", str(exe)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    rng = np.random.default_rng(5)
    key = bytes(rng.integers(0, 256, 70, dtype=np.uint8))  # longer than a block: hashed
    (tmp_path / "key").write_bytes(key)
    good, other = P.Encoder(["a", "b"], key=key, session=11), P.Encoder(["a"], session=12)
    wrong = P.Encoder(["a", "b"], key=b"another key, 16+ bytes", session=11)
    seq = [(good, 0), (good, 1), (other, 0), (good, 1), (good, 2), (wrong, 3), (good, 9)]
    datagrams, files = [], []
    for k, (enc, s) in enumerate(seq):
        fb = _random_feedback(rng, list(enc.names), s)
        d = enc.encode(fb)
        datagrams.append(d)
        files.append(tmp_path / f"{k}.bin")
        files[-1].write_bytes(d)
    out = subprocess.run(
        [str(exe), str(tmp_path / "key"), *map(str, files)],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout.split("\n")
    guard = StreamGuard(limits=None)
    for line, d in zip(out, datagrams, strict=False):
        verify, mac, _, s_rc = line.split()
        assert mac == hmac.new(key, d, hashlib.sha256).hexdigest()
        try:
            P.decode(d, key=key)
            py_ok = True
        except P.ProtocolError:
            py_ok = False
        assert (verify == "0") == py_ok
        why = guard.check(P.decode(d), ("127.0.0.1", 1), 0.0)
        assert {"": "0", "stale": "-8", "session": "-9"}[why] == s_rc
