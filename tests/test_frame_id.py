"""Online identification of the specimen frame (controller.frame_id) against frames with known
storeys, simulated independently (scipy's exact discretisation of the fixed-base equations)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from controller.frame_id import FrameIdentifier, FramePredictor
from controller.specimen import ShearFrame, from_ratios

DT = 1e-3


def _frame_response(frame: ShearFrame, a_t: np.ndarray) -> np.ndarray:
    """Relative floor displacements and velocities ``(n_samples, 2 n)`` of the fixed-base frame
    under the table acceleration ``a_t`` (mm/s^2), by ``scipy.signal.dlsim``."""
    m, c, k = frame.matrices()
    n = frame.n_floors
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = -np.linalg.solve(m, k)
    a[n:, n:] = -np.linalg.solve(m, c)
    b = np.zeros((2 * n, 1))
    b[n:, 0] = -1.0
    sysd = scipy.signal.cont2discrete((a, b, np.eye(2 * n), np.zeros((2 * n, 1))), DT, "zoh")
    _, y, _ = scipy.signal.dlsim(sysd[:4] + (DT,), a_t)
    return y


def _signals(frame: ShearFrame, seed: int = 0, seconds: float = 20.0):
    """Table motion (band-limited noise, 0.3-15 Hz) and the frame's absolute floor motion."""
    rng = np.random.default_rng(seed)
    n_s = int(seconds / DT)
    sos = scipy.signal.butter(4, [0.3, 15.0], "bandpass", fs=1 / DT, output="sos")
    a_t = scipy.signal.sosfilt(sos, rng.standard_normal(n_s)) * 3000.0  # mm/s^2
    v_t = np.cumsum(a_t) * DT
    d_t = np.cumsum(v_t) * DT
    y = _frame_response(frame, a_t)
    n = frame.n_floors
    x, xd = y[:, :n], y[:, n:]
    m, c, k = frame.matrices()
    a_rel = -(x @ np.linalg.solve(m, k).T + xd @ np.linalg.solve(m, c).T) - a_t[:, None]
    d = np.column_stack([d_t, d_t[:, None] + x])
    v = np.column_stack([v_t, v_t[:, None] + xd])
    a = a_t[:, None] + a_rel
    return d, v, a, a_t


@pytest.mark.slow
@pytest.mark.parametrize(
    "frame",
    [
        from_ratios((150.0, 150.0), (139.5e3 * 2, 139.5e3 * 2), 0.004, "stiff-two"),
        from_ratios((120.0, 90.0, 140.0, 100.0, 80.0), (9e5, 7e5, 6e5, 4e5, 2e5), 0.003, "five"),
    ],
)
def test_storey_stiffness_and_damping_are_identified(frame):
    d, v, a, _ = _signals(frame)
    fid = FrameIdentifier(frame.n_floors, DT, forget_s=1e6, every=2)
    masses = np.asarray(frame.masses_kg)
    sig = np.column_stack([d, v, a])
    for i in range(sig.shape[0]):
        fid.update(sig[i], masses, regress=i % 2 == 0)
    k_hat, c_hat = fid.theta[:, 0], fid.theta[:, 1]  # (kg mm/s^2) / mm = N/m; N s/m
    np.testing.assert_allclose(k_hat, frame.stiffness_N_m, rtol=0.01)
    np.testing.assert_allclose(c_hat, frame.damping_N_s_m, rtol=0.05)
    f_hat, z_hat = fid.modes(masses)
    np.testing.assert_allclose(f_hat, frame.modes_hz(), rtol=0.01)
    np.testing.assert_allclose(z_hat, frame.damping_ratios(), rtol=0.1)


@pytest.mark.slow
def test_identification_with_sensor_noise_gets_the_first_mode():
    frame = from_ratios((150.0, 150.0), (139.5e3, 139.5e3), 0.02, "two")
    d, v, a, _ = _signals(frame, seed=3)
    rng = np.random.default_rng(4)
    d = d + rng.normal(0, 0.02, d.shape)  # the default sensor model's noise
    v = v + rng.normal(0, 1.0, v.shape)
    a = a + rng.normal(0, 100.0, a.shape)
    fid = FrameIdentifier(2, DT, forget_s=1e6, every=4)
    sig = np.column_stack([d, v, a])
    masses = np.asarray(frame.masses_kg)
    for i in range(sig.shape[0]):
        fid.update(sig[i], masses, regress=i % 4 == 0)
    f_hat, _ = fid.modes(masses)
    assert f_hat[0] == pytest.approx(frame.modes_hz()[0], rel=0.02)


def test_a_frame_that_is_not_plausible_gives_no_modes():
    fid = FrameIdentifier(2, DT)
    assert fid.modes(np.array([100.0, 100.0])) is None  # nothing identified yet: k = 0
    fid.theta[:, 0] = [1e5, 1e5]
    assert fid.modes(np.array([100.0, -1.0])) is None  # a negative mass


@pytest.mark.slow
def test_predictor_reproduces_the_frame_response():
    frame = from_ratios((150.0, 150.0), (139.5e3, 139.5e3), 0.02, "two")
    _, _, a, a_t = _signals(frame, seconds=5.0)
    m, c, k = frame.matrices()
    pred = FramePredictor(2, DT)
    pred.set_model(np.linalg.solve(m, k), np.linalg.solve(m, c))
    out = np.array([pred.step(x) for x in a_t])
    err = out - a
    assert np.sqrt(np.mean(err**2)) < 1e-6 * np.sqrt(np.mean(a**2))
