"""The pipeline (source -> tracker -> geometry -> estimator -> sinks) with fake trackers.

The fake tracker returns the exact projections of a known planar scene (reference tag,
two moving tags and a template target) through a distorted, tilted camera, so the
measured displacement must come back exactly.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from stvision.camera import CameraModel
from stvision.errors import InputError
from stvision.geometry import order_corners, tag_object_points
from stvision.pipeline import ExtractOptions, LivePipeline, lost_spans, run_offline
from stvision.records import Frame, Observation
from stvision.sinks.csv import STD_COLUMNS, CsvSink, read_result_csv
from stvision.sinks.plot import PlotSink, invalid_spans
from stvision.targets import parse_targets

CAM = CameraModel(
    640,
    480,
    np.array([[700.0, 0, 322.0], [0, 705.0, 238.0], [0, 0, 1]]),
    np.array([-0.22, 0.06, 0.001, -0.0008, 0.0]),
)
FLIP = np.diag([1.0, -1.0, -1.0])


def _rot(rx, ry, rz):
    r = [cv2.Rodrigues(np.radians(v) * np.eye(3)[i])[0] for i, v in enumerate((rx, ry, rz))]
    return r[0] @ r[1] @ r[2]


R = FLIP @ _rot(12, -15, 2)
T = np.array([40.0, -30.0, 1500.0])
RVEC = cv2.Rodrigues(R)[0]
HOME = {
    "ground": (0.0, 0.0),
    "table": (-250.0, -120.0),
    "floor1": (200.0, 100.0),
    "dot": (0.0, -180.0),
}
SIZE = {"ground": 100.0, "table": 100.0, "floor1": 80.0}
FPS = 50.0


def motion(name: str, t: float) -> np.ndarray:
    w = 2 * np.pi * 1.5
    if name == "table":
        return np.array([15 * np.sin(w * t), 2 * np.sin(2 * np.pi * 0.7 * t)])
    if name == "floor1":
        return np.array([25 * np.sin(w * t + 0.3), 0.0])
    if name == "dot":
        return np.array([10 * np.sin(2 * np.pi * t), 5 * np.cos(2 * np.pi * t) - 5])
    return np.zeros(2)


def velocity(name: str, t: float, h: float = 1e-5) -> np.ndarray:
    return (motion(name, t + h) - motion(name, t - h)) / (2 * h)


def project(pts_mm):
    P = np.column_stack([np.asarray(pts_mm, float).reshape(-1, 2), np.zeros(len(pts_mm))])
    return CAM.project_world(P, RVEC, T)


def config(extra=(), scale=None, ref=True):
    c = project([HOME["dot"]])[0]
    items = []
    if ref:
        items.append({"name": "ground", "tag_id": 0, "size_mm": 100, "role": "reference"})
    items += [
        {"name": "table", "tag_id": 1, "size_mm": 100},
        {"name": "floor1", "tag_id": 2, "size_mm": 80},
        {"name": "dot", "template": {"center_px": [float(c[0]), float(c[1])], "size_px": 24}},
        *extra,
    ]
    d = {"family": "tag36h11", "targets": items}
    if scale:
        d["scale_mm_per_px"] = scale
    return parse_targets(d, "test")


class FakeTracker:
    """Exact observations of the scene; optional lost spans and a Ctrl-C at a frame."""

    def __init__(self, cfg, lost=None, interrupt_at=None, noise_px=0.0, seed=0):
        self.cfg = cfg
        self.lost = lost or {}
        self.interrupt_at = interrupt_at
        self.noise = noise_px
        self.rng = np.random.default_rng(seed)
        self.seen_ids = {0, 1, 2, 7}

    def track(self, frame: Frame) -> list[Observation]:
        if self.interrupt_at is not None and frame.index == self.interrupt_at:
            raise KeyboardInterrupt
        out = []
        for tg in self.cfg.targets:
            a, b = self.lost.get(tg.name, (-1, -1))
            if a <= frame.index <= b or tg.name not in HOME:
                out.append(
                    Observation(frame.index, frame.t_s, tg.name, math.nan, math.nan, valid=False)
                )
                continue
            p = np.asarray(HOME[tg.name]) + motion(tg.name, frame.t_s)
            uv = project([p])[0]
            corners = None
            if tg.kind == "tag":
                corners = project(tag_object_points(SIZE[tg.name])[:, :2] + p)
                corners = order_corners(corners + self.rng.normal(0, self.noise, (4, 2)))
            uv = uv + self.rng.normal(0, self.noise, 2)
            cov = np.eye(2) * max(self.noise, 0.01) ** 2
            out.append(
                Observation(
                    frame.index,
                    frame.t_s,
                    tg.name,
                    float(uv[0]),
                    float(uv[1]),
                    cov,
                    corners,
                    1.0,
                    True,
                )
            )
        return out

    def reset(self) -> None:
        pass


def frames(n=100, fps=FPS, size=(640, 480)):
    img = np.zeros((size[1], size[0]), np.uint8)
    for i in range(n):
        yield Frame(i, i / fps, img)


def truth(name, t_s):
    m = np.array([motion(name, t) for t in t_s])
    return m - m[0]


@pytest.mark.slow
def test_offline_measured_displacement_is_exact(tmp_path):
    cfg = config()
    res = run_offline(
        frames(), FakeTracker(cfg), cfg, CAM, options=ExtractOptions(positions="measured")
    )
    assert res.names == ["ground", "table", "floor1", "dot"]
    assert res.n_frames == 100 and res.measured_valid.all()
    for j, name in enumerate(res.names):
        np.testing.assert_allclose(res.measured_mm[:, j], truth(name, res.t_s), atol=1e-6)
        np.testing.assert_allclose(res.state["x_mm"][:, j], truth(name, res.t_s)[:, 0], atol=1e-6)
    assert res.metadata["geometry_mode"] == "reference"
    assert res.estimated  # velocity from the estimator
    v = np.array([velocity("table", t) for t in res.t_s])
    ev = res.state["vx_mm_s"][:, 1] - v[:, 0]
    assert np.sqrt(np.mean(ev[5:-5] ** 2)) < 0.03 * np.abs(v[:, 0]).max()
    s = res.summary()
    assert s["targets"]["table"]["tracked_share"] == 1.0 and s["frames"] == 100


def test_smoothed_positions_close_and_lost_spans(tmp_path):
    cfg = config()
    lost = {"floor1": (40, 52)}
    res = run_offline(frames(), FakeTracker(cfg, lost=lost, noise_px=0.02), cfg, CAM)
    j = res.names.index("floor1")
    assert not res.measured_valid[40:53, j].any() and res.measured_valid[:40, j].all()
    assert not res.state["valid"][40:53, j].any()  # never valid where not measured
    assert res.measured_valid[:, res.names.index("table")].all()  # others undisturbed
    tr = truth("table", res.t_s)
    err = res.state["x_mm"][:, 1] - tr[:, 0]  # (offset: frame 0 is itself noisy)
    raw = res.measured_mm[:, 1, 0] - tr[:, 0]
    assert np.std(err) < 0.03 and np.std(err) <= np.std(raw)
    s = res.summary()["targets"]["floor1"]
    assert s["lost_frames"] == 13 and len(s["lost_spans"]) == 1
    assert s["lost_spans"][0][0] == pytest.approx(40 / FPS)
    assert "floor1" in res.summary_text() and "lost 13 frames" in res.summary_text()


def test_rest_window_and_reference_excluded():
    cfg = config()
    res = run_offline(
        frames(),
        FakeTracker(cfg),
        cfg,
        CAM,
        options=ExtractOptions(
            rest=(0.2, 0.5), positions="measured", include_reference=False, estimate=False
        ),
    )
    assert res.names == ["table", "floor1", "dot"]
    t = res.t_s
    w = (t >= 0.2) & (t <= 0.5)
    for j, name in enumerate(res.names):
        m = np.array([motion(name, x) for x in t])
        np.testing.assert_allclose(res.measured_mm[:, j], m - m[w].mean(axis=0), atol=1e-6)
    assert not res.estimated
    assert np.all(np.isnan(res.state["vx_mm_s"])) and np.all(np.isnan(res.state["ax_mm_s2"]))
    assert "rest window" in res.metadata["displacement"]


def test_scale_mode_without_reference():
    cfg = config(scale=0.5, ref=False)
    res = run_offline(
        frames(20),
        FakeTracker(cfg),
        cfg,
        None,
        options=ExtractOptions(positions="measured", estimate=False),
    )
    uv = np.array([project([np.asarray(HOME["table"]) + motion("table", t)])[0] for t in res.t_s])
    exp = np.column_stack([0.5 * (uv[:, 0] - uv[0, 0]), -0.5 * (uv[:, 1] - uv[0, 1])])
    np.testing.assert_allclose(res.measured_mm[:, 0], exp, atol=1e-9)
    assert res.metadata["geometry_mode"] == "scale"


def test_target_never_seen_names_it_and_lists_ids():
    cfg = config(extra=[{"name": "floor9", "tag_id": 9, "size_mm": 80}])
    with pytest.raises(InputError, match=r"'floor9' \(tag_id 9\).*IDs seen: 0, 1, 2, 7"):
        run_offline(frames(200), FakeTracker(cfg), cfg, CAM)


def test_resolution_mismatch():
    cfg = config()
    with pytest.raises(InputError, match="640x480 images but"):
        run_offline(frames(5, size=(320, 240)), FakeTracker(cfg), cfg, CAM)


def test_ctrl_c_writes_what_was_measured(tmp_path):
    cfg = config()
    out = tmp_path / "r.csv"
    res = run_offline(
        frames(),
        FakeTracker(cfg, interrupt_at=30),
        cfg,
        CAM,
        sinks=lambda r: [CsvSink(out, r.names)],
    )
    assert res.interrupted and res.n_frames == 30
    rows = read_result_csv(out)
    assert set(rows) == set(cfg.names) and len(rows["table"]["frame"]) == 30
    assert "INTERRUPTED" in res.summary_text()


def test_csv_and_plot_sinks(tmp_path):
    cfg = config()
    out, png = tmp_path / "r.csv", tmp_path / "r.png"
    res = run_offline(
        frames(60),
        FakeTracker(cfg, lost={"dot": (10, 20)}),
        cfg,
        CAM,
        options=ExtractOptions(estimate=False, positions="measured"),
        sinks=lambda r: [CsvSink(out, r.names), PlotSink(png, r.names)],
    )
    text = out.read_text().splitlines()
    assert text[0] == "frame,time_s,target,x_mm,y_mm,vx_mm_s,vy_mm_s,ax_mm_s2,ay_mm_s2,valid"
    assert len(text) == 1 + 60 * 4
    row = text[1 + 15 * 4 + 3].split(",")  # frame 15, dot: lost
    assert row[0] == "15" and row[2] == "dot" and row[3] == "" and row[9] == "0"
    row = text[1 + 30 * 4 + 1].split(",")
    assert row[2] == "table" and row[5] == "" and row[9] == "1"  # no estimator: empty v
    d = read_result_csv(out)
    np.testing.assert_allclose(d["table"]["x_mm"], res.measured_mm[:, 1, 0], atol=1e-6)
    assert png.stat().st_size > 10000 and png.read_bytes()[:4] == b"\x89PNG"
    assert invalid_spans(np.arange(6) * 1.0, np.array([1, 0, 0, 1, 1, 0], bool)) == [
        (0.5, 2.5),
        (4.5, 5.5),
    ]
    assert lost_spans(np.array([1, 0, 0, 1, 0], bool)) == [(1, 2), (4, 4)]


def test_live_pipeline_latency_and_warmup():
    cfg = config()
    clock = iter(range(10**9, 10**10, 10**6))  # fake monotonic clock, 1 ms per call

    class Collect:
        def __init__(self):
            self.fb = []

        def write(self, fb, obs=None):
            self.fb.append((fb, obs))

        def close(self):
            self.closed = True

    sink = Collect()
    live = LivePipeline(
        FakeTracker(cfg), cfg, CAM, [sink], pose_frames=5, clock_ns=lambda: next(clock)
    )
    img = np.zeros((480, 640), np.uint8)
    src = (Frame(i, i / FPS, img, 10**9 + i * 10**6 - 2 * 10**6) for i in range(20))
    n = live.run(src)
    assert n == 20 and sink.closed and live.ready
    fbs = [f for f, _ in sink.fb]
    assert [f.seq for f in fbs] == list(range(20))
    assert not any(s.valid for s in fbs[3].states.values())  # pose warm-up
    last = fbs[-1]
    tr = np.array([motion("table", t) for t in (4 / FPS, last.t_s)])
    st = last.states["table"]
    assert st.valid and st.x_mm == pytest.approx(tr[1, 0] - tr[0, 0], abs=1e-6)
    assert math.isnan(st.vx_mm_s)
    assert all(f.t_publish_ns > f.t_capture_ns > 0 for f in fbs)
    lat = live.latency_ms()
    assert lat["n"] == 20 and lat["median"] > 0


def test_live_pipeline_with_online_estimator():
    from stvision.estimate.online import OnlineBank

    cfg = config()
    live = LivePipeline(
        FakeTracker(cfg), cfg, CAM, [], pose_frames=3, estimator=OnlineBank(rate_hz=FPS)
    )
    img = np.zeros((480, 640), np.uint8)
    fbs = [live.process(Frame(i, i / FPS, img)) for i in range(40)]
    st = fbs[-1].states["table"]
    v = velocity("table", fbs[-1].t_s)[0]
    assert st.valid and np.isfinite(st.vx_mm_s)
    assert abs(st.vx_mm_s - v) < 0.1 * 15 * 2 * np.pi * 1.5  # within 10 % of peak speed


def test_synthetic_source_over_renderer():
    from stvision.synth.scene import SceneSpec
    from stvision.synth.sources import SyntheticSource

    spec = SceneSpec(width=320, height=240, fps=30, duration_s=0.1, samples_per_px=1)
    with SyntheticSource(spec, grey=True) as src:
        out = list(src)
    assert [f.index for f in out] == [0, 1, 2] and out[0].image.shape == (240, 320)
    assert out[1].t_s > out[0].t_s


@pytest.mark.slow
def test_segments_in_parallel_match_the_serial_run(tmp_path):
    """One video split into two segments tracked in two processes gives the serial result:
    the same frames and times, positions equal within the tracking noise."""
    from stvision.camera import CameraModel
    from stvision.pipeline import ExtractOptions, run_offline_segments
    from stvision.synth.render import render_scene
    from stvision.synth.scene import SceneSpec
    from stvision.targets import load_targets

    d = tmp_path / "scene"
    render_scene(
        SceneSpec(width=480, height=320, fps=60, duration_s=2.0, samples_per_px=2),
        d,
        progress=False,
    )
    cfg, cam = load_targets(d / "targets.yaml"), CameraModel.load(d / "camera.yaml")
    opt = ExtractOptions(estimate=False)
    a = run_offline_segments(d / "video.mkv", cfg, cam, jobs=1, options=opt)
    b = run_offline_segments(d / "video.mkv", cfg, cam, jobs=2, options=opt, min_frames_per_job=30)
    assert a.n_frames == b.n_frames == 120
    np.testing.assert_array_equal(a.frame, b.frame)
    np.testing.assert_allclose(a.t_s, b.t_s, atol=1e-12)
    assert np.all(b.measured_valid)
    # the first segment is the serial run; the second starts its own tag references, so
    # it differs by tracking noise only (~0.01 px), while a frame or time misalignment
    # would differ by velocity x frame interval (millimetres)
    np.testing.assert_array_equal(a.measured_mm[:60], b.measured_mm[:60])
    import json

    fp = json.loads((d / "scene.json").read_text())["pixel_footprint"]
    mm_per_px = np.array([fp[n]["mm_per_px"] for n in a.names])
    diff_px = np.abs(a.measured_mm[60:] - b.measured_mm[60:]) / mm_per_px[None, :, None]
    assert np.sqrt(np.mean(diff_px**2)) < 0.01 and diff_px.max() < 0.03, diff_px.max()


def test_parallel_smoothing_is_capped_by_available_memory(caplog):
    from stvision.estimate.pool import (
        SMOOTH_BYTES_FIXED,
        SMOOTH_BYTES_PER_SAMPLE,
        workers_fitting_memory,
    )

    n = 432_000  # an hour at 120 frames/s
    need = SMOOTH_BYTES_FIXED + n * SMOOTH_BYTES_PER_SAMPLE
    assert workers_fitting_memory(n, available=int(4 * need / 0.75) + 1) == 4
    assert workers_fitting_memory(n, available=int(1.5 * need / 0.75)) == 1
    with caplog.at_level("WARNING", logger="stvision.estimate.pool"):
        assert workers_fitting_memory(n, available=int(need / 2)) == 1
    assert "may swap" in caplog.text
    assert workers_fitting_memory(1000) >= 1  # this machine's own figure


@pytest.mark.slow
def test_estimator_edge_warnings_are_reported_once_for_all_targets(caplog):
    """Motion unresolved by the frame rate (white steps far above the noise): one WARNING
    naming the target axes, not one per axis from the estimator."""
    from stvision.pipeline import estimate_arrays

    rng = np.random.default_rng(3)
    N, T = 300, 5
    t = np.arange(N) / 20.0
    z = np.cumsum(rng.normal(0.0, 5.0, (N, T, 2)), axis=0)  # jumps of ~5 mm per frame
    cov = np.broadcast_to(np.eye(2) * 1e-4, (N, T, 2, 2)).copy()
    valid = np.ones((N, T), bool)
    names = [f"dot{j}" for j in range(T)]
    with caplog.at_level("WARNING"):
        st, done, checks = estimate_arrays(
            t, z, cov, valid, names=names, workers=1, trust_sigma=True
        )
    assert done
    pool = "stvision.estimate.pool"
    est = [r for r in caplog.records if r.name.startswith("stvision.estimate") and r.name != pool]
    pipe = [r.getMessage() for r in caplog.records if r.name == pool]
    assert not est
    edge = [m for m in pipe if "top of its search range" in m]
    assert len(edge) == 1 and "dot0.x" in edge[0] and "of 10 target axes" in edge[0]
    # at most one more record: the axes that fail their self-checks, each named
    failed = [
        f"{n}.{'xy'[d]}" for n, ax in checks.items() for d, a in enumerate(ax) if not a["passed"]
    ]
    rest = [m for m in pipe if m not in edge]
    assert len(rest) == (1 if failed else 0)
    assert all(f"{k}:" in rest[0] for k in failed)


def _blas_threads() -> list[int]:
    from threadpoolctl import threadpool_info

    # numpy's and scipy's BLAS (the smoother's); OpenCV bundles its own, unused there
    return [
        i["num_threads"]
        for i in threadpool_info()
        if i["user_api"] == "blas" and ("numpy" in i["filepath"] or "scipy" in i["filepath"])
    ]


@pytest.mark.slow
def test_smoothing_workers_run_one_blas_thread():
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from stvision.estimate.pool import one_blas_thread

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=ctx, initializer=one_blas_thread) as pool:
        threads = pool.submit(_blas_threads).result()
    assert len(threads) >= 1 and all(n == 1 for n in threads)


class _ScatteredAxis(FakeTracker):
    """The dot's image row scatters 30x more than its stated covariance says."""

    def track(self, frame: Frame) -> list[Observation]:
        out = []
        for o in super().track(frame):
            if o.target == "dot" and o.valid:
                o = dataclasses.replace(o, v_px=o.v_px + self.rng.normal(0, 0.3))
            out.append(o)
        return out


@pytest.mark.slow
def test_failed_axis_named_in_summary_csv_and_metadata(tmp_path):
    """An axis inconsistent with its stated noise fails its checks: the summary names it
    with the reason, its output is the measured positions (rows valid: consistent with
    the data), the MCAP metadata record lists it, and --std columns are written."""
    cfg = config()
    out = tmp_path / "r.csv"
    res = run_offline(
        frames(200),
        _ScatteredAxis(cfg, noise_px=0.01, seed=3),
        cfg,
        CAM,
        sinks=lambda r: [CsvSink(out, r.names, std=True)],
    )
    failed = [k for k, _ in res.failed_axes()]
    assert failed == ["dot.y"], failed
    text = res.summary_text()
    assert "FAILED dot.y:" in text and "output: measured positions" in text
    meta = res.estimator_metadata()
    assert meta["failed"] == "dot.y" and '"passed": false' in meta["dot.y"]
    j = res.names.index("dot")
    np.testing.assert_array_equal(res.state["y_mm"][:, j], res.measured_mm[:, j, 1])
    header = out.read_text().splitlines()[0].split(",")
    assert header[-7:] == ["valid", *STD_COLUMNS]
    d = read_result_csv(out)
    assert np.all(d["dot"]["valid"])  # the measured positions are consistent with the data
    assert np.all(d["table"]["valid"])
