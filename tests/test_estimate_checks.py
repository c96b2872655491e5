"""The estimator's self-checks and the noise it learns from the data, against known truth."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from stvision.estimate import smooth
from stvision.estimate.pool import smooth_targets, target_checks


def _sine(t, f_hz=2.0, amp_mm=3.0):
    w = 2 * np.pi * f_hz
    return amp_mm * np.sin(w * t), amp_mm * w * np.cos(w * t), -amp_mm * w**2 * np.sin(w * t)


def test_white_noise_axis_passes_and_its_sigma_covers_the_truth():
    """Known white noise: every check passes, and +-2 sigma of position, velocity and
    acceleration cover the truth at about their nominal 95 %."""
    rng = np.random.default_rng(3)
    t = np.arange(0, 8, 1 / 120)
    x, v, a = _sine(t)
    z = x + 0.02 * rng.standard_normal(t.size)
    r = smooth(t, z, 0.02)
    assert bool(r.checks.passed[0]) and r.checks.fallback[0] == ""
    rec = r.checks.axis(0)
    assert rec["ljung_box_p"] > 0.001
    assert rec["nis_band"][0] <= rec["nis_mean"] <= rec["nis_band"][1]
    inner = slice(60, -60)
    for est, sd, truth in ((r.x_mm, r.x_std_mm, x), (r.v_mm_s, r.v_std_mm_s, v)):
        hit = np.mean(np.abs(est - truth)[inner] <= 2 * sd[inner])
        assert 0.88 <= hit <= 0.995, hit
    hit = np.mean(np.abs(r.a_mm_s2 - a)[inner] <= 2 * r.a_std_mm_s2[inner])
    assert 0.88 <= hit <= 0.995, hit


def test_broadband_motion_taken_for_noise_is_flagged():
    """A still axis whose measurements scatter 10x more than the tracker says: the white
    noise fitted is not the tracker's (motion the model takes for noise, or a wrong sigma);
    the axis fails, is named, and its output is its measurements."""
    rng = np.random.default_rng(4)
    t = np.arange(0, 4, 1 / 120)
    x, _, _ = _sine(t)
    z = np.c_[x + 0.01 * rng.standard_normal(t.size), 0.1 * rng.standard_normal(t.size)]
    r = smooth(t, z, np.full(z.shape, 0.01), report=False)
    assert list(r.checks.passed) == [True, False]
    assert "tracker" in r.checks.reason[1] or "given" in r.checks.reason[1]
    assert r.checks.fallback[1].startswith("measured")
    np.testing.assert_array_equal(r.x_mm[:, 1], z[:, 1])


def test_exactly_constant_axis_gives_no_numerical_warning():
    """An axis whose measurements are exactly constant (a pinned coordinate): its ML noise
    would be 0; the fit stays finite, without RuntimeWarning, the output constant."""
    t = np.arange(40) / 50
    z = np.c_[np.zeros(t.size), -0.3 * np.sin(np.arange(t.size))]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        r = smooth(t, z, np.full(z.shape, 0.0054), report=False)
    assert np.all(np.isfinite(r.x_std_mm)) and np.all(r.x_std_mm > 0)
    np.testing.assert_allclose(r.x_mm[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(r.a_mm_s2[:, 0], 0.0, atol=1e-6)
    assert np.all(np.isfinite(r.checks.nis_mean[:1]) | (r.checks.n[:1] < 32))


@pytest.mark.slow
def test_each_target_noise_from_its_own_data():
    """Two targets whose tracker covariances say the same noise, of which one really has
    4x more (a moving target on compressed video beside a static reference): each gets
    its own scale; pooling would pull the noisy one's down."""
    rng = np.random.default_rng(5)
    t = np.arange(0, 6, 1 / 120)
    x, _, a = _sine(t, 1.5, 5.0)
    N = t.size
    z = np.zeros((N, 2, 2))
    z[:, 0] = 0.01 * rng.standard_normal((N, 2))  # static, as the tracker says
    z[:, 1, 0] = x + 0.04 * rng.standard_normal(N)  # moving, 4x the tracker's sigma
    z[:, 1, 1] = 0.04 * rng.standard_normal(N)
    cov = np.zeros((N, 2, 2, 2))
    cov[..., 0, 0] = cov[..., 1, 1] = 0.01**2
    res, used = smooth_targets(t, z, cov, np.ones((N, 2), bool), workers=1, names=["r", "m"])
    s_ref = np.atleast_1d(res[0].sigma_scale)
    s_mov = np.atleast_1d(res[1].sigma_scale)
    np.testing.assert_allclose(s_ref, 1.0, rtol=0.15)
    np.testing.assert_allclose(s_mov[0], 4.0, rtol=0.15)
    inner = slice(60, -60)
    err = np.sqrt(np.mean((res[1].a_mm_s2[inner, 0] - a[inner]) ** 2)) / np.max(np.abs(a))
    # pooled scale 1 (trusted sigma 0.01 on a 0.04 noise): the same estimate, worse
    pooled = smooth(t, z[:, 1], 0.01, sigma_scale=1.0, fallback=False, report=False)
    err_pooled = np.sqrt(np.mean((pooled.a_mm_s2[inner, 0] - a[inner]) ** 2)) / np.max(np.abs(a))
    assert err < 0.8 * err_pooled
    checks = target_checks(res)
    assert set(checks) == {0, 1} and all(len(v) == 2 for v in checks.values())
    assert checks[1][0]["sigma_scale"] == pytest.approx(float(s_mov[0]))


@pytest.mark.slow
def test_ar1_noise_is_learned_and_helps():
    """Correlated measurement noise (AR(1), coefficient 0.8; block- and GOP-correlated
    codec error) with a white tracker sigma: the fit finds the correlation, the checks
    pass, and the acceleration is no worse than the white-noise model's."""
    rng = np.random.default_rng(6)
    t = np.arange(0, 8, 1 / 120)
    x, _, a = _sine(t, 3.0, 2.0)
    e = np.empty(t.size)
    e[0] = rng.standard_normal()
    for k in range(1, t.size):
        e[k] = 0.8 * e[k - 1] + np.sqrt(1 - 0.64) * rng.standard_normal()
    z = x + 0.02 * e + 0.004 * rng.standard_normal(t.size)
    r = smooth(t, z, 0.01, report=False)
    w = smooth(t, z, 0.01, noise="white", fallback=False, report=False)
    assert r.noise is not None and 0.6 <= float(r.noise.ar1[0]) <= 0.95
    assert bool(r.checks.passed[0])
    inner = slice(60, -60)

    def err(res):
        return np.sqrt(np.mean((res.a_mm_s2[inner] - a[inner]) ** 2))

    assert err(r) <= 1.05 * err(w)
