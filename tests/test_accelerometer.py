"""Simulated accelerometer and its CSV format."""

from __future__ import annotations

import numpy as np
import pytest

from stvision.errors import InputError
from stvision.synth.accelerometer import (
    G_MM_S2,
    read_accelerometer_csv,
    simulate_accelerometer,
    write_accelerometer_csv,
)


def test_noise_bias_rate():
    t = np.linspace(0, 20, 2001)
    ts, a = simulate_accelerometer(
        t, np.zeros_like(t), rate_hz=500.0, noise_density_mm_s2_rt_hz=2.0, bias_mm_s2=30.0, seed=1
    )
    np.testing.assert_allclose(np.diff(ts), 1 / 500.0)
    assert a.mean() == pytest.approx(30.0, abs=0.5)
    assert a.std() == pytest.approx(2.0 * np.sqrt(250.0), rel=0.03)
    _, b = simulate_accelerometer(t, np.zeros_like(t), rate_hz=500.0, seed=1)
    _, c = simulate_accelerometer(t, np.zeros_like(t), rate_hz=500.0, seed=1)
    np.testing.assert_array_equal(b, c)


def test_bias_drift_random_walk():
    t = np.linspace(0, 100, 1001)
    ends = []
    for seed in range(40):
        _, a = simulate_accelerometer(
            t,
            np.zeros_like(t),
            rate_hz=100.0,
            noise_density_mm_s2_rt_hz=0.0,
            bias_drift_mm_s2_rt_s=0.5,
            seed=seed,
        )
        ends.append(a[-1] - a[0])
    assert np.std(ends) == pytest.approx(0.5 * np.sqrt(100.0), rel=0.35)


def test_clock_offset_and_interpolation():
    t = np.arange(0, 5, 1 / 2000)
    w = 2 * np.pi * 4
    ts, a = simulate_accelerometer(
        t, np.sin(w * t), rate_hz=1000.0, noise_density_mm_s2_rt_hz=0.0, clock_offset_s=0.0123
    )
    assert ts[0] == pytest.approx(0.0123)
    np.testing.assert_allclose(a, np.sin(w * (ts - 0.0123)), atol=1e-8)
    with pytest.raises(ValueError):
        simulate_accelerometer(t[::-1], t)


def test_csv_roundtrip_mm_and_g(tmp_path):
    t1 = np.arange(5) / 100.0
    recs = {"floor1": (t1, np.arange(5) * 100.0), "table": (t1 + 0.001, -np.arange(5.0))}
    p = write_accelerometer_csv(tmp_path / "acc.csv", recs)
    assert p.read_text().splitlines()[0] == "time_s,target,ax_mm_s2"
    back = read_accelerometer_csv(p)
    for k, (t, a) in recs.items():
        np.testing.assert_allclose(back[k][0], t)
        np.testing.assert_allclose(back[k][1], a, rtol=1e-8)
    pg = write_accelerometer_csv(tmp_path / "acc_g.csv", recs, in_g=True)
    assert pg.read_text().splitlines()[0] == "time_s,target,ax_g"
    back = read_accelerometer_csv(pg)
    np.testing.assert_allclose(back["floor1"][1], recs["floor1"][1], rtol=1e-8)
    (tmp_path / "hand.csv").write_text("time_s,target,ax_g\n0.0,t,1\n0.001,t,0.5\n")
    np.testing.assert_allclose(
        read_accelerometer_csv(tmp_path / "hand.csv")["t"][1], [G_MM_S2, G_MM_S2 / 2]
    )


def test_csv_errors(tmp_path):
    with pytest.raises(InputError):
        read_accelerometer_csv(tmp_path / "missing.csv")
    (tmp_path / "a.csv").write_text("time_s,target,az\n0,t,1\n")
    with pytest.raises(InputError, match="ax_mm_s2"):
        read_accelerometer_csv(tmp_path / "a.csv")
    (tmp_path / "b.csv").write_text("time_s,target,ax_mm_s2\n0,t,abc\n")
    with pytest.raises(InputError, match="line 2"):
        read_accelerometer_csv(tmp_path / "b.csv")
