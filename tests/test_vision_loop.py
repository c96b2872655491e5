"""Vision in the loop: loop/vision_feedback.py.

Truth is independent of the pipeline: the plant's own outputs (closed loop) and a
prescribed step motion (open loop). Short runs at 120 frames/s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller import simulate as sim
from controller.motions import prepare, synthetic_record
from controller.plant import PlantOutputs
from loop.vision_feedback import VisionFeedback, make_vision_feedback
from stvision.errors import UserError

FPS = 120.0
DT = 1e-3


@pytest.fixture(scope="module")
def loop_runs():
    """MRAC on a 1.5 s synthetic record (+ 0.5 s rest at each end): vision and ideal."""
    rec = synthetic_record(duration_s=1.5, seed=3, t_rise_s=0.3, t_strong_s=0.8)
    motion = prepare(rec, DT, peak_disp_mm=30.0)
    fb = VisionFeedback(FPS, 0.0, record=True)
    res_v = sim.run_case("mrac", motion, "two-storey", feedback=fb)
    res_i = sim.run_case("mrac", motion, "two-storey", sensor=sim.SensorModel.perfect())
    return fb, res_v, res_i


@pytest.mark.slow
def test_floor_accelerations_agree_with_truth_within_reported_std(loop_runs):
    fb, res, _ = loop_runs
    lg = fb.log()
    n = res.t_s.size
    assert lg["t_s"].size == n
    after = lg["t_s"] > 0.05  # pose and rest positions come from a pre-roll before t=0
    for k, truth_key in (("f1", "a1_mm_s2"), ("f2", "a2_mm_s2")):
        ok = after & lg[f"{k}_valid"].astype(bool)
        assert ok.mean() > 0.99 * after.mean()  # tracked all the time
        # the state refers to the control instant it is used at (predicted to it)
        np.testing.assert_allclose(lg[f"{k}_t_s"][ok], lg["t_s"][ok], atol=1e-9)
        a_true = res.out[truth_key][ok]
        a_vis = lg[f"{k}_ax_mm_s2"][ok]
        std = lg[f"{k}_ax_std"][ok]
        z = (a_vis - a_true) / std
        assert np.all(np.isfinite(z))
        assert np.sqrt(np.mean(z**2)) < 1.5, f"{k}: errors exceed the reported std"
        assert np.mean(np.abs(z) < 3.0) > 0.97
        # accurate, and the std is informative (not inflated to the size of the motion)
        peak = np.abs(res.out[truth_key]).max()
        assert peak > 1000.0  # the floors really move (mm/s^2)
        assert np.sqrt(np.mean((a_vis - a_true) ** 2)) < 0.1 * peak
        assert np.median(std) < 0.5 * peak
        # and vision tracks the floor displacement to a small fraction of a mm
        d_key = truth_key.replace("a", "d", 1).replace("_s2", "")
        e_x = lg[f"{k}_x_mm"][ok] - res.out[d_key][ok]
        assert np.sqrt(np.mean(e_x**2)) < 0.1


@pytest.mark.slow
def test_closed_loop_with_vision_is_stable_and_tracks_like_ideal(loop_runs):
    fb, res_v, res_i = loop_runs
    info = fb.info()
    assert info["frames"] == pytest.approx(res_v.t_s[-1] * FPS, abs=2)
    assert all(np.isfinite(v).all() for v in res_v.out.values())
    assert np.abs(res_v.out["d_mm"]).max() < 1.2 * np.abs(res_v.ref["d_mm"]).max()
    nv, ni = res_v.nrmse_pct, res_i.nrmse_pct
    for key in ("displacement", "velocity", "acceleration"):
        assert nv[key] < 1.5 * ni[key] + 0.05, (key, nv[key], ni[key])
    # the vision estimate really fed the adaptation (weights moved from zero)
    assert np.nanmax(np.abs(res_v.diagnostics["m1_hat_kg"])) > 1.0


def _step_run(latency_ms: float, predict: str = "none", t_step_s: float = 0.5):
    """Open loop: floor1 jumps by 5 mm at ``t_step_s`` (table and floor2 at rest)."""
    fb = VisionFeedback(FPS, latency_ms, predict=predict, record=True)
    fb.reset(DT)
    n = int(round(1.0 / DT))
    for i in range(n):
        t = i * DT
        d1 = 5.0 if t >= t_step_s else 0.0
        fb.observe(t, PlantOutputs(0.0, 0.0, 0.0, d1, 0.0, 0.0, 0.0, 0.0, 0.0))
        fb.latest(t)
    return fb


@pytest.mark.slow
def test_latency_is_honoured_exactly():
    lat_ms = 10.0
    f0, fl = _step_run(0.0).log(), _step_run(lat_ms).log()
    shift = int(round(lat_ms * 1e-3 / DT))
    # the same frames arrive exactly L later, with the same content
    np.testing.assert_array_equal(fl["frame"][shift:], f0["frame"][:-shift])
    np.testing.assert_allclose(fl["f1_x_mm"][shift:], f0["f1_x_mm"][:-shift], atol=0, rtol=0)
    # nothing is delivered before the end of its exposure plus L
    t_exp = 0.5 / FPS
    for lg, lat in ((f0, 0.0), (fl, lat_ms * 1e-3)):
        got = lg["frame"] >= 0
        age = lg["t_s"][got] - (lg["t_frame_s"][got] + t_exp / 2)
        assert age.min() >= lat - 1e-9
        assert age.max() <= lat + 1.0 / FPS + DT + 1e-9
    # the step is seen: first frame whose exposure ends after it, delivered L later
    t = f0["t_s"]
    k_first = math.ceil((0.5 - t_exp) * FPS)  # first frame exposed (partly) after the step
    t_seen = (k_first / FPS) + t_exp
    i0 = np.flatnonzero(f0["f1_x_mm"] > 0.5)[0]
    il = np.flatnonzero(fl["f1_x_mm"] > 0.5)[0]
    assert t[i0] == pytest.approx(math.ceil(t_seen / DT - 1e-9) * DT, abs=1e-9)
    assert il - i0 == shift
    # and it measures the step's size once settled
    assert f0["f1_x_mm"][-1] == pytest.approx(5.0, abs=0.1)
    # floor2 stayed at rest
    assert np.abs(f0["f2_x_mm"][f0["f2_valid"].astype(bool)]).max() < 0.1


def test_bad_options_are_user_errors():
    with pytest.raises(UserError):
        make_vision_feedback(0.0)
    with pytest.raises(UserError):
        make_vision_feedback(240.0, -1.0)
    with pytest.raises(UserError):
        make_vision_feedback(240.0, 0.0, table_source="lidar")
    with pytest.raises(UserError):
        make_vision_feedback(240.0, 0.0, no_such_option=1)
    fb = make_vision_feedback(120.0, 5.0, render="full")
    assert fb.camera_fps == 120.0 and fb.latency_s == pytest.approx(5e-3)


@pytest.mark.slow
def test_cli_simulate_with_vision_feedback(tmp_path, capsys):
    """`stvision simulate --feedback vision` runs the loop through the rendered frames and
    writes the simulation contract."""
    import json

    from stvision.cli import main

    out = tmp_path / "sim"
    code = main(
        [
            "simulate",
            "--feedback",
            "vision",
            "--camera-fps",
            "120",
            "--duration",
            "1",
            "--controller",
            "loopshaping",
            "-o",
            str(out),
        ]
    )
    assert code == 0
    assert "vision feedback at 120 frames/s" in capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert m["controller"] == "loopshaping"
    assert all(v == v and v < 50 for v in m["nrmse_pct"].values())  # finite, loop stable
