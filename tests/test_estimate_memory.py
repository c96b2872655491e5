"""Offline estimation in bounded memory: checkpointed smoother, blocks, step tables."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from stvision.estimate import _kalman, kalman_filter, smooth
from stvision.estimate._kalman import Columns, KalmanProblem, kalman_forward, kalman_smooth
from stvision.estimate._models import car_matrices, car_steps, model_matrices, model_steps

CAR = np.array([1.5, 0.1, 8.0, 0.6])


def one_block(monkeypatch):
    monkeypatch.setattr(_kalman, "BLOCK_STEPS", 10**9)
    monkeypatch.setattr(_kalman, "BLOCK_DOUBLES", 10**12)


def small_blocks(monkeypatch, steps):
    monkeypatch.setattr(_kalman, "BLOCK_STEPS", steps)
    monkeypatch.setattr(_kalman, "BLOCK_DOUBLES", 4 * steps * 36)


def car_problem(N: int, B: int, seed: int):
    """A scaled ``car`` problem with a gap, irregular steps, missing samples and a
    per-step process-noise level (the adaptive smoother's inputs)."""
    rng = np.random.default_rng(seed)
    T = 1 / 120
    dt = np.full(N, T) + 1e-4 * rng.integers(-2, 3, N)
    dt[0] = 0.0
    F, Q1 = car_steps(dt, CAR)
    g = T ** np.arange(6)
    F = F.with_table(F.table * (g[:, None] / g[None, :]))
    Q1 = Q1.with_table(Q1.table * np.outer(g, g))
    z = np.cumsum(np.cumsum(rng.standard_normal((N, B)), axis=0), axis=0) * 1e-3
    valid = rng.random((N, B)) > 0.05
    valid[N // 3 : N // 3 + 40] = False  # a gap
    R = np.full((N, B), 1e-4)
    x0 = np.zeros((B, 6))
    P0 = np.tile(np.diag(10.0 ** np.arange(6, 0, -1)), (B, 1, 1))
    rho = np.exp(0.5 * rng.standard_normal((N, B)))
    h = np.eye(6)[0]
    return F, Q1, np.full(B, 1e3), h, z, R, valid, x0, P0, rho


def test_step_tables_are_the_dense_matrices():
    rng = np.random.default_rng(3)
    dt = np.diff(np.cumsum(1 / 120 + 2e-4 * rng.integers(-3, 4, 500)), prepend=0.0)
    for model, kw in (("ca", {}), ("cj", {}), ("singer", {"tau_s": 0.2}), ("car", {"params": CAR})):
        F, Q = model_matrices(model, dt, **kw)
        Fs, Qs = model_steps(model, dt, **kw)
        assert Fs.table.shape[0] < 50 and Fs.shape == F.shape and Fs.ndim == 3  # of 500
        np.testing.assert_array_equal(Fs.dense(), F)
        np.testing.assert_array_equal(Qs[17:40], Q[17:40])
        np.testing.assert_array_equal(Qs[5], Q[5])
    F, _ = car_matrices(dt, CAR)
    np.testing.assert_array_equal(car_steps(dt, CAR)[0].dense(), F)


@pytest.mark.slow
@pytest.mark.parametrize(("N", "steps"), [(20_000, 500), (4000, 7)])
def test_checkpointed_smoother_equals_stored_pass(monkeypatch, N, steps):
    """The smoother with small blocks re-run from checkpoints gives the same numbers as
    the forward pass stored whole (one block) and smoothed."""
    B = 2
    F, Q1, qs, h, z, R, valid, x0, P0, rho = car_problem(N, B, seed=5)
    one_block(monkeypatch)
    problem = KalmanProblem(F, Q1, qs, h, z, R, valid, x0, P0, qscale_t=rho)
    fp = kalman_forward(problem, n_diffuse=6)
    xs, Ps = _kalman.rts_backward(F, fp)
    small_blocks(monkeypatch, steps)
    fs, xb, Pb = kalman_smooth(problem, n_diffuse=6)
    np.testing.assert_array_equal(xb, xs)
    np.testing.assert_array_equal(Pb, np.diagonal(Ps, axis1=-2, axis2=-1))
    for a in ("sum_logS", "sum_nis", "m"):
        np.testing.assert_array_equal(getattr(fs, a), getattr(fp, a))
    # the filter's own moments, and the first states only
    ff, xf, Pf = kalman_smooth(problem, n_diffuse=6, smoothed=False, states=3)
    np.testing.assert_array_equal(xf, fp.xf[..., :3])
    np.testing.assert_array_equal(Pf, np.diagonal(fp.Pf, axis1=-2, axis2=-1)[..., :3])
    np.testing.assert_array_equal(ff.sum_nis, fp.sum_nis)
    # sanity against an independent fact: smoothing never raises a variance
    assert np.all(Pb <= np.diagonal(fp.Pf, axis1=-2, axis2=-1) * (1 + 1e-9))


def test_columns_and_one_problem_sums(monkeypatch):
    """Shared columns (not copied) and a single problem (pairwise sums) give the same
    numbers as dense inputs, for any block size."""
    N = 3000
    F, Q1, _, h, z, R, valid, x0, P0, rho = car_problem(N, 2, seed=6)
    cols = np.array([1, 0, 1])
    rs = np.array([1.0, 2.0, 0.5])
    qs = np.array([1e3, 2e3, 5e2])
    dense = (z[:, cols], R[:, cols] * rs, valid[:, cols])
    view = (Columns(z, cols), Columns(R, cols, rs), Columns(valid, cols))
    one_block(monkeypatch)
    one = KalmanProblem(F, Q1, qs[:1], h, *(a[:, :1] for a in dense), x0[:1], P0[:1])
    ref = kalman_forward(
        KalmanProblem(F, Q1, qs, h, *dense, x0[cols], P0[cols]), store=False, n_diffuse=6
    )
    ref1 = kalman_forward(one)
    small_blocks(monkeypatch, 64)
    got = kalman_forward(
        KalmanProblem(F, Q1, qs, h, *view, x0[cols], P0[cols]), store=False, n_diffuse=6
    )
    np.testing.assert_array_equal(got.sum_logS, ref.sum_logS)
    np.testing.assert_array_equal(got.sum_nis, ref.sum_nis)
    got1 = kalman_forward(one)
    np.testing.assert_array_equal(got1.sum_logS, ref1.sum_logS)
    np.testing.assert_array_equal(got1.xf, ref1.xf)


@pytest.mark.slow
def test_smooth_and_filter_do_not_depend_on_blocks(monkeypatch):
    """The whole estimate (noise search, car candidates, adaptive level, final pass) is
    the same with small blocks as with one."""
    rng = np.random.default_rng(2)
    T = 1 / 120
    t = np.arange(2400) * T
    env = 0.05 + np.sin(np.pi * t / t[-1]) ** 4  # rises and decays: adaptive
    x = np.cumsum(np.cumsum(env * rng.standard_normal(t.size))) * 0.05
    z = np.stack([x, 0.3 * x[::-1]], axis=1) + 0.02 * rng.standard_normal((t.size, 2))
    z[900:930, 0] = np.nan
    runs = {}
    for name, setup in (("one", one_block), ("small", lambda m: small_blocks(m, 300))):
        setup(monkeypatch)
        runs[name] = (
            smooth(t, z, 0.02),
            smooth(t, z, 0.02, model="cj"),
            kalman_filter(t, z, 0.02, model="car", adaptive=True),
        )
    assert runs["one"][0].adaptive.any()  # the adaptive level was exercised
    for a, b in zip(runs["one"], runs["small"], strict=True):
        for f in ("x_mm", "v_mm_s", "a_mm_s2", "x_std_mm", "v_std_mm_s", "a_std_mm_s2"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        np.testing.assert_array_equal(a.loglik, b.loglik)


def _extra_peak(fn, *args, **kw) -> tuple[float, int]:
    """Peak traced memory of ``fn(*args, **kw)`` above the arrays it returns:
    ``(peak - returned, returned)``."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        out = fn(*args, **kw)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    kept = sum(a.nbytes for a in out[1:])
    return peak - kept, kept


@pytest.mark.slow
def test_smoother_memory_does_not_grow_with_the_record(monkeypatch):
    """Beyond its outputs, the checkpointed smoother's peak memory is set by its blocks:
    twice the record, about the same peak (a stored forward pass would double it)."""
    small_blocks(monkeypatch, 128)
    peaks = []
    for N in (1500, 3000):
        *args, rho = car_problem(N, 2, seed=7)
        extra, _ = _extra_peak(kalman_smooth, KalmanProblem(*args, qscale_t=rho), states=3)
        peaks.append(extra)
    assert peaks[1] < 1.3 * peaks[0], peaks
    # the stored pass, for scale: its moments alone are 2 (n + n^2) doubles per step
    assert peaks[1] < 0.3 * 3000 * 2 * 2 * (6 + 36) * 8


@pytest.mark.slow
def test_checkpoints_smooth_chosen_problems(monkeypatch):
    """Candidates scored in one checkpointed pass, the chosen ones smoothed from its
    checkpoints: the same numbers as the whole pass's smoother gives them, and (axes
    measured alike) as a smoother run on them alone."""
    from stvision.estimate._kalman import StepTable, kalman_checkpoints

    small_blocks(monkeypatch, 400)
    monkeypatch.setattr(_kalman, "KEEP_LAST_BYTES", 0)  # the last block re-run too
    N, B = 3000, 5
    F, Q1, _, h, z, R, valid, x0, P0, rho = car_problem(N, B, seed=9)
    valid = np.repeat(valid[:, :1], B, axis=1)
    Fb = StepTable(np.stack([F.table] * B, axis=1), F.index)
    Fb = Fb.with_table(Fb.table * (1 + 1e-3 * np.arange(B))[None, :, None, None])
    Qb = StepTable(np.stack([Q1.table] * B, axis=1), Q1.index)
    qs, rs, cols = np.geomspace(1e2, 1e4, B), np.linspace(1, 2, B), np.arange(B)
    args = (Fb, Qb, qs, h, Columns(z, cols), Columns(R, cols, rs), Columns(valid, cols), x0, P0)
    problem = KalmanProblem(*args, qscale_t=rho)
    ck = kalman_checkpoints(problem, n_diffuse=6)
    sel = np.array([3, 0])
    xs, Pd = ck.smooth(sel, states=3)
    with pytest.raises(RuntimeError):
        ck.smooth(sel)
    fa, xa, Pa = kalman_smooth(problem, n_diffuse=6, states=3)
    np.testing.assert_array_equal(xs, xa[:, sel])
    np.testing.assert_array_equal(Pd, Pa[:, sel])
    np.testing.assert_array_equal(ck.fp.sum_nis, fa.sum_nis)
    alone = (
        Fb.with_table(Fb.table[:, sel]),
        Qb.with_table(Qb.table[:, sel]),
        qs[sel],
        h,
        Columns(z, sel),
        Columns(R, sel, rs[sel]),
        Columns(valid, sel),
        x0[sel],
        P0[sel],
    )
    _, x1, P1 = kalman_smooth(KalmanProblem(*alone, qscale_t=rho[:, sel]), n_diffuse=6, states=3)
    np.testing.assert_array_equal(xs, x1)
    np.testing.assert_array_equal(Pd, P1)


def test_ranking_likelihood_from_the_tuning_pass():
    """cj's likelihood for the car/cj ranking comes from the noise search's last pass: with
    the given sigma trusted it is that of a separate pass; with its scale fitted, that of
    the prior scaled as the noise (the separate pass keeps the prior: nearly the same)."""
    from stvision.estimate._passes import forward_pass, kalman_problem, model_steps_of
    from stvision.estimate._tune import tune, tune_ranked
    from stvision.estimate._types import N_DIFFUSE_CAR, prepare

    rng = np.random.default_rng(4)
    t = np.arange(1500) / 120
    z = np.stack([np.sin(2 * np.pi * 1.3 * t), 0.5 * np.cos(2 * np.pi * 0.7 * t)], axis=1)
    z = z * 20 + 0.02 * rng.standard_normal(z.shape)
    for scale, exact in ((1.0, True), ("auto", False)):
        rec = prepare(t, z, 0.02, None, scale)
        F, Q1 = model_steps_of(rec, "cj", 0.1)
        choice, ll = tune_ranked(rec, F, Q1, "auto", None, rank_diffuse=N_DIFFUSE_CAR)
        np.testing.assert_array_equal(choice.q_psd, tune(rec, F, Q1, "auto", None).q_psd)
        problem = kalman_problem(rec, F, Q1, choice.q_psd, choice.r_scale, np.arange(2))
        fp = forward_pass(problem, n_diffuse=6)
        if exact:
            np.testing.assert_array_equal(ll, fp.loglik())
        else:
            np.testing.assert_allclose(ll, fp.loglik(), rtol=0, atol=0.05)
            assert not np.array_equal(ll, fp.loglik())
