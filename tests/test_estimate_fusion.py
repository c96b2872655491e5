"""Vision + accelerometer fusion."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.estimate import accel_noise_std, estimate_clock_offset, fuse, smooth
from stvision.synth.accelerometer import simulate_accelerometer

W1, W2 = 2 * np.pi * 3.0, 2 * np.pi * 7.5


def disp(t):
    return 5 * np.sin(W1 * t) + np.sin(W2 * t + 0.3)


def acc(t):
    return -5 * W1**2 * np.sin(W1 * t) - W2**2 * np.sin(W2 * t + 0.3)


def nrmse(ref, m):
    return np.sqrt(np.mean((ref - m) ** 2)) / np.max(np.abs(ref))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(1)
    tv = np.arange(0, 4, 1 / 120)
    zv = disp(tv) + 0.02 * rng.standard_normal(tv.size)
    fine = np.arange(0, 4, 1 / 4000)
    ta, am = simulate_accelerometer(
        fine,
        acc(fine),
        rate_hz=800.0,
        noise_density_mm_s2_rt_hz=1.0,
        bias_mm_s2=150.0,
        bias_drift_mm_s2_rt_s=0.3,
        clock_offset_s=0.0073,
        seed=2,
    )
    return tv, zv, ta, am


@pytest.mark.slow
def test_fusion_recovers_bias_offset_and_beats_vision(scene):
    tv, zv, ta, am = scene
    r = fuse((tv, zv, 0.02), (ta, am), clock_offset_s="auto")
    assert r.clock_offset_s == pytest.approx(0.0073, abs=2e-4)
    np.testing.assert_allclose(r.t_s, ta - r.clock_offset_s)
    mid = slice(200, -200)
    assert np.median(r.bias_mm_s2[mid]) == pytest.approx(150.0, abs=5.0)
    assert np.all(np.abs(r.bias_mm_s2[mid] - 150.0) < 4 * r.bias_std_mm_s2[mid] + 3.0)
    a_true = acc(r.t_s)
    assert nrmse(a_true, r.a_mm_s2) < 0.01
    vis = smooth(tv, zv, 0.02, model="cj")  # the same kinematic model without the accelerometer
    assert nrmse(disp(r.t_s), r.x_mm) <= nrmse(disp(tv), vis.x_mm)
    assert nrmse(a_true, r.a_mm_s2) < 0.5 * nrmse(acc(tv), vis.a_mm_s2)
    best = smooth(tv, zv, 0.02)  # vision's default (here the car model, nearly exact for sines)
    assert nrmse(a_true, r.a_mm_s2) < nrmse(acc(tv), best.a_mm_s2)
    assert r.valid[mid].all() and r.model == "cj+bias"


def test_fusion_known_offset_and_output_times(scene):
    tv, zv, ta, am = scene
    tout = np.array([2.0, 1.0, 3.0, 1.5])
    r = fuse((tv, zv), (ta, am), clock_offset_s=0.0073, t_out_s=tout, model="ca")
    np.testing.assert_allclose(r.t_s, tout)
    np.testing.assert_allclose(r.x_mm, disp(tout), atol=0.03)
    np.testing.assert_allclose(r.a_mm_s2, acc(tout), atol=0.03 * np.max(np.abs(acc(tv))))


def test_clock_offset_and_noise_helpers(scene):
    tv, zv, ta, am = scene
    assert accel_noise_std(am) == pytest.approx(1.0 * np.sqrt(400.0), rel=0.1)
    tau = estimate_clock_offset(tv, acc(tv), ta, am, max_offset_s=0.05)
    assert tau == pytest.approx(0.0073, abs=1e-4)


# three structural-like modes: a large slow one (as a top floor's), two smaller faster ones
MODES = ((1.2, 30.0, 0.4), (3.7, 4.0, 1.1), (9.0, 0.5, 2.0))  # (Hz, mm, rad)


def modes_disp(t):
    return sum(amp * np.sin(2 * np.pi * f * t + ph) for f, amp, ph in MODES)


def modes_acc(t):
    return sum(-amp * (2 * np.pi * f) ** 2 * np.sin(2 * np.pi * f * t + ph) for f, amp, ph in MODES)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_displacement_beats_vision_alone_multimode(seed):
    """Fused displacement (bias, drift, clock offset all estimated) vs the vision smoother.

    Whole-record RMS error against the analytic truth, each at its own output times: the
    fused one must be clearly below the vision-only smoother's (default model), for
    independent vision and accelerometer noise, and its stated std must be honest. With
    seed 2 the accelerometer starts after the camera, so the first vision sample precedes
    all accelerometer data (its prior must not count that sample twice).
    """
    rng = np.random.default_rng([31, seed])
    tv = np.arange(0.0, 3.0, 1 / 120) + 1 / 240  # mid-exposure times
    zv = modes_disp(tv) + 0.02 * rng.standard_normal(tv.size)
    fine = np.arange(0.0, 3.01, 1 / 4000)
    ta, am = simulate_accelerometer(
        fine,
        modes_acc(fine),
        rate_hz=1000.0,
        noise_density_mm_s2_rt_hz=1.0,
        bias_mm_s2=-196.0,
        bias_drift_mm_s2_rt_s=0.5,
        clock_offset_s=-0.004,
        seed=[32, seed],
    )
    if seed == 2:
        keep = ta - (-0.004) >= tv[0] + 0.003
        ta, am = ta[keep], am[keep]
    r = fuse((tv, zv, 0.02), (ta, am), clock_offset_s="auto")
    assert r.clock_offset_s == pytest.approx(-0.004, abs=2e-4)
    ok = (r.t_s >= tv[0]) & (r.t_s <= tv[-1])
    ef = r.x_mm[ok] - modes_disp(r.t_s[ok])
    vis = smooth(tv, zv, 0.02)
    ev = vis.x_mm - modes_disp(tv)
    rms_f, rms_v = np.sqrt(np.mean(ef**2)), np.sqrt(np.mean(ev**2))
    assert rms_f <= 0.8 * rms_v
    # the start of the record, where only one side informs the estimate
    assert np.abs(ef[0]) <= 4.0 * r.x_std_mm[ok][0]
    # calibrated: errors of the order of the stated standard deviation
    ratio = np.sqrt(np.mean((ef / r.x_std_mm[ok]) ** 2))
    assert 0.5 < ratio < 2.0
    assert nrmse(modes_acc(r.t_s[ok]), r.a_mm_s2[ok]) < 0.01


# bounded memory: the final pass is the checkpointed smoother


def _record(T_s: float, seed: int = 5):
    """``T_s`` of the three-mode motion: vision at 120 fps, a 1 kHz accelerometer."""
    rng = np.random.default_rng([41, seed])
    tv = np.arange(0.0, T_s, 1 / 120) + 1 / 240
    zv = modes_disp(tv) + 0.02 * rng.standard_normal(tv.size)
    fine = np.arange(0.0, T_s + 0.01, 1 / 4000)
    ta, am = simulate_accelerometer(
        fine,
        modes_acc(fine),
        rate_hz=1000.0,
        noise_density_mm_s2_rt_hz=1.0,
        bias_mm_s2=80.0,
        bias_drift_mm_s2_rt_s=0.5,
        clock_offset_s=0.003,
        seed=[42, seed],
    )
    return tv, zv, ta, am


RESULT_ARRAYS = (
    "t_s",
    "x_mm",
    "v_mm_s",
    "a_mm_s2",
    "x_std_mm",
    "v_std_mm_s",
    "a_std_mm_s2",
    "valid",
    "bias_mm_s2",
    "bias_std_mm_s2",
)


@pytest.mark.slow
def test_fusion_step_tables_are_the_dense_matrices():
    """The per-distinct-step tables of the fusion model are fusion_matrices' dense ones."""
    from stvision.estimate._models import fusion_matrices, fusion_steps

    rng = np.random.default_rng(8)
    t = np.sort(np.concatenate([np.arange(600) / 120, np.arange(5000) / 1000 - 0.0041]))
    t = t + 1e-7 * rng.integers(-2, 3, t.size)  # jitter below singer's 1 ns grouping too
    dt = np.diff(t, prepend=t[0])
    for model in ("ca", "cj", "singer"):
        F, Qa, Qc = fusion_steps(model, dt, 0.2, 2.5)
        Fd, Qad, Qbd = fusion_matrices(model, dt, tau_s=0.2)
        assert F.table.shape[0] < dt.size // 2
        np.testing.assert_array_equal(F.dense(), Fd)
        np.testing.assert_array_equal(Qa.dense(), Qad)
        np.testing.assert_array_equal(Qc.dense(), 2.5 * Qbd)


@pytest.mark.slow
@pytest.mark.parametrize(("model", "smoothed"), [("cj", True), ("singer", True), ("ca", False)])
def test_fusion_does_not_depend_on_blocks(monkeypatch, model, smoothed):
    """The fused result (noise search and final pass) with small blocks, each re-filtered
    from its checkpoint, is the same as with the whole record in one block (the stored
    forward pass)."""
    from stvision.estimate import _kalman

    tv, zv, ta, am = _record(2.5)
    kw = dict(clock_offset_s="auto", model=model, smoothed=smoothed)
    runs = []
    for steps, doubles, keep in ((10**9, 10**12, 64 << 20), (257, 4 * 257 * 25, 0)):
        monkeypatch.setattr(_kalman, "BLOCK_STEPS", steps)
        monkeypatch.setattr(_kalman, "BLOCK_DOUBLES", doubles)
        monkeypatch.setattr(_kalman, "KEEP_LAST_BYTES", keep)
        runs.append(fuse((tv, zv, 0.02), (ta, am), **kw))
    one, small = runs
    assert one.t_s.size == ta.size and 8 < (tv.size + ta.size) / 257  # several blocks
    for f in RESULT_ARRAYS:
        np.testing.assert_array_equal(getattr(small, f), getattr(one, f), err_msg=f)
    for f in ("q_psd", "loglik", "nis_mean", "clock_offset_s"):
        assert getattr(small, f) == getattr(one, f), f
    # and it is still the motion (the accelerometer's bias found)
    assert np.median(one.bias_mm_s2) == pytest.approx(80.0, abs=10.0)


@pytest.mark.slow
def test_fusion_memory_does_not_double_with_the_record(monkeypatch):
    """Peak traced memory of fuse beyond its result, with blocks of 128 steps: twice the
    record (8 -> 17 blocks), about the same memory; the growth per sample is well below
    what a stored forward pass (predicted and filtered moments, 2 (n + n^2) doubles per
    step) would take alone."""
    import tracemalloc

    from stvision.estimate import _kalman

    monkeypatch.setattr(_kalman, "BLOCK_STEPS", 128)
    monkeypatch.setattr(_kalman, "BLOCK_DOUBLES", 4 * 128 * 25 * 4)
    tv, zv, ta, am = _record(1.0)
    fuse((tv, zv, 0.02), (ta, am), clock_offset_s="auto")  # imports and caches: not traced
    extra, events = [], []
    for T_s in (1.0, 2.0):
        tv, zv, ta, am = _record(T_s)
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            r = fuse((tv, zv, 0.02), (ta, am), clock_offset_s="auto")
            peak = tracemalloc.get_traced_memory()[1] - base
        finally:
            tracemalloc.stop()
        kept = sum(np.asarray(getattr(r, f)).nbytes for f in RESULT_ARRAYS)
        extra.append(peak - kept)
        events.append(tv.size + ta.size)
    n = 5  # (p, v, a, j, b)
    stored_per_step = 2 * (n + n * n) * 8
    growth = (extra[1] - extra[0]) / (events[1] - events[0])
    assert extra[1] < 1.3 * extra[0], extra
    assert growth < 0.75 * stored_per_step, (growth, extra)
