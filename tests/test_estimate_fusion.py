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
