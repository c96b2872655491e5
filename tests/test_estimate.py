"""Offline estimation: models, smoother, filter, noise choice, batch helper."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy import stats

from stvision.estimate import (
    bandwidth_from_q,
    estimate_states,
    kalman_filter,
    q_from_bandwidth,
    smooth,
    tune_noise,
)
from stvision.estimate._models import ca_matrices, model_matrices, poly_matrices, van_loan
from stvision.records import PlanePoint


def simulate_model(model: str, t: np.ndarray, q: float, sigma: float, runs: int, seed: int):
    """Exact samples of the model's state and noisy positions, ``runs`` independent paths."""
    rng = np.random.default_rng(seed)
    dt = np.diff(t, prepend=t[0])
    F, Q1 = model_matrices(model, dt)
    n = F.shape[-1]
    x = np.zeros((t.size, runs, n))
    x[0, :, 1] = 20.0 * rng.standard_normal(runs)
    x[0, :, 2] = 200.0 * rng.standard_normal(runs)
    for k in range(1, t.size):
        L = np.linalg.cholesky(q * Q1[k] + 1e-18 * np.eye(n))
        x[k] = x[k - 1] @ F[k].T + rng.standard_normal((runs, n)) @ L.T
    z = x[..., 0] + sigma * rng.standard_normal((t.size, runs))
    return x, z


# ----------------------------------------------------------------------------- models


def test_poly_order3_is_ca_and_van_loan_agrees():
    dt = np.array([0.0, 1 / 120, 0.013, 0.5])
    F3, Q3 = ca_matrices(dt)
    Fp, Qp = poly_matrices(dt, 3)
    np.testing.assert_allclose(Fp, F3)
    np.testing.assert_allclose(Qp, Q3)
    A = np.diag(np.ones(3), 1)
    G = np.array([[0.0], [0.0], [0.0], [1.0]])
    Fv, Qv = van_loan(A, G, dt)
    F4, Q4 = poly_matrices(dt, 4)
    np.testing.assert_allclose(Fv, F4, atol=1e-12)
    np.testing.assert_allclose(Qv, Q4, rtol=1e-7, atol=1e-16)


def test_ca_q_matches_filterpy():
    from filterpy.common import Q_continuous_white_noise

    for dt in (1 / 60, 0.02):
        _, Q = ca_matrices(np.array([dt]))
        np.testing.assert_allclose(Q[0], Q_continuous_white_noise(3, dt, 1.0), rtol=1e-12)
        _, Q4 = poly_matrices(np.array([dt]), 4)
        np.testing.assert_allclose(Q4[0], Q_continuous_white_noise(4, dt, 1.0), rtol=1e-12)


def test_singer_tends_to_ca_for_long_tau():
    dt = np.array([0.0, 0.01])
    Fs, Qs = model_matrices("singer", dt, tau_s=1e6)
    Fc, Qc = ca_matrices(dt)
    np.testing.assert_allclose(Fs, Fc, atol=1e-8)
    np.testing.assert_allclose(Qs, Qc, rtol=1e-5, atol=1e-16)


def test_bandwidth_roundtrip():
    q = q_from_bandwidth(10.0, 0.02, 1 / 120, 4)
    assert bandwidth_from_q(q, 0.02, 1 / 120, 4) == pytest.approx(10.0)


# ----------------------------------------------------------------------------- analytic


@pytest.mark.parametrize("model", ["ca", "cj"])
def test_constant_velocity_irregular(model):
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 4, 400))
    z = 2.0 + 30.0 * t + 0.01 * rng.standard_normal(t.size)
    r = smooth(t, z, 0.01, model=model)
    mid = slice(20, -20)
    assert np.sqrt(np.mean((r.v_mm_s[mid] - 30.0) ** 2)) < 0.5
    assert np.sqrt(np.mean(r.a_mm_s2[mid] ** 2)) < 20.0
    assert np.all(r.valid)


@pytest.mark.parametrize("model", ["ca", "cj", "singer"])
def test_constant_acceleration(model):
    rng = np.random.default_rng(2)
    t = np.arange(600) / 120.0
    z = 1.0 + 2.0 * t + 0.5 * 500.0 * t**2 + 0.02 * rng.standard_normal(t.size)
    r = smooth(t, z, 0.02, model=model)
    mid = slice(30, -30)
    if model == "singer":  # mean-reverting acceleration: a constant one is a poor fit
        assert np.median(r.a_mm_s2[mid]) == pytest.approx(500.0, rel=0.1)
    else:
        np.testing.assert_allclose(r.a_mm_s2[mid], 500.0, atol=25.0)
        np.testing.assert_allclose(r.v_mm_s[mid], 2.0 + 500.0 * t[mid], atol=0.5)


def test_sinusoid_derivatives_within_std():
    rng = np.random.default_rng(3)
    t = np.arange(0, 5, 1 / 120)
    w = 2 * np.pi * 3.0
    x, v, a = 5 * np.sin(w * t), 5 * w * np.cos(w * t), -5 * w**2 * np.sin(w * t)
    z = x + 0.02 * rng.standard_normal(t.size)
    r = smooth(t, z, 0.02)
    mid = slice(30, -30)
    nrmse_a = np.sqrt(np.mean((r.a_mm_s2 - a)[mid] ** 2)) / np.max(np.abs(a))
    nrmse_v = np.sqrt(np.mean((r.v_mm_s - v)[mid] ** 2)) / np.max(np.abs(v))
    assert nrmse_a < 0.02 and nrmse_v < 0.006
    # errors are covered by the posterior std (deterministic motion: the model is
    # conservative, the normalised error's RMS is at most ~1)
    assert np.sqrt(np.mean(((r.a_mm_s2 - a) / r.a_std_mm_s2)[mid] ** 2)) < 1.5
    assert np.sqrt(np.mean(((r.x_mm - x) / r.x_std_mm)[mid] ** 2)) < 1.5


def test_two_axes_and_filterpy_reference_agree():
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.5, 1.5, 300) / 120.0)
    z = np.c_[3 * np.sin(2 * np.pi * 2 * t), 2 * np.cos(2 * np.pi * 4 * t)]
    z = z + 0.02 * rng.standard_normal(z.shape)
    z[100:110, 1] = np.nan
    sig = np.full(z.shape, 0.02)
    sig[::7, 0] = 0.05
    # sigmas trusted as given; white noise (the filterpy reference has no AR(1) noise)
    r1 = smooth(t, z, sig, model="cj", sigma_scale=1.0, noise="white")
    r2 = smooth(t, z, sig, q=r1.q_psd, backend="filterpy", model="cj", sigma_scale=1.0)
    np.testing.assert_allclose(r2.x_mm, r1.x_mm, atol=1e-7)
    np.testing.assert_allclose(r2.a_mm_s2, r1.a_mm_s2, rtol=1e-6, atol=1e-3)
    np.testing.assert_allclose(r2.a_std_mm_s2, r1.a_std_mm_s2, rtol=1e-6)
    np.testing.assert_allclose(r2.loglik, r1.loglik, rtol=1e-9)
    f1 = kalman_filter(t, z, sig, q=r1.q_psd, model="cj", sigma_scale=1.0, noise="white")
    f2 = kalman_filter(t, z, sig, q=r1.q_psd, backend="filterpy", model="cj", sigma_scale=1.0)
    np.testing.assert_allclose(f2.v_mm_s, f1.v_mm_s, rtol=1e-6, atol=1e-5)
    assert r1.x_mm.shape == (300, 2) and np.shape(r1.q_psd) == (2,)


# ----------------------------------------------------------------------------- gaps


def test_gap_predicts_through_and_flags():
    rng = np.random.default_rng(5)
    t = np.arange(0, 4, 1 / 120)
    w = 2 * np.pi * 1.5
    x = 4 * np.sin(w * t)
    z = x + 0.02 * rng.standard_normal(t.size)
    gap = (t > 2.0) & (t < 2.3)
    z[gap] = np.nan
    r = smooth(t, z, 0.02, coast_s=0.1)
    f = kalman_filter(t, z, 0.02, q=r.q_psd, coast_s=0.1)
    inner = (t > 2.11) & (t < 2.19)
    assert not r.valid[inner].any()
    assert r.valid[(t > 2.0) & (t < 2.09)].all()  # within coast of the gap's start
    assert r.valid[(t > 2.21) & (t < 2.3)].all()  # ... and (smoother) of its end
    assert not f.valid[(t > 2.11) & (t < 2.3)].any()  # filter: one-sided
    # covariance grows into the gap, peaks inside it for the smoother
    assert r.x_std_mm[gap].max() > 5 * r.x_std_mm[~gap].max()
    assert np.all(np.diff(f.x_std_mm[gap]) > 0)
    # the bridge is within its uncertainty
    e = (r.x_mm - x)[gap] / r.x_std_mm[gap]
    assert np.max(np.abs(e)) < 4
    assert np.isfinite(r.a_mm_s2).all()


def test_leading_and_trailing_missing_and_duplicate_times():
    t = np.r_[0.0, 0.01, 0.02, 0.02, np.arange(0.03, 1.0, 0.01), 1.5]
    z = 10 * t
    z[:2] = np.nan
    z[-1] = np.nan
    r = smooth(t, z, 0.01, coast_s=0.05)
    assert not r.valid[-1]
    assert r.valid[0]  # 0.02 s before the first measurement, smoother: two-sided
    assert np.isfinite(r.x_mm).all()


def test_bad_inputs():
    with pytest.raises(ValueError):
        smooth([0.0, 0.2, 0.1], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError):
        smooth([0.0, 0.1], [0.0, 1.0], model="nope")
    with pytest.raises(ValueError):
        smooth([0.0, 0.1], [np.nan, np.nan])
    with pytest.raises(ValueError):
        smooth([0.0, 0.1], [0.0, 1.0], q="magic")


# ----------------------------------------------------------------------------- consistency


@pytest.fixture(scope="module")
def ca_runs():
    t = np.arange(0, 3, 1 / 120)
    q, sigma = 2.0e5, 0.03
    x, z = simulate_model("ca", t, q, sigma, runs=40, seed=11)
    return t, x, z, q, sigma


def test_nis_nees_chi_square(ca_runs):
    t, x, z, q, sigma = ca_runs
    M = z.shape[1]
    for smoothed in (False, True):
        est = smooth if smoothed else kalman_filter
        r = est(t, z, sigma, model="ca", q=q)
        # NIS: mean normalised innovation squared over all runs, vs chi^2 with that many dof
        dof = M * (t.size - 3)
        lo, hi = stats.chi2.ppf([0.0005, 0.9995], dof) / dof
        assert lo < float(np.mean(r.nis_mean)) < hi
        # NEES per state component, across the independent runs at a few times
        for k in (60, 180, 300):
            for est_, true_, std_ in (
                (r.x_mm, x[..., 0], r.x_std_mm),
                (r.v_mm_s, x[..., 1], r.v_std_mm_s),
                (r.a_mm_s2, x[..., 2], r.a_std_mm_s2),
            ):
                nees = np.sum(((est_[k] - true_[k]) / std_[k]) ** 2)
                lo, hi = stats.chi2.ppf([0.0005, 0.9995], M)
                assert lo < nees < hi, (smoothed, k, nees)


def test_smoother_vs_filter(ca_runs):
    t, x, z, q, sigma = ca_runs
    s = smooth(t, z, sigma, model="ca", q=q)
    f = kalman_filter(t, z, sigma, model="ca", q=q)
    assert np.all(s.a_std_mm_s2 <= f.a_std_mm_s2 * (1 + 1e-9))
    np.testing.assert_allclose(s.x_mm[-1], f.x_mm[-1])
    np.testing.assert_allclose(s.a_std_mm_s2[-1], f.a_std_mm_s2[-1])
    err_s = np.sqrt(np.mean((s.a_mm_s2 - x[..., 2]) ** 2))
    err_f = np.sqrt(np.mean((f.a_mm_s2 - x[..., 2]) ** 2))
    assert err_s < 0.8 * err_f


def test_auto_q_recovers_true_level(ca_runs):
    t, x, z, q, sigma = ca_runs
    zz = z[:, :6]
    known = tune_noise(t, zz, sigma, model="ca", sigma_scale=1.0)
    assert np.all((known.q_psd > q / 2) & (known.q_psd < q * 2))
    assert np.all(known.r_scale == 1.0)
    # default: the given sigma as relative weights, its scale fitted (4x under-reported)
    fitted = tune_noise(t, zz, sigma / 4, model="ca")
    np.testing.assert_allclose(np.sqrt(fitted.r_scale), 4.0, rtol=0.1)
    assert np.all((fitted.q_psd > q / 2) & (fitted.q_psd < q * 2))
    r = smooth(t, zz, None, model="ca")  # unknown sigma: concentrated likelihood
    assert np.all((r.q_psd > q / 3) & (r.q_psd < q * 3))
    np.testing.assert_allclose(np.nanmedian(r.sigma_mm, axis=0), sigma, rtol=0.2)
    assert np.all(np.abs(r.nis_mean - 1) < 0.1)


def test_bandwidth_and_fixed_q_options(caplog):
    rng = np.random.default_rng(7)
    t = np.arange(0, 3, 1 / 120)
    z = np.sin(2 * np.pi * t) + 0.02 * rng.standard_normal(t.size)
    r = smooth(t, z, 0.02, bandwidth_hz=8.0)
    assert r.bandwidth_hz == pytest.approx(8.0)
    r = smooth(t, z, None, bandwidth_hz=8.0)  # r by ML, ratio fixed
    assert r.bandwidth_hz == pytest.approx(8.0, rel=1e-6)
    r = smooth(t, z, None, model="cj")  # joint ML of q and r ...
    r2 = smooth(t, z, None, q=r.q_psd, model="cj")  # ... is also the ML r for that q
    assert np.nanmedian(r2.sigma_mm) == pytest.approx(np.nanmedian(r.sigma_mm), rel=0.03)
    with caplog.at_level(logging.WARNING):
        line = smooth(t, 2.0 * t + 0.02 * rng.standard_normal(t.size), 0.02)
    # a line has no motion above the noise: reported in the result, no warning
    assert not line.has_signal and line.search_edge == "low"
    assert "edge" not in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):  # trusted sigma 20x too small: hardly smoothed
        bad = smooth(t, z, 0.001, sigma_scale=1.0, model="cj")
    assert bad.search_edge == "high" and "upper edge" in caplog.text


# ----------------------------------------------------------------------------- batch helper


def test_estimate_states_many_targets():
    rng = np.random.default_rng(8)
    t = np.arange(0, 3, 1 / 120)
    w = 2 * np.pi * 2
    pts = []
    for k, tk in enumerate(t):
        for name, amp in (("table", 3.0), ("floor1", 6.0)):
            x = amp * np.sin(w * tk)
            y = 0.5 * amp * np.cos(w * tk)
            valid = not (name == "floor1" and 100 <= k < 140)
            cov = np.diag([0.02**2, 0.03**2]) if name == "table" else np.full((2, 2), np.nan)
            pts.append(
                PlanePoint(
                    k,
                    float(tk),
                    name,
                    float(x + 0.02 * rng.standard_normal()) if valid else float("nan"),
                    float(y + 0.02 * rng.standard_normal()) if valid else float("nan"),
                    cov,
                    valid,
                )
            )
    pts.append(PlanePoint(0, 0.0, "ghost", 1.0, 1.0))
    states = estimate_states(pts)
    assert len(states) == len(pts)
    assert [s.target for s in states] == [p.target for p in pts]
    assert [s.frame for s in states] == [p.frame for p in pts]
    assert not states[-1].valid
    fl = [s for s in states if s.target == "floor1"]
    assert not fl[120].valid and fl[100].valid and fl[139].valid
    tb = [s for s in states if s.target == "table"]
    ax = np.array([s.ax_mm_s2 for s in tb])
    ay = np.array([s.ay_mm_s2 for s in tb])
    ax_true = -3.0 * w**2 * np.sin(w * t)
    ay_true = -1.5 * w**2 * np.cos(w * t)
    mid = slice(30, -30)
    assert np.sqrt(np.mean((ax - ax_true)[mid] ** 2)) < 0.03 * np.max(np.abs(ax_true))
    assert np.sqrt(np.mean((ay - ay_true)[mid] ** 2)) < 0.05 * np.max(np.abs(ay_true))
    assert tb[50].std.shape == (6,) and np.all(np.isfinite(tb[50].std))


# ----------------------------------------------------------------------------- car model

CAR_PARAMS = np.array([3.0, 0.05, 8.0, 0.3])


@pytest.fixture(scope="module")
def car_runs():
    """Exact paths of the car model (two resonant factors), scaled to ~2000 mm/s^2 rms."""
    rng = np.random.default_rng(21)
    t = np.arange(0, 4, 1 / 120)
    dt = np.diff(t, prepend=t[0])
    F, Q1 = model_matrices("car", dt, params=CAR_PARAMS)
    runs, n = 30, 6
    x = np.zeros((t.size, runs, n))
    L = np.linalg.cholesky(Q1[1] + 1e-30 * np.eye(n))
    for k in range(1, t.size):
        x[k] = x[k - 1] @ F[k].T + rng.standard_normal((runs, n)) @ L.T
    s = 2000.0 / np.std(x[t.size // 2 :, :, 2])
    x *= s
    sigma = 0.02
    z = x[..., 0] + sigma * rng.standard_normal((t.size, runs))
    return t, x, z, s * s, sigma


def test_car_psd_matches_polynomial():
    from stvision.estimate._models import car_polynomial
    from stvision.estimate._whittle import car_psd

    f = np.array([0.5, 3.0, 7.0, 20.0])
    ref = 2.0 / np.abs(np.polyval(car_polynomial(CAR_PARAMS), 2j * np.pi * f)) ** 2
    np.testing.assert_allclose(car_psd(CAR_PARAMS, 2.0, f), ref, rtol=1e-10)


def test_car_whittle_recovers_model(car_runs):
    t, x, z, q, sigma = car_runs
    r = smooth(t, z[:, :4], sigma, model="car")
    p = np.asarray(r.model_params)
    np.testing.assert_allclose(
        p[:, 0], 3.0, rtol=0.15
    )  # the resonance (4 s: 0.25 Hz bins); the second
    # (roll-off) factor is weakly identified under the noise floor and is not checked
    # (q trades off against that factor's frequency, so it is not checked either)
    auto = smooth(t, z[:, :4], sigma)  # ranks car above cj by likelihood on car data
    assert auto.model == "car"


def test_car_whittle_scoring_matches_dense_reference(car_runs):
    # the Whittle fit's Fisher scoring (analytic gradient) must reach the optimum that a
    # thorough reference search finds: scipy's Nelder-Mead started from the truth and
    # restarted to convergence, on exact car paths
    from scipy.optimize import minimize

    from stvision.estimate import _whittle

    t, x, z, q, sigma = car_runs
    T = float(t[1] - t[0])
    for j in range(2):
        s = _whittle.whittle_setup(z[:, j], T, sigma**2, False)
        # gradient of the objective against central differences at the starts
        U = s.starts
        f, g, _ = _whittle.whittle_nll_grad(s, U, s.per, s.r)
        np.testing.assert_allclose(f, _whittle.whittle_nll(s, U, s.per, s.r))
        for i in range(U.shape[1]):
            e = np.zeros(U.shape[1])
            e[i] = 1e-6
            num = _whittle.whittle_nll(s, U + e, s.per, s.r) - _whittle.whittle_nll(
                s, U - e, s.per, s.r
            )
            np.testing.assert_allclose(g[:, i], num / 2e-6, rtol=1e-4, atol=1e-3)
        (X, fX) = _whittle.whittle_fit_group([s])[0]
        u0 = np.r_[np.log(CAR_PARAMS), np.log(q), np.log(sigma**2)]
        fun = lambda u, s=s: float(_whittle.whittle_nll(s, u[None], s.per, s.r)[0])  # noqa: E731
        best = minimize(fun, u0, method="Nelder-Mead", options={"maxfev": 6000, "xatol": 1e-6})
        for _ in range(3):  # restarts: Nelder-Mead stalls in curved valleys
            best = minimize(fun, best.x, method="Nelder-Mead", options={"maxfev": 6000})
        assert np.min(fX) <= best.fun + 1e-3
        k = int(np.argmin(fX))
        # the same optimum: the resonance's frequency and damping agree
        np.testing.assert_allclose(np.exp(X[k, :2]), np.exp(best.x[:2]), rtol=0.02)


def test_car_auto_beats_cj_on_car_data(car_runs):
    # the Whittle fit alone used to settle on a spurious weakly damped factor near Nyquist
    # on some paths; candidates are now ranked by the exact likelihood
    t, x, z, q, sigma = car_runs
    auto = smooth(t, z[:, :4], sigma)
    cj = smooth(t, z[:, :4], sigma, model="cj")
    err = lambda e: np.sqrt(np.mean((e.a_mm_s2 - x[:, :4, 2])[30:-30] ** 2))  # noqa: E731
    assert err(auto) < 0.8 * err(cj)


def test_car_nis_nees_chi_square(car_runs):
    t, x, z, q, sigma = car_runs
    M = z.shape[1]
    for est in (kalman_filter, smooth):
        r = est(t, z, sigma, model="car", q=q, model_params=CAR_PARAMS)
        dof = M * (t.size - 6)
        lo, hi = stats.chi2.ppf([0.0005, 0.9995], dof) / dof
        assert lo < float(np.mean(r.nis_mean)) < hi
        for k in (120, 300, 450):
            for i, (e, s) in enumerate(
                ((r.x_mm, r.x_std_mm), (r.v_mm_s, r.v_std_mm_s), (r.a_mm_s2, r.a_std_mm_s2))
            ):
                nees = np.sum(((e[k] - x[k, :, i]) / s[k]) ** 2)
                lo, hi = stats.chi2.ppf([0.0005, 0.9995], M)
                assert lo < nees < hi, (est.__name__, k, i, nees)


def test_car_online_matches_batch_filter(car_runs):
    from stvision.estimate import OnlineEstimator

    t, x, z, q, sigma = car_runs
    res = smooth(t, z[:, :2], sigma, model="car")
    est = OnlineEstimator.from_result(res, "f")
    cov = np.eye(2) * sigma**2
    out = [
        est.update(PlanePoint(i, float(t[i]), "f", float(z[i, 0]), float(z[i, 1]), cov))
        for i in range(t.size)
    ]
    kf = kalman_filter(t, z[:, :2], sigma, model="car", q=res.q_psd, model_params=res.model_params)
    a = np.array([[s.ax_mm_s2, s.ay_mm_s2] for s in out])
    scale = np.max(np.abs(kf.a_mm_s2))
    np.testing.assert_allclose(a[240:], kf.a_mm_s2[240:], atol=1e-3 * scale)  # prior forgotten
    with pytest.raises(ValueError):
        OnlineEstimator("g", model="car")


def test_sigma_under_reported_gives_same_accuracy(car_runs):
    """Tracker sigmas 4x too small (and varying): sigma_scale='auto' recovers the scale."""
    t, x, z, q, sigma = car_runs
    rng = np.random.default_rng(5)
    rel = rng.uniform(0.7, 1.4, (t.size, 2))  # per-sample noise, known up to a factor
    zz = x[:, :2, 0] + sigma * rel * rng.standard_normal((t.size, 2))
    good = smooth(t, zz, sigma * rel, sigma_scale=1.0)
    low = smooth(t, zz, sigma * rel / 4)
    np.testing.assert_allclose(low.sigma_scale, 4.0, rtol=0.15)
    err = lambda e: np.sqrt(np.mean((e.a_mm_s2 - x[:, :2, 2])[30:-30] ** 2, axis=0))  # noqa: E731
    assert np.all(err(low) < 1.1 * err(good))
    # trusting them hurts: the model's estimate is worse, and the self-checks say so
    trusted = smooth(t, zz, sigma * rel / 4, sigma_scale=1.0, fallback=False)
    assert np.all(err(trusted) > 1.3 * err(good))
    assert not trusted.checks.passed.any()
    fell_back = smooth(t, zz, sigma * rel / 4, sigma_scale=1.0)  # default: the measurements
    np.testing.assert_array_equal(fell_back.x_mm, zz)
    assert all(trusted.checks.reason) and all(trusted.checks.fallback == "")


def test_still_axis_has_no_signal_and_no_warning(caplog):
    rng = np.random.default_rng(8)
    t = np.arange(0, 2, 1 / 120)
    w = 2 * np.pi * 2.5
    z = np.c_[3 * np.sin(w * t), np.zeros(t.size)] + 0.015 * rng.standard_normal((t.size, 2))
    with caplog.at_level(logging.WARNING):
        # under-reported 2.5x (a white noise several times the tracker's on an axis without
        # motion is flagged: test_broadband_motion_taken_for_noise_is_flagged)
        r = smooth(t, z, np.full(z.shape, 0.006))
    assert caplog.text == ""
    assert list(r.has_signal) == [True, False]
    assert r.search_edge[1] == "low"
    a_err = np.sqrt(np.mean((r.a_mm_s2[30:-30, 0] + 3 * w**2 * np.sin(w * t[30:-30])) ** 2))
    assert a_err < 0.02 * 3 * w**2
    assert np.std(r.a_mm_s2[:, 1]) < 0.01 * 3 * w**2  # the still axis stays still


def test_car_stationary_cov_matches_spectrum():
    from stvision.estimate._models import car_stationary_cov
    from stvision.estimate._whittle import car_psd

    P = car_stationary_cov(CAR_PARAMS, 3.0)
    w = np.linspace(1e-3, 2e3, 400001)
    for k in range(3):  # variance of the k-th derivative of a: integral of w^(4+2k) S(w)
        var = np.trapezoid(w ** (4 + 2 * k) * car_psd(CAR_PARAMS, 3.0, w / (2 * np.pi)), w) / np.pi
        np.testing.assert_allclose(P[k, k], var, rtol=2e-3)
    assert np.allclose(P, P.T) and np.all(np.linalg.eigvalsh(P) > 0)


@pytest.mark.slow
def test_car_record_edges_are_time_symmetric():
    """A stationary path's first and last accelerations are equally well determined.

    The smoother's estimate at the first sample is conditioned on the future only, at the
    last on the past only; for a stationary process they are mirror images, so their
    errors must agree in size and be covered by the reported standard deviations (a
    diffuse acceleration prior let the first sample's noise through: ~3x the error).
    """
    from stvision.estimate._models import car_stationary_cov

    rng = np.random.default_rng(5)
    t = np.arange(0, 2, 1 / 120)
    dt = np.diff(t, prepend=t[0])
    F, Q1 = model_matrices("car", dt, params=CAR_PARAMS)
    runs, n = 200, 6
    L = np.linalg.cholesky(Q1[1] + 1e-30 * np.eye(n))
    x = np.zeros((t.size, runs, n))
    x[0, :, 2:] = (
        rng.standard_normal((runs, 4)) @ np.linalg.cholesky(car_stationary_cov(CAR_PARAMS, 1.0)).T
    )
    for k in range(1, t.size):
        x[k] = x[k - 1] @ F[k].T + rng.standard_normal((runs, n)) @ L.T
    s = 2000.0 / np.std(x[:, :, 2])
    x *= s
    sigma = 0.02
    z = x[..., 0] + sigma * rng.standard_normal((t.size, runs))
    r = smooth(t, z, sigma, model="car", q=s * s, model_params=CAR_PARAMS)
    e0 = r.a_mm_s2[0] - x[0, :, 2]
    e1 = r.a_mm_s2[-1] - x[-1, :, 2]
    rms0, rms1 = np.sqrt(np.mean(e0**2)), np.sqrt(np.mean(e1**2))
    assert 0.75 < rms0 / rms1 < 1.33, (rms0, rms1)
    for e, sd in ((e0, r.a_std_mm_s2[0]), (e1, r.a_std_mm_s2[-1])):
        lo, hi = stats.chi2.ppf([0.0005, 0.9995], runs)
        assert lo < np.sum((e / sd) ** 2) < hi


# ----------------------------------------------------------------------------- adaptive q


def enveloped_car_paths(t: np.ndarray, runs: int, seed: int):
    """Exact car-model paths whose driving-noise level follows a rise/hold/decay envelope.

    The process noise at step k is ``q env(t_k)^2`` (known truth of the local level), with
    quiet ends (``env`` = 0.02 there): an earthquake-like non-stationary record.
    """
    from stvision.estimate._models import car_stationary_cov

    rng = np.random.default_rng(seed)
    dt = np.diff(t, prepend=t[0])
    F, Q1 = model_matrices("car", dt, params=CAR_PARAMS)
    n = 6
    u = np.clip((t - t[0] - 0.3) / (t[-1] - t[0] - 0.6), 0, 1)
    env = np.maximum(np.sin(np.pi * u) ** 3, 0.02)
    L = np.linalg.cholesky(Q1 + 1e-30 * np.eye(n))  # per step (irregular steps)
    x = np.zeros((t.size, runs, n))
    P = car_stationary_cov(CAR_PARAMS, 1.0)
    x[0, :, 2:] = env[0] * rng.standard_normal((runs, 4)) @ np.linalg.cholesky(P).T
    for k in range(1, t.size):
        x[k] = x[k - 1] @ F[k].T + env[k] * rng.standard_normal((runs, n)) @ L[k].T
    x *= 3000.0 / np.max(np.std(x[:, :, 2], axis=1))
    return x, env


@pytest.mark.slow
def test_adaptive_q_on_enveloped_record():
    rng = np.random.default_rng(4)
    T = 1 / 120
    t = np.arange(0, 5, T) + 2e-4 * rng.integers(-4, 5, 600)  # irregular steps (jitter)
    runs, sigma = 8, 0.02
    x, env = enveloped_car_paths(t, runs, seed=4)
    z = x[..., 0] + sigma * rng.standard_normal((t.size, runs))
    gap = (t > 2.0) & (t < 2.25)  # occlusion in the strong phase, axes 0 and 1
    z[gap, :2] = np.nan
    ad = smooth(t, z, sigma)
    # white noise: the stationary model's misfit of this record is not to be taken up by
    # a correlated-noise model (compared here: the adaptive fit's stationary stage)
    st = smooth(t, z, sigma, adaptive=False, noise="white")
    assert ad.model == st.model == "car"
    assert ad.adaptive.all() and st.adaptive is None and st.q_scale_t is None
    assert np.all(ad.loglik - ad.loglik_stationary > 20)
    np.testing.assert_allclose(ad.loglik_stationary, st.loglik)
    # the local level follows the envelope: quiet ends, strong middle
    mid = np.abs(t - 2.5) < 0.5
    ends = (t < 0.3) | (t > 4.7)
    lvl = np.median(ad.q_scale_t[mid], axis=0) / np.median(ad.q_scale_t[ends], axis=0)
    assert np.all(lvl > 8), lvl  # true: (1 / 0.02)^2 = 2500, blurred by the frames

    def rms(r, i, attr):
        return np.sqrt(np.mean((getattr(r, attr) - x[:, :, i])[~gap] ** 2))

    assert rms(ad, 2, "a_mm_s2") < 0.85 * rms(st, 2, "a_mm_s2")
    assert rms(ad, 1, "v_mm_s") < 0.92 * rms(st, 1, "v_mm_s")
    # consistency: NEES at well-separated samples (independent errors) within chi-square
    ks = np.arange(15, t.size, 60)
    ks = ks[~gap[ks]]
    ests = ((ad.x_mm, ad.x_std_mm), (ad.v_mm_s, ad.v_std_mm_s), (ad.a_mm_s2, ad.a_std_mm_s2))
    for i, (e, sd) in enumerate(ests):
        nees = np.sum(((e[ks] - x[ks, :, i]) / sd[ks]) ** 2)
        lo, hi = stats.chi2.ppf([0.0005, 0.9995], ks.size * runs)
        assert lo < nees < hi, (i, nees / (ks.size * runs))
    # through the gap the covariance grows with the local level: errors stay covered
    g = np.flatnonzero(gap)[::6]
    nees = np.sum(((ad.a_mm_s2[g, :2] - x[g, :2, 2]) / ad.a_std_mm_s2[g, :2]) ** 2)
    assert nees < stats.chi2.ppf(0.9995, 2 * g.size)
    assert np.all(ad.a_std_mm_s2[gap, 0] > 1.5 * np.median(ad.a_std_mm_s2[mid & ~gap, 0]))
    assert kalman_filter(t, z[:, :1], sigma).adaptive is None  # causal: off by default


@pytest.mark.slow
def test_adaptive_q_leaves_stationary_data_alone(car_runs):
    t, x, z, q, sigma = car_runs
    ad = smooth(t, z[:, :10], sigma)
    st = smooth(t, z[:, :10], sigma, adaptive=False)
    assert np.count_nonzero(ad.adaptive) <= 2
    assert np.all(ad.loglik >= ad.loglik_stationary - 1e-6)
    err = lambda r: np.sqrt(np.mean((r.a_mm_s2 - x[:, :10, 2]) ** 2, axis=0))  # noqa: E731
    assert np.all(err(ad) < 1.03 * err(st))
    same = ~ad.adaptive
    np.testing.assert_array_equal(ad.a_mm_s2[:, same], st.a_mm_s2[:, same])


def test_kalman_blocks_of_steps_change_nothing(monkeypatch):
    """Process noise and smoother gains are built per block of steps (memory): any block
    size gives bit-identical results (per-step noise levels, extra noise, gaps)."""
    from stvision.estimate import _kalman

    rng = np.random.default_rng(8)
    N, B = 200, 3
    dt = np.full(N, 1 / 120)
    dt[50] = 0.03
    F, Q1 = model_matrices("cj", dt)
    z = np.cumsum(rng.standard_normal((N, B)), axis=0)
    valid = rng.random((N, B)) > 0.1
    R = np.full((N, B), 0.04)
    x0, P0 = np.zeros((B, 4)), np.tile(np.eye(4) * 1e4, (B, 1, 1))
    qscale_t, Qc = np.exp(rng.standard_normal((N, B))), 0.1 * Q1
    h = np.array([1.0, 0, 0, 0])

    def run():
        qs = np.array([1.0, 2.0, 5.0])
        problem = _kalman.KalmanProblem(F, Q1, qs, h, z, R, valid, x0, P0, Qc=Qc, qscale_t=qscale_t)
        fp = _kalman.kalman_forward(problem, n_diffuse=3)
        return fp, _kalman.rts_backward(F, fp)

    monkeypatch.setattr(_kalman, "BLOCK_STEPS", 10**9)
    monkeypatch.setattr(_kalman, "BLOCK_DOUBLES", 10**12)
    fa, (xa, Pa) = run()
    monkeypatch.setattr(_kalman, "BLOCK_STEPS", 7)
    fb, (xb, Pb) = run()
    np.testing.assert_array_equal(fa.xf, fb.xf)
    np.testing.assert_array_equal(fa.sum_logS, fb.sum_logS)
    np.testing.assert_array_equal(xa, xb)
    np.testing.assert_array_equal(Pa, Pb)
