"""Tests of the synthetic scene's motion models against analytic truth."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.errors import InputError, UserError
from stvision.synth.motion import (
    BaseMotion,
    ShearFrame,
    StructureMotion,
    load_motion_csv,
    synthetic_ground_motion,
)


def test_synthetic_record_peak_rest_and_determinism():
    a = synthetic_ground_motion(4.0, seed=3, peak_mm=25.0)
    b = synthetic_ground_motion(4.0, seed=3, peak_mm=25.0)
    c = synthetic_ground_motion(4.0, seed=4, peak_mm=25.0)
    t = np.linspace(0, 4, 4001)
    assert np.array_equal(a.position(t), b.position(t))
    assert not np.allclose(a.position(t), c.position(t))
    assert np.max(np.abs(a.disp_mm)) == pytest.approx(25.0, rel=1e-9)
    # at rest (position, velocity, acceleration) at both ends
    for tt in (0.0, 0.1, 3.9, 4.0):
        assert abs(a.position(tt)) < 1e-6
        assert abs(a.velocity(tt)) < 1e-3
        assert abs(a.acceleration(tt)) < 1.0
    # band-limited: little energy above 12 Hz in displacement
    d = a.position(np.arange(0, 4, 0.002))
    spec = np.abs(np.fft.rfft(d)) ** 2
    f = np.fft.rfftfreq(d.size, 0.002)
    assert spec[f > 12].sum() < 1e-3 * spec.sum()


def test_base_motion_derivatives_are_exact_derivatives():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2, 201)
    m = BaseMotion(t, np.cumsum(rng.standard_normal(t.size)))
    tt = np.linspace(0.05, 1.95, 50)
    h = 1e-6
    fd_v = (m.position(tt + h) - m.position(tt - h)) / (2 * h)
    fd_a = (m.velocity(tt + h) - m.velocity(tt - h)) / (2 * h)
    assert np.allclose(fd_v, m.velocity(tt), rtol=1e-5, atol=1e-3)
    assert np.allclose(fd_a, m.acceleration(tt), rtol=1e-5, atol=1e-1)
    assert np.allclose(m.position(t), m.disp_mm)  # interpolates its samples


@pytest.mark.slow
def test_shear_frame_first_mode_and_steady_state_matches_transfer_function():
    fr = ShearFrame.from_frequencies(3.0, zeta=0.2)
    assert fr.frequencies_hz[0] == pytest.approx(3.0, rel=1e-9)
    f_in = 2.0
    w = 2 * np.pi * f_in
    t = np.arange(0, 6.0, 0.001)
    ramp = np.clip(t / 0.5, 0, 1) ** 3
    base = BaseMotion(t, 10.0 * ramp * np.sin(w * t))
    sm = StructureMotion(base, fr, t_end_s=6.0)
    # analytic steady state: (K - w^2 M + i w C) X = (k_b + i w c_b) Xg
    kb = fr.K @ np.ones(2)
    cb = fr.C @ np.ones(2)
    H = np.linalg.solve(fr.K - w**2 * fr.M + 1j * w * fr.C, kb + 1j * w * cb)
    tt = np.linspace(4.0, 5.9, 400)
    for i, name in enumerate(("floor1", "floor2")):
        k = sm.kinematics(name, tt)
        expect = 10.0 * np.imag(H[i] * np.exp(1j * w * tt))
        assert np.max(np.abs(k.pos_mm[:, 0] - expect)) < 2e-3 * 10 * abs(H[i])
        # velocity/acceleration are the exact derivatives of the position
        assert np.allclose(
            k.vel_mm_s[:, 0],
            10.0 * np.imag(1j * w * H[i] * np.exp(1j * w * tt)),
            atol=2e-3 * 10 * w * abs(H[i]),
        )
        assert np.allclose(k.acc_mm_s2[:, 0], -(w**2) * expect, atol=3e-3 * 10 * w**2 * abs(H[i]))


def test_shear_frame_acceleration_is_state_derivative():
    base = synthetic_ground_motion(3.0, seed=1)
    sm = StructureMotion(base, ShearFrame.from_frequencies(3.0, zeta=0.03), t_end_s=3.0)
    tt = np.linspace(0.5, 2.5, 37)
    h = 1e-5
    for name in ("floor1", "floor2"):
        k = sm.kinematics(name, tt)
        kp, km = sm.kinematics(name, tt + h), sm.kinematics(name, tt - h)
        assert np.allclose((kp.pos_mm - km.pos_mm) / (2 * h), k.vel_mm_s, rtol=1e-5, atol=1e-2)
        assert np.allclose((kp.vel_mm_s - km.vel_mm_s) / (2 * h), k.acc_mm_s2, rtol=1e-5, atol=1.0)
    g = sm.kinematics("ground", tt)
    assert not np.any(g.pos_mm) and not np.any(g.acc_mm_s2)


def test_shear_frame_explicit_parameters():
    fr = ShearFrame((10.0, 10.0), (50.0, 50.0), (0.01, 0.01))
    w2 = np.sort(np.linalg.eigvals(np.linalg.solve(fr.M, fr.K)).real)
    # two equal storeys: w^2 = k/m (3 -+ sqrt5)/2, k in kg/s^2
    k = 50.0 * 1000
    assert w2 == pytest.approx([k / 10 * (3 - 5**0.5) / 2, k / 10 * (3 + 5**0.5) / 2])
    with pytest.raises(UserError):
        ShearFrame((10.0, -1.0), (50.0, 50.0))


def test_motion_csv_loader(tmp_path):
    p = tmp_path / "m.csv"
    t = np.arange(0, 1, 0.01)
    p.write_text("# a comment\ntime_s,disp_mm\n" + "".join(f"{a},{np.sin(a)}\n" for a in t))
    m = load_motion_csv(p)
    assert m.position(0.5) == pytest.approx(np.sin(0.5), abs=1e-9)
    assert m.velocity(0.5) == pytest.approx(np.cos(0.5), abs=1e-6)
    bad = {
        "nohdr.csv": "t,d\n0,1\n",
        "text.csv": "time_s,disp_mm\n0,1\n0.1,abc\n",
        "order.csv": "time_s,disp_mm\n" + "".join(f"{a},{a}\n" for a in [0, 1, 2, 2, 3, 4, 5]),
        "short.csv": "time_s,disp_mm\n0,0\n1,1\n",
        "empty.csv": "",
    }
    for name, text in bad.items():
        f = tmp_path / name
        f.write_text(text)
        with pytest.raises(InputError, match=name):
            load_motion_csv(f)
    with pytest.raises(InputError, match="not found"):
        load_motion_csv(tmp_path / "missing.csv")
