"""Live feedback latency and throughput.

Scene: the default synthetic shake-table scene (four AprilTags: the ground reference,
table, floor1, floor2) at 1280x720, rendered once as a seamless periodic clip and replayed
as a 240 frames/s live camera (frames released at their due time; a frame not taken
before the next one is due is dropped, as a camera buffer would). Pipeline: ROI tag
tracking (no edge refinement), plane geometry, online Kalman filter predicted to the send
time, UDP to loopback, MCAP recording.

Rows: frame-available -> datagram-sent latency (median, p99), sustained rate and drops,
end-to-end latency to a separate ``stvision listen`` process, and the cost of the sinks.
The live view (``--foxglove``): the same latency without and with the Foxglove WebSocket
server and a client subscribed to every channel (states, positions, images at 2/s), in
alternating runs of the same length (the machine's load changes between runs; pairs are
compared), and the view's own cost per frame.
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

FPS = 240.0


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _sink_costs(names: list[str]) -> tuple[float, float]:
    """Median µs per frame of UDP encode+send and MCAP write (4 targets)."""
    from stvision.records import Feedback, State
    from stvision.sinks.mcap import McapSink
    from stvision.sinks.udp import UdpSink

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    st = {n: State(0, 0.0, n, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, np.ones(6)) for n in names}
    udp_t, mcap_t = [], []
    with tempfile.TemporaryDirectory() as d:
        with UdpSink(f"udp://127.0.0.1:{rx.getsockname()[1]}", names) as u:
            with McapSink(Path(d) / "b.mcap", names) as m:
                for i in range(2000):
                    fb = Feedback(i, i, i / FPS, st, time.monotonic_ns())
                    a = time.perf_counter_ns()
                    u.write(fb)
                    b = time.perf_counter_ns()
                    m.write(fb)
                    c = time.perf_counter_ns()
                    udp_t.append(b - a)
                    mcap_t.append(c - b)
                    if i % 64 == 0:
                        rx.setblocking(False)
                        try:
                            while True:
                                rx.recv(65536)
                        except BlockingIOError:
                            pass
    rx.close()
    return float(np.median(udp_t)) / 1e3, float(np.median(mcap_t)) / 1e3


def _session(images, cam, cfg, duration: float) -> dict:
    """One live run against a ``stvision listen`` process; latency, drops, end to end."""
    from stvision.live import run_live
    from stvision.synth.sources import synthetic_camera
    from stvision.track import make_tracker

    port = _free_port()
    out: dict = {}
    with tempfile.TemporaryDirectory() as d:
        received = Path(d) / "received.csv"
        listener = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "stvision",
                "listen",
                f"udp://127.0.0.1:{port}",
                "-o",
                str(received),
                "--duration-s",
                str(duration + 30),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            listener.stderr.readline()  # "listening on ..."
            n_frames = int(duration * FPS)
            out["rep"] = run_live(
                synthetic_camera(images, FPS, n_frames=n_frames),
                make_tracker(cfg, camera=cam, refine=False),
                cfg,
                cam,
                publish=f"udp://127.0.0.1:{port}",
                record=str(Path(d) / "run.mcap"),
                estimator_kwargs={"rate_hz": FPS, "bandwidth_hz": FPS / 6},
            )
            text, _ = listener.communicate(timeout=60)
        finally:
            listener.kill()
            listener.wait(timeout=10)
    m = re.search(r"median ([\d.]+) ms, p99 ([\d.]+) ms", text)
    out["e2e"] = (float(m.group(1)), float(m.group(2))) if m else (np.nan, np.nan)
    m2 = re.search(r"lost (\d+)", text)
    out["lost"] = int(m2.group(1)) if m2 else -1
    return out


#: A Foxglove client process: subscribes to every channel, counts messages until the
#: server closes, prints the counts as JSON.
_CLIENT = """
import json, sys, time
from stvision.sinks.foxglove_ws import ProbeClient
port, n = int(sys.argv[1]), int(sys.argv[2])
c = ProbeClient(port)
t_end = time.monotonic() + 10
while len(c.channels) < n and time.monotonic() < t_end:
    time.sleep(0.01)
time.sleep(0.3)
print("subscribed", flush=True)
while c.connected:
    time.sleep(0.05)
print(json.dumps(c.counts), flush=True)
"""


def _drain_thread(sock: socket.socket) -> tuple[threading.Event, threading.Thread]:
    stop = threading.Event()

    def run() -> None:
        sock.settimeout(0.1)
        while not stop.is_set():
            try:
                sock.recv(65536)
            except OSError:
                continue

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return stop, t


def _view_session(images, cam, cfg, duration: float, foxglove: bool) -> dict:
    """One live run to a loopback receiver, with or without the live view (and a client
    subscribed to all of its channels); returns the latency and processing summaries."""
    from stvision.live import run_live
    from stvision.sinks.foxglove_ws import FoxgloveLive
    from stvision.synth.sources import synthetic_camera
    from stvision.track import make_tracker

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    stop, thread = _drain_thread(rx)
    extra, client = [], None
    try:
        if foxglove:
            view = FoxgloveLive([t.name for t in cfg.targets], port=0, images_hz=2.0)
            extra.append(view)
            # the client in a process of its own, as Foxglove would be (in this process its
            # receiving thread would compete with the pipeline for the GIL)
            client = subprocess.Popen(
                [sys.executable, "-c", _CLIENT, str(view.port), str(len(cfg.targets) + 4)],
                stdout=subprocess.PIPE,
                text=True,
            )
            assert client.stdout is not None
            client.stdout.readline()  # "subscribed"
        rep = run_live(
            synthetic_camera(images, FPS, n_frames=int(duration * FPS)),
            make_tracker(cfg, camera=cam, refine=False),
            cfg,
            cam,
            publish=f"udp://127.0.0.1:{rx.getsockname()[1]}",
            estimator_kwargs={"rate_hz": FPS, "bandwidth_hz": FPS / 6},
            extra_sinks=extra,
        )
        received = images_received = 0
        if client is not None:
            out, _ = client.communicate(timeout=30)  # the server stopped: the client reports
            counts = json.loads(out.strip().splitlines()[-1])
            received = sum(counts.values())
            images_received = counts.get("/stvision-view/image", 0)
    finally:
        if client is not None and client.poll() is None:
            client.kill()
        stop.set()
        thread.join(timeout=2)
        rx.close()
    return {
        "lat": rep.latency_ms,
        "proc": rep.process_ms,
        "dropped": rep.dropped_frames,
        "received": received,
        "images": images_received,
        "frames": rep.frames,
    }


def _view_cost(names: list[str], image: np.ndarray) -> tuple[float, float]:
    """Mean and p99 µs per frame spent on the pipeline's thread by the live view (write +
    offer_frame at 240 frames/s of stream time, a client process subscribed to all)."""
    from stvision.records import Feedback, Frame, Observation, State
    from stvision.sinks.foxglove_ws import FoxgloveLive

    view = FoxgloveLive(names, port=0, images_hz=2.0)
    client = subprocess.Popen(
        [sys.executable, "-c", _CLIENT, str(view.port), str(len(names) + 4)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert client.stdout is not None
        client.stdout.readline()
        st = {n: State(0, 0.0, n, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, np.ones(6)) for n in names}
        corners = np.array([[0.0, 0.0], [70.0, 0.0], [70.0, 70.0], [0.0, 70.0]])
        obs = {n: Observation(0, 0.0, n, 35.0, 35.0, corners_px=corners) for n in names}
        ts = []
        for i in range(2400):
            fb = Feedback(i, i, i / FPS, st, time.monotonic_ns())
            a = time.perf_counter_ns()
            view.write(fb, obs)
            view.offer_frame(Frame(i, i / FPS, image))
            ts.append(time.perf_counter_ns() - a)
            time.sleep(0.0005)
    finally:
        view.close()
        client.communicate(timeout=30)
    return float(np.mean(ts)) / 1e3, float(np.percentile(ts, 99)) / 1e3


def _view_rows(images, cam, cfg, duration: float, pairs: int) -> list[dict]:
    """Latency without and with --foxglove, in alternating runs."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        return [
            {
                "benchmark": "live view (--foxglove)",
                "metric": "skipped: foxglove-sdk is not installed (pip install '.[foxglove]')",
                "ours": "-",
                "anchor": "",
                "target": "report",
                "pass": True,
            }
        ]
    runs: dict[bool, list[dict]] = {False: [], True: []}
    for _ in range(pairs):
        for fox in (False, True):
            runs[fox].append(_view_session(images, cam, cfg, duration, fox))

    def med(key: str, sub: str, fox: bool) -> float:
        return float(np.median([r[key][sub] for r in runs[fox]]))

    d_med = [
        b["lat"]["median"] - a["lat"]["median"]
        for a, b in zip(runs[False], runs[True], strict=True)
    ]
    d_p99 = [
        b["lat"]["p99"] - a["lat"]["p99"] for a, b in zip(runs[False], runs[True], strict=True)
    ]
    got = runs[True]
    cost_mean, cost_p99 = _view_cost([t.name for t in cfg.targets], images[0])
    bench = "live view (--foxglove)"
    note = f"{pairs} alternating pairs of {duration:g} s runs; client subscribed to every channel"
    return [
        {
            "benchmark": bench,
            "metric": "frame available -> datagram sent, median ms: without / with the view",
            "ours": f"{med('lat', 'median', False):.3f} / {med('lat', 'median', True):.3f}",
            "anchor": f"pairwise difference {np.median(d_med):+.3f} ms",
            "target": "difference <= +0.1",
            "pass": float(np.median(d_med)) <= 0.1,
            "note": note,
        },
        {
            "benchmark": bench,
            "metric": "frame available -> datagram sent, p99 ms: without / with the view",
            "ours": f"{med('lat', 'p99', False):.3f} / {med('lat', 'p99', True):.3f}",
            "anchor": f"pairwise difference {np.median(d_p99):+.3f} ms",
            "target": "report",
            "pass": True,
            "note": note,
        },
        {
            "benchmark": bench,
            "metric": "processing per frame, median ms: without / with the view",
            "ours": f"{med('proc', 'median', False):.3f} / {med('proc', 'median', True):.3f}",
            "anchor": "the view writes after the datagram is sent",
            "target": "report",
            "pass": True,
            "note": note,
        },
        {
            "benchmark": bench,
            "metric": "the view's time on the pipeline thread per frame, mean / p99 µs",
            "ours": f"{cost_mean:.1f} / {cost_p99:.1f}",
            "anchor": "UDP encode+send ~18 µs, MCAP write ~80 µs",
            "target": "report (after the datagram)",
            "pass": True,
            "note": "2400 frames at 240/s of stream time, states sent at 60/s, images 2/s",
        },
        {
            "benchmark": bench,
            "metric": "messages received by the client per run (images)",
            "ours": f"{int(np.median([r['received'] for r in got]))} "
            f"({int(np.median([r['images'] for r in got]))})",
            "anchor": f"{int(np.median([r['frames'] for r in got]))} frames x "
            f"({len(cfg.targets)} targets + positions)",
            "target": "> 0",
            "pass": all(r["received"] > 0 and r["images"] > 0 for r in got),
            "note": note,
        },
    ]


def _session_rows(bench: str, s: dict, expected: int) -> list[dict]:
    rep = s["rep"]
    lat = rep.latency_ms
    steady_s = rep.duration_s - rep.startup_s
    rate = (rep.frames - rep.startup_frames) / steady_s if steady_s > 0 else float("nan")
    return [
        {
            "benchmark": bench,
            "metric": "frame available -> datagram sent, median ms",
            "ours": round(lat["median"], 3),
            "anchor": "mocap camera latency 1-5.6 ms",
            "target": "<= 2",
            "pass": lat["median"] <= 2.0,
        },
        {
            "benchmark": bench,
            "metric": "frame available -> datagram sent, p99 ms",
            "ours": round(lat["p99"], 3),
            "anchor": "",
            "target": "<= 5",
            "pass": lat["p99"] <= 5.0,
        },
        {
            "benchmark": bench,
            "metric": "processing per frame, median ms",
            "ours": round(rep.process_ms["median"], 3),
            "anchor": "1000/240 = 4.17 ms budget",
            "target": "< 4.17",
            "pass": rep.process_ms["median"] < 1000 / FPS,
        },
        {
            "benchmark": bench,
            "metric": "sustained frames/s after the start-up (240 fps synthetic camera)",
            "ours": round(rate, 1),
            "anchor": f"{expected} frames offered",
            "target": ">= 240",
            "pass": rate >= 0.99 * FPS and rep.dropped_frames == 0,
        },
        {
            "benchmark": bench,
            "metric": "frames dropped after the start-up",
            "ours": rep.dropped_frames,
            "anchor": f"of {expected - rep.startup_frames - rep.startup_dropped}",
            "target": "0",
            "pass": rep.dropped_frames == 0,
        },
        {
            "benchmark": bench,
            "metric": "start-up to the first valid datagram, s (frames dropped meanwhile)",
            "ours": f"{rep.startup_s:.3f} ({rep.startup_dropped})",
            "anchor": f"{rep.startup_frames} frames (reference pose averaged)",
            "target": "report",
            "pass": True,
        },
        {
            "benchmark": bench,
            "metric": "capture -> received by `stvision listen`, median ms",
            "ours": s["e2e"][0],
            "anchor": "UDP loopback RTT ~0.02 ms",
            "target": "report",
            "pass": bool(np.isfinite(s["e2e"][0])),
        },
        {
            "benchmark": bench,
            "metric": "capture -> received by `stvision listen`, p99 ms",
            "ours": s["e2e"][1],
            "anchor": "",
            "target": "report",
            "pass": bool(np.isfinite(s["e2e"][1])),
        },
        {
            "benchmark": bench,
            "metric": "datagrams lost",
            "ours": s["lost"],
            "anchor": f"{rep.datagrams_sent} sent",
            "target": "0",
            "pass": s["lost"] == 0,
        },
    ]


def run(quick: bool = False) -> list[dict]:
    """One live run (720p, 4 tags, 240 fps) and the sinks' own costs."""
    from stvision.synth.sources import periodic_synthetic_clip

    cycle = 48 if quick else 120
    duration = 3.0 if quick else 10.0
    t0 = time.perf_counter()
    images, cam, cfg, _ = periodic_synthetic_clip(fps=FPS, cycle_frames=cycle, amplitude_mm=5.0)
    t_render = time.perf_counter() - t0
    names = [t.name for t in cfg.targets]
    expected = int(duration * FPS)
    rows = _session_rows("live 720p 4 tags", _session(images, cam, cfg, duration), expected)
    udp_us, mcap_us = _sink_costs(names)
    rows += [
        {
            "benchmark": "sinks, 4 targets",
            "metric": "UDP encode+send per frame, µs",
            "ours": round(udp_us, 1),
            "anchor": "",
            "target": "report",
            "pass": True,
        },
        {
            "benchmark": "sinks, 4 targets",
            "metric": "MCAP write per frame, µs",
            "ours": round(mcap_us, 1),
            "anchor": "",
            "target": "report",
            "pass": True,
        },
    ]
    for r in rows:
        r["note"] = f"clip {cycle} frames rendered in {t_render:.1f} s; {duration:g} s run"
    # short alternating runs: the machine's load drifts slower than a pair lasts
    rows += _view_rows(images, cam, cfg, 1.5 if quick else 3.0, pairs=4 if quick else 10)
    return rows


if __name__ == "__main__":
    from benchmarks.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
