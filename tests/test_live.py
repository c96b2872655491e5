"""Live mode end to end on loopback: accuracy vs the renderer's truth, faults, the CLIs."""

from __future__ import annotations

import csv
import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stvision import protocol as P
from stvision.cli import main
from stvision.feedback_client import FeedbackReceiver
from stvision.live import run_live
from stvision.recording import read_messages, read_metadata, read_recording
from stvision.records import Frame
from stvision.sinks.mcap import TOPIC_PREFIX
from stvision.sources import paced
from stvision.synth.sources import periodic_synthetic_clip, synthetic_camera

FPS = 240.0
CYCLE = 48
EST = {"rate_hz": FPS, "bandwidth_hz": 40.0}


@pytest.fixture(scope="module")
def clip():
    return periodic_synthetic_clip(
        fps=FPS, cycle_frames=CYCLE, width=640, height=360, amplitude_mm=8.0
    )


def _tracker(clip):
    from stvision.track import make_tracker

    _, cam, cfg, _ = clip
    return make_tracker(cfg, camera=cam, refine=False)


def _tick_clock(step_ns: int = 10_000):
    """A monotonic clock that advances ``step_ns`` per reading, from now: the prediction
    horizon (a reading minus the frame's capture stamp) then does not depend on how fast
    this (shared, loaded) machine processes a frame."""
    now = [time.monotonic_ns()]

    def clock() -> int:
        now[0] += step_ns
        return now[0]

    return clock


def _drain(rx: FeedbackReceiver, timeout_s: float = 1.0) -> list[P.Datagram]:
    out = []
    while True:
        got = rx.recv(timeout_s=timeout_s)
        if got is None:
            return out
        out.append(got[0])
        timeout_s = 0.2


@pytest.mark.slow
def test_end_to_end_accuracy_eos_and_recording(clip, tmp_path: Path) -> None:
    images, cam, cfg, truth = clip
    n = 150
    rec = tmp_path / "run.mcap"
    clock = _tick_clock()
    with FeedbackReceiver() as rx:
        rep = run_live(
            synthetic_camera(images, FPS, n_frames=n, realtime=False, clock_ns=clock),
            _tracker(clip),
            cfg,
            cam,
            publish=f"udp://127.0.0.1:{rx.address[1]}",
            record=str(rec),
            estimator_kwargs=EST,
            clock_ns=clock,
        )
        got = _drain(rx)
    assert rep.frames == n and rep.ended_by == "source end" and rep.dropped_frames == 0
    assert [d.seq for d in got] == list(range(n + 3))
    data, eos = got[:n], got[n:]
    assert all(d.end_of_stream and not (d.flags & P.FLAG_SOURCE_ERROR) for d in eos)
    assert all(not t.valid for d in eos for t in d.targets)
    assert all(d.flags & P.FLAG_PREDICTED for d in data)
    for d in data:
        assert 0 < d.t_capture_ns <= d.t_publish_ns
        assert d.t_s >= (d.frame / FPS) - 1e-9  # predicted forward, never back
    names = [t.name for t in cfg.targets]
    # displacement vs truth: equal up to the rest offset, for every target, once valid
    for j, name in enumerate(names):
        rows = [(d.frame, d.t_s, d.targets[j]) for d in data if d.targets[j].valid]
        assert len(rows) > n - 30, name  # valid after the pose warm-up
        meas = np.array([r.x_mm for _, _, r in rows])
        # truth at the (predicted) publish time: the clip's sine, interpolated
        tx = np.array([truth[f % CYCLE][name].x_mm for f, _, _ in rows])
        vx = np.array([truth[f % CYCLE][name].vx_mm_s for f, _, _ in rows])
        dt = np.array([t - f / FPS for f, t, _ in rows])
        err = meas - (tx + vx * dt)
        err = err[20:] - np.median(err[20:])  # after the filter settles
        rms = float(np.sqrt(np.mean(err**2)))
        assert rms < 0.06 * np.ptp(tx) + 0.3, (name, rms)  # 1 px ~ 4 mm here
        if name != "ground":
            assert np.ptp(tx) > 15.0  # the motion is really there
            ev = np.array([r.vx_mm_s for _, _, r in rows])[20:]
            assert np.corrcoef(ev, vx[20:])[0, 1] > 0.9
    # latency is counted from the first valid feedback on (the pose warm-up excluded)
    first_valid = min(d.frame for d in data if any(t.valid for t in d.targets))
    assert rep.startup_frames == first_valid + 1 and 0 < rep.startup_s < rep.duration_s
    assert rep.latency_ms["n"] == n - rep.startup_frames and rep.latency_ms["median"] > 0
    # the recording: complete, one message per frame and target, metadata
    r = read_recording(rec)
    states = [m for m in r.messages if r.channels[m.channel_id].topic.startswith(TOPIC_PREFIX)]
    # (besides the states, the run's warnings - e.g. falling behind on a loaded machine - are
    # foxglove.Log messages on their own topic)
    assert r.complete and len(states) == n * len(names) and len(r.messages) == rep.mcap_messages
    md = read_metadata(rec)
    assert md["targets"]["names"] == ",".join(names) and "camera_matrix" in md["camera"]
    frames = sorted({m["frame"] for _, _, m in read_messages(rec)})
    assert frames == list(range(n))


def _occluded(images, cam, cfg, name: str, k0: int, k1: int, n: int, clock):
    """Replay frames, with target ``name`` painted over (grey) for frames k0..k1-1."""
    from stvision.track import make_tracker

    tr = make_tracker(cfg, camera=cam, refine=False)
    boxes = []
    for i, im in enumerate(images):
        o = {o.target: o for o in tr.track(Frame(i, i / FPS, im))}[name]
        boxes.append(o.corners_px)
    c = np.concatenate([b for b in boxes if b is not None])
    x0, y0 = np.floor(c.min(axis=0)).astype(int) - 6
    x1, y1 = np.ceil(c.max(axis=0)).astype(int) + 6
    for i in range(n):
        im = images[i % len(images)]
        if k0 <= i < k1:
            im = im.copy()
            im[y0:y1, x0:x1] = 128
        yield Frame(i, i / FPS, im, clock())


def test_target_lost_coasts_a_bounded_time_then_invalid(clip) -> None:
    images, cam, cfg, _ = clip
    names = [t.name for t in cfg.targets]
    j = names.index("floor2")
    coast_s = 0.04
    clock = _tick_clock()
    with FeedbackReceiver() as rx:
        run_live(
            _occluded(images, cam, cfg, "floor2", 60, 100, 140, clock),
            _tracker(clip),
            cfg,
            cam,
            publish=f"udp://127.0.0.1:{rx.address[1]}",
            coast_s=coast_s,
            estimator_kwargs=EST,
            clock_ns=clock,
        )
        got = {d.frame: d for d in _drain(rx) if not d.end_of_stream}
    assert sorted(got) == list(range(140))
    status = {k: got[k].targets[j].status for k in got}
    assert all(status[k] & P.TS_VALID and status[k] & P.TS_MEASURED for k in range(40, 60))
    coasting = [k for k in range(60, 100) if status[k] & P.TS_VALID]
    assert coasting and not any(status[k] & P.TS_MEASURED for k in coasting)
    # bounded: valid for at most coast_s after the last measurement, then invalid
    assert max(coasting) <= 59 + coast_s * FPS + 1e-9
    assert all(not status[k] & P.TS_VALID for k in range(max(coasting) + 1, 100))
    ages = [got[k].targets[j].age_ms for k in coasting]
    assert ages == sorted(ages) and ages[0] > 0 and ages[-1] <= coast_s * 1e3 + 1e-6
    assert all(np.isnan(got[k].targets[j].x_mm) for k in range(max(coasting) + 1, 100))
    # re-acquired, and the other targets never lost
    assert np.mean([bool(status[k] & P.TS_MEASURED) for k in range(110, 140)]) > 0.9
    others = [i for i in range(len(names)) if i != j]
    ok = [got[k].targets[i].valid for k in range(30, 140) for i in others]
    assert np.mean(ok) > 0.97


def test_source_failure_flags_error_and_keeps_recording(clip, tmp_path: Path) -> None:
    images, cam, cfg, _ = clip

    def failing():
        for i in range(40):
            yield Frame(i, i / FPS, images[i % CYCLE], time.monotonic_ns())
        raise OSError("camera unplugged")

    rec = tmp_path / "fail.mcap"
    with FeedbackReceiver() as rx:
        with pytest.raises(OSError, match="unplugged"):
            run_live(
                failing(),
                _tracker(clip),
                cfg,
                cam,
                publish=f"udp://127.0.0.1:{rx.address[1]}",
                record=str(rec),
            )
        got = _drain(rx)
    assert len(got) == 43
    assert all(d.flags & P.FLAG_END_OF_STREAM and d.flags & P.FLAG_SOURCE_ERROR for d in got[40:])
    r = read_recording(rec)
    topics = [r.channels[m.channel_id].topic for m in r.messages]
    states = [t for t in topics if t.startswith("/stvision/")]
    assert r.complete and len(states) == 40 * len(cfg.targets)
    # the failure is in the recording's log channel too (foxglove.Log)
    logs = [
        json.loads(m.data) for m, t in zip(r.messages, topics, strict=True) if t.endswith("/log")
    ]
    assert len(logs) == 1 and "camera unplugged" in logs[0]["message"] and logs[0]["level"] == 4


def test_paced_releases_frames_at_their_stamps() -> None:
    """Each frame is released at its due time (never before it), stamped with it."""
    now = [0]

    def clock() -> int:  # fake monotonic clock: 50 us per reading
        now[0] += 50_000
        return now[0]

    img = np.zeros((4, 4), np.uint8)
    frames = (Frame(i, 0.5 + i / FPS, img) for i in range(48))
    got = [(f.t_capture_ns, clock()) for f in paced(frames, clock, spin_s=1.0)]
    due = np.array([d for d, _ in got])
    released = np.array([r for _, r in got])
    np.testing.assert_allclose(due - due[0], np.arange(48) / FPS * 1e9, atol=1.0)
    assert np.all(released >= due)
    # on the real clock: never released early
    for f in paced(Frame(i, i / FPS, img) for i in range(5)):
        assert time.monotonic_ns() >= f.t_capture_ns


@pytest.mark.parametrize(
    ("stall_ms", "depth", "lost"), [(12, 1, [11]), (12, 4, []), (40, 4, list(range(11, 16)))]
)
def test_paced_camera_buffers_absorb_a_stall(stall_ms, depth, lost) -> None:
    """A consumer stalled after frame 10: with ``depth`` buffers, frames are only lost once
    ``depth`` newer ones are due (overwritten), like a camera's queue."""
    now = [0]

    def clock() -> int:  # fake monotonic clock: 50 us per reading, plus the stall
        now[0] += 50_000
        return now[0]

    img = np.zeros((4, 4), np.uint8)
    frames = (Frame(i, i / FPS, img) for i in range(30))
    got = []
    for f in paced(frames, clock, drop_late=True, buffer_frames=depth, spin_s=1.0):
        got.append(f.index)
        if f.index == 10:
            now[0] += stall_ms * 1_000_000
    assert sorted(set(range(30)) - set(got)) == lost
    assert got == sorted(got)


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_live_and_listen_cli(tmp_path: Path, capsys) -> None:
    port = _free_port()
    out = tmp_path / "received.csv"
    listener = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stvision",
            "listen",
            f"udp://127.0.0.1:{port}",
            "-o",
            str(out),
            "--duration-s",
            "60",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # wait until it listens
        deadline = time.monotonic() + 20
        line = listener.stderr.readline()
        assert "listening" in line or time.monotonic() > deadline
        # foreign datagrams on the way are ignored and counted
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.sendto(b"hello", ("127.0.0.1", port))
        s.close()
        code = main(
            [
                "live",
                "--source",
                "synthetic",
                "--synthetic-size",
                "640x360",
                "--synthetic-frames",
                "24",
                "--max-frames",
                "60",
                "--publish",
                f"udp://127.0.0.1:{port}",
            ]
        )
        assert code == 0
        assert "60 frames" in capsys.readouterr().out
        stdout, _ = listener.communicate(timeout=30)
    finally:
        listener.kill()
        listener.wait(timeout=10)
    assert listener.returncode == 0
    assert (
        "60 datagrams" in stdout
        and "end of stream" in stdout
        and "lost 0" in stdout
        and "1 foreign" in stdout
    )
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == [
        "frame",
        "time_s",
        "target",
        "x_mm",
        "y_mm",
        "vx_mm_s",
        "vy_mm_s",
        "ax_mm_s2",
        "ay_mm_s2",
        "valid",
        "seq",
        "latency_ms",
    ]
    assert len(rows) == 60 * 4
    assert {r["seq"] for r in rows} == {str(i) for i in range(60)}
    lat = [float(r["latency_ms"]) for r in rows]
    assert all(0 < x < math.inf for x in lat)
    assert sum(r["valid"] == "1" for r in rows) > 100


def test_cli_bad_input(tmp_path: Path, capsys) -> None:
    assert main(["live", "--source", "synthetic", "--publish", "tcp://127.0.0.1:1"]) == 2
    assert (
        main(
            ["live", "--source", str(tmp_path / "none.mp4"), "--targets", str(tmp_path / "t.yaml")]
        )
        == 2
    )
    assert main(["listen", "udp://127.0.0.1:notaport", "-o", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all("error" in e for e in err)


def test_identity_checks_run_after_publish_and_correct_a_wrong_track(clip) -> None:
    from stvision.pipeline import LivePipeline
    from stvision.track.align import apply_warp

    images, cam, cfg, _ = clip
    inline, deferred = _tracker(clip), _tracker(clip)
    tags = deferred.tag_tracker

    class CountAtWrite:
        at_write: list[int] = []

        def write(self, fb, obs=None):
            self.at_write.append(tags.n_roi_detect)

        def close(self):
            pass

    sink = CountAtWrite()
    pipe = LivePipeline(deferred, cfg, cam, [sink])
    after, uv_d, uv_i = [], [], []
    for k in range(90):
        fr = Frame(k, k / FPS, images[k % CYCLE], 0)
        pipe.process(fr)
        after.append(tags.n_roi_detect)
        uv_d.append([(s.warp[0, 2], s.warp[1, 2]) for s in tags.states])
        inline.track(fr)
        uv_i.append([(s.warp[0, 2], s.warp[1, 2]) for s in inline.tag_tracker.states])
    # the same checks ran, none of them before its frame was published
    assert tags.n_roi_detect == inline.tag_tracker.n_roi_detect >= 10
    assert sink.at_write[1:] == after[:-1]
    assert sum(b > a for a, b in zip(sink.at_write, after, strict=True)) >= 3
    np.testing.assert_allclose(uv_d, uv_i, atol=1e-9)
    # a track displaced to a wrong place is moved back by the deferred check
    st = tags.states[1]
    good = st.warp.copy()
    st.warp = good.copy()
    st.warp[0, 2] += 6.0
    st.corners = apply_warp(st.warp, st.template.corners)
    gray = images[89 % CYCLE] if images[0].ndim == 2 else images[89 % CYCLE][..., 0]
    tags._pending, tags._pending_gray = [(st, 89)], np.ascontiguousarray(gray)
    assert tags.run_deferred() == 1
    assert not st.lost
    np.testing.assert_allclose(st.warp[:2, 2], good[:2, 2], atol=0.05)
