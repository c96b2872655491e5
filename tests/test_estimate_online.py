"""Online (causal) estimator."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.estimate import OnlineBank, OnlineEstimator, kalman_filter, smooth
from stvision.estimate._models import model_matrices
from stvision.records import PlanePoint

COV = np.eye(2) * 0.02**2


def points(t, x, y, target="f", cov=COV):
    return [
        PlanePoint(i, float(t[i]), target, float(x[i]), float(y[i]), cov) for i in range(t.size)
    ]


def test_matches_batch_filter_after_transient():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.7, 1.3, 600)) / 120.0
    x = 5 * np.sin(2 * np.pi * 3 * t) + 0.02 * rng.standard_normal(t.size)
    y = 2 * np.cos(2 * np.pi * 2 * t) + 0.02 * rng.standard_normal(t.size)
    for model in ("cj", "ca"):
        est = OnlineEstimator("f", model=model, bandwidth_hz=10.0)
        out = [est.update(p) for p in points(t, x, y)]
        kf = kalman_filter(t, np.c_[x, y], 0.02, model=model, q=est.q, sigma_scale=1.0)
        ax = np.array([[s.ax_mm_s2, s.ay_mm_s2] for s in out])
        np.testing.assert_allclose(ax[240:], kf.a_mm_s2[240:], rtol=1e-6, atol=1e-4)
        sd = np.array([s.std[4] for s in out])
        np.testing.assert_allclose(sd[240:], kf.a_std_mm_s2[240:, 0], rtol=1e-6)


def test_prediction_ahead_within_std():
    rng = np.random.default_rng(1)
    t = np.arange(0, 4, 1 / 120)
    q, sigma, lead = 1.0e5, 0.02, 0.02
    # exact CA paths sampled finely so the truth at t + lead is known
    tf = np.arange(0, 4 + 2 * lead, 1 / 1200)
    F, Q = model_matrices("ca", np.full(tf.size, 1 / 1200))
    L = np.linalg.cholesky(q * Q[1])
    xs = np.zeros((tf.size, 2, 3))
    for k in range(1, tf.size):
        xs[k] = xs[k - 1] @ F[1].T + rng.standard_normal((2, 3)) @ L.T
    idx = np.round(t * 1200).astype(int)
    z = xs[idx, :, 0] + sigma * rng.standard_normal((t.size, 2))
    est = OnlineEstimator("f", model="ca", q=q, sigma_mm=sigma)
    e = []
    for i, p in enumerate(points(t, z[:, 0], z[:, 1])):
        est.update(p)
        s = est.predict(p.t_s + lead)
        truth = xs[idx[i] + int(round(lead * 1200))]
        if i > 60:
            e.append(
                [
                    (s.x_mm - truth[0, 0]) / s.std[0],
                    (s.vx_mm_s - truth[0, 1]) / s.std[2],
                    (s.ay_mm_s2 - truth[1, 2]) / s.std[5],
                ]
            )
    rms = np.sqrt(np.mean(np.square(e), axis=0))
    assert np.all((rms > 0.8) & (rms < 1.25)), rms
    # prediction does not change the filter
    before = est.predict(est.t_s + 0.1)
    est.predict(est.t_s + 1.0)
    assert est.predict(est.t_s + 0.1).x_mm == before.x_mm


def test_coast_invalid_then_reinit():
    t = np.arange(0, 3, 1 / 120)
    x = 10.0 * t
    est = OnlineEstimator("f", coast_s=0.1, reinit_s=0.5)
    pts = points(t, x, 0 * x)
    out = []
    for i, p in enumerate(pts):
        if 120 <= i < 240:  # lost for one second
            p = PlanePoint(p.frame, p.t_s, "f", float("nan"), float("nan"), COV, False)
        out.append(est.update(p))
    assert out[119].valid and out[130].valid and not out[133].valid and not out[239].valid
    assert out[125].vx_mm_s == pytest.approx(10.0, abs=0.5)
    # re-initialised at the first point after the loss: position = measurement,
    # velocity prior broad again
    assert out[240].valid
    assert out[240].x_mm == pytest.approx(x[240])
    assert out[240].std[2] > 100.0
    assert out[-1].vx_mm_s == pytest.approx(10.0, abs=0.5)
    # state before initialisation
    fresh = OnlineEstimator("g")
    assert not fresh.predict(1.0).valid
    assert not fresh.update(PlanePoint(0, 0.0, "g", float("nan"), 0.0)).valid


def test_out_of_order_dropped_and_gate():
    est = OnlineEstimator("f", gate_nis=25.0)
    for i in range(50):
        est.update(PlanePoint(i, i / 120, "f", 0.0, 0.0, COV))
    s = est.update(PlanePoint(10, 10 / 120, "f", 5.0, 5.0, COV))
    assert s.t_s == pytest.approx(49 / 120) and abs(s.x_mm) < 0.1
    s = est.update(PlanePoint(50, 50 / 120, "f", 3.0, 0.0, COV))  # outlier: rejected
    assert est.n_rejected == 1 and abs(s.x_mm) < 0.1


def test_bank_and_from_result():
    rng = np.random.default_rng(2)
    t = np.arange(0, 2, 1 / 120)
    x = np.sin(2 * np.pi * 2 * t) + 0.02 * rng.standard_normal(t.size)
    res = smooth(t, np.c_[x, x], 0.02)
    est = OnlineEstimator.from_result(res, "a")
    np.testing.assert_allclose(est.q, res.q_psd)
    bank = OnlineBank(per_target={"b": {"bandwidth_hz": 5.0}}, coast_s=0.05)
    for k in range(t.size):
        out = bank.update(
            [
                PlanePoint(k, float(t[k]), "a", float(x[k]), 0.0, COV),
                PlanePoint(k, float(t[k]), "b", float(2 * x[k]), 0.0, COV),
            ]
        )
    assert set(out) == {"a", "b"}
    pred = bank.predict(t[-1] + 0.2)
    assert not pred["a"].valid and np.isfinite(pred["b"].x_mm)
    assert bank.estimators["b"].coast_s == 0.05


def test_fixed_lag_equals_batch_smoother_on_the_window():
    """Lag k: the state k updates back equals the RTS smoother of the data up to now."""
    rng = np.random.default_rng(3)
    t = np.arange(0, 2.5, 1 / 240)
    w = 2 * np.pi * 3
    x = 5 * np.sin(w * t) + 0.02 * rng.standard_normal(t.size)
    y = 2 * np.cos(w * t) + 0.02 * rng.standard_normal(t.size)
    pts = points(t, x, y)
    k = 4
    est = OnlineEstimator("f", model="cj", bandwidth_hz=15.0, sigma_mm=0.02, lag_frames=k)
    out = [est.update(p) for p in pts]
    assert out[k].t_s == pytest.approx(t[0]) and out[-1].t_s == pytest.approx(t[-1 - k])
    for j in (400, 500):  # prior forgotten: the batch smoother over t[: j + 1]
        sm = smooth(t[: j + 1], np.c_[x, y][: j + 1], 0.02, model="cj", q=est.q, sigma_scale=1.0)
        s = out[j]
        assert s.t_s == pytest.approx(t[j - k])
        np.testing.assert_allclose([s.ax_mm_s2, s.ay_mm_s2], sm.a_mm_s2[j - k], rtol=1e-5)
        np.testing.assert_allclose(s.std[4], sm.a_std_mm_s2[j - k, 0], rtol=1e-5)
    # accuracy: lagged smoother beats the causal filter on the acceleration
    filt = OnlineEstimator("f", model="cj", bandwidth_hz=15.0, sigma_mm=0.02)
    f_out = [filt.update(p) for p in pts]
    ta = np.array([s.t_s for s in out[200:]])
    err_lag = np.array([s.ax_mm_s2 for s in out[200:]]) + 5 * w * w * np.sin(w * ta)
    err_f = np.array([s.ax_mm_s2 for s in f_out[200:]]) + 5 * w * w * np.sin(w * t[200:])
    assert np.sqrt(np.mean(err_lag**2)) < 0.8 * np.sqrt(np.mean(err_f**2))
    with pytest.raises(ValueError):
        OnlineEstimator("g", lag_frames=-1)


def test_update_without_output_keeps_the_same_filter():
    rng = np.random.default_rng(3)
    t = np.cumsum(np.full(300, 1 / 240))
    x = 5 * np.sin(2 * np.pi * 2 * t)
    a, b = OnlineEstimator("a", rate_hz=240.0), OnlineEstimator("a", rate_hz=240.0)
    for k in range(t.size):
        valid = k % 50 != 7  # include invalid points and the steady-state path
        p = PlanePoint(
            k,
            float(t[k]),
            "a",
            float(x[k] + 0.02 * rng.standard_normal()),
            0.0,
            np.eye(2) * 4e-4,
            valid,
        )
        sa = a.update(p)
        assert b.update(p, output=False) is None
        pa, pb = a.predict(t[k] + 0.003), b.predict(t[k] + 0.003)
        assert sa.frame == k
        np.testing.assert_array_equal(
            [pa.x_mm, pa.vx_mm_s, pa.ax_mm_s2, *pa.std], [pb.x_mm, pb.vx_mm_s, pb.ax_mm_s2, *pb.std]
        )
