"""Live latency at every frame rate, measured by an independent receiver.

`stvision live` runs as its own process (as in the lab), publishing to 127.0.0.1; this
benchmark's receiver decodes the datagrams itself from the layout documented in
docs/live.md (``struct``, not :mod:`stvision.protocol`) and takes, for every datagram with a
valid target after the start-up, ``CLOCK_MONOTONIC at receipt - t_capture_ns`` (one host, one
clock). Sources: the synthetic camera (720p, 4 tags) and an uncompressed AVI replayed with
``--realtime`` (640x360), at 60, 120 and 240 frames/s. The anchor is the sender's own figure
(capture -> ``sendto``, from its summary) in the same run; the UDP hop lies between the two.
"""

from __future__ import annotations

import re
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

RATES = (60, 120, 240)
#: Header: magic, version, header_size, target_count, target_size, flags, seq, frame,
#: t_capture_ns, t_publish_ns, t_wall_ns, t_s, crc32, session (docs/live.md)
HEADER = struct.Struct("<4sHHHHIQqQQqdII")
#: Per target: index, name_hash, status, reserved, age_ms, then 12 float64
TARGET = struct.Struct("<IIHHf12d")
#: Start-up left out: datagrams before the first one with a valid target, plus this long.
SETTLE_S = 0.5


def _receiver(sock: socket.socket, out: list[tuple[int, int, int, bool]], stop) -> None:
    """Record ``(receipt ns, t_capture_ns, seq, any valid)`` per datagram."""
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            data = sock.recv(65536)
        except TimeoutError:
            continue
        except OSError:
            return
        now = time.monotonic_ns()
        if len(data) < HEADER.size:
            continue
        (magic, _v, hsize, n, tsize, flags, seq, _f, t_cap, _tp, _tw, _ts, _crc, _sess) = (
            HEADER.unpack_from(data)
        )
        if magic != b"STVF":
            continue
        valid = any(
            TARGET.unpack_from(data, hsize + k * tsize)[2] & 1
            for k in range(n)
            if hsize + (k + 1) * tsize <= len(data)
        )
        if not flags & 1:  # end of stream datagrams are not frames
            out.append((now, t_cap, seq, valid))


def _session(source: list[str], fps: int, seconds: float) -> dict:
    """One `stvision live` process against this receiver."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    got: list[tuple[int, int, int, bool]] = []
    stop = threading.Event()
    th = threading.Thread(target=_receiver, args=(sock, got, stop), daemon=True)
    th.start()
    argv = [sys.executable, "-m", "stvision", "live", *source, "--fps", str(fps)]
    argv += ["--duration-s", f"{seconds:g}", "--publish", f"udp://127.0.0.1:{port}"]
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=seconds + 120)
    finally:
        time.sleep(0.2)
        stop.set()
        th.join(timeout=2)
        sock.close()
    rec = np.array([(a, b, c, d) for a, b, c, d in got], dtype=np.int64).reshape(-1, 4)
    out: dict = {"rc": p.returncode, "received": len(rec), "err": p.stderr.strip()[-300:]}
    m = re.search(r"latency median ([\d.]+) ms, p99 ([\d.]+) ms", p.stdout)
    out["sender"] = (float(m.group(1)), float(m.group(2))) if m else (np.nan, np.nan)
    ok = np.flatnonzero(rec[:, 3] == 1) if len(rec) else np.array([], int)
    if len(ok) == 0:
        out.update(median=np.nan, p99=np.nan, lost=-1, n=0)
        return out
    t0 = rec[ok[0], 0]
    steady = rec[(rec[:, 0] >= t0 + SETTLE_S * 1e9) & (rec[:, 3] == 1)]
    lat_ms = (steady[:, 0] - steady[:, 1]) * 1e-6
    seqs = rec[:, 2]
    out.update(
        median=float(np.median(lat_ms)) if len(lat_ms) else np.nan,
        p99=float(np.percentile(lat_ms, 99)) if len(lat_ms) else np.nan,
        n=len(lat_ms),
        lost=int(seqs.max() - seqs.min() + 1 - len(np.unique(seqs))),
    )
    return out


def _avi(folder: Path, fps: int, seconds: float) -> list[str]:
    """An uncompressed AVI of the synthetic scene at ``fps``; the live arguments to replay it."""
    from stvision.cli import main

    d = folder / f"scene{fps}"
    argv = ["synth", "-o", str(d), "--codec", "raw", "--fps", str(fps), "--no-progress"]
    argv += ["--duration-s", f"{seconds + 1:g}", "--resolution", "640x360", "--size-mm", "120"]
    if main(argv) != 0:
        raise RuntimeError(f"synth failed for {fps} frames/s")
    return ["--source", str(d / "video.avi"), "--realtime"] + [
        "--camera",
        str(d / "camera.yaml"),
        "--targets",
        str(d / "targets.yaml"),
    ]


def _rows(bench: str, s: dict, fps: int, seconds: float) -> list[dict]:
    expected = int(fps * (seconds - SETTLE_S))
    return [
        {
            "benchmark": bench,
            "metric": "capture -> received (independent receiver), median ms",
            "ours": round(s["median"], 3),
            "anchor": f"sender's capture -> sendto {s['sender'][0]:.3g}",
            "target": "<= 2",
            "pass": bool(s["median"] <= 2.0),
        },
        {
            "benchmark": bench,
            "metric": "capture -> received (independent receiver), p99 ms",
            "ours": round(s["p99"], 3),
            "anchor": f"sender's {s['sender'][1]:.3g}",
            "target": "<= 5",
            "pass": bool(s["p99"] <= 5.0),
        },
        {
            "benchmark": bench,
            "metric": "steady-state datagrams with a valid target; lost (sequence gaps)",
            "ours": f"{s['n']}; {s['lost']}",
            "anchor": f"~{expected} frames due",
            "target": ">= 95 % of due; 0 lost",
            "pass": bool(s["n"] >= 0.95 * expected and s["lost"] == 0),
        },
    ]


def run(quick: bool = False) -> list[dict]:
    seconds = 3.0 if quick else 8.0
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for fps in RATES:
            s = _session(["--source", "synthetic"], fps, seconds)
            rows += _rows(f"latency/synthetic 720p {fps} fps", s, fps, seconds)
        for fps in RATES:
            src = _avi(Path(tmp), fps, seconds)
            s = _session(src, fps, seconds)
            rows += _rows(f"latency/AVI 640x360 --realtime {fps} fps", s, fps, seconds)
    return rows
