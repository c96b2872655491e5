"""Plant models against independent truth (scipy.signal.lsim of eqs. 15/16)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from controller.plant import (
    EQ15_DEN,
    EQ15_NUM,
    EQ16_DEN,
    EQ16_NUM,
    FrameParams,
    ServoHydraulicTable,
    TransferFunctionTable,
    bode_overlay,
    make_plant,
)
from stvision.errors import UserError


def _simulate(plant, u):
    plant.reset()
    y = np.empty((u.size, 3))
    for k, uk in enumerate(u):
        o = plant.outputs()
        y[k] = (o.d_mm, o.v_mm_s, o.a_mm_s2)
        plant.step(float(uk))
    return y


@pytest.mark.parametrize("cls", [TransferFunctionTable, ServoHydraulicTable])
def test_bare_table_equals_lsim_of_eq15_and_eq16(cls):
    dt = 1e-3
    t = np.arange(0, 1.5, dt)
    u = np.random.default_rng(1).standard_normal(t.size) * 0.02
    y = _simulate(cls(dt), u)
    _, yd, _ = scipy.signal.lsim((EQ15_NUM, EQ15_DEN), u, t, interp=False)
    _, ya, _ = scipy.signal.lsim((EQ16_NUM, EQ16_DEN), u, t, interp=False)
    assert np.max(np.abs(y[:, 0] - yd)) <= 1e-9 * np.max(np.abs(yd))
    assert np.max(np.abs(y[:, 2] - ya)) <= 1e-9 * np.max(np.abs(ya))
    # velocity is the derivative of displacement: compare to lsim of s*G15
    _, yv, _ = scipy.signal.lsim((EQ15_NUM, EQ15_DEN[:-1]), u, t, interp=False)
    assert np.max(np.abs(y[:, 1] - yv)) <= 1e-9 * np.max(np.abs(yv))


def test_bode_overlay_within_1db_10deg(tmp_path):
    d = bode_overlay(str(tmp_path / "bode.png"))
    assert d["max_mag_diff_db"] < 1.0 and d["max_phase_diff_deg"] < 10.0
    assert (tmp_path / "bode.png").stat().st_size > 1000


def test_frame_defaults_first_mode_2_to_6_hz():
    f = FrameParams().modes_hz()
    assert 2.0 <= f[0] <= 6.0
    assert f[1] > f[0]


def test_frame_base_shear_obeys_eq1():
    # m_t a_t + m_1 a_1 + m_2 a_2 = F - c_t v_t (eq. 1 with table friction)
    dt = 1e-3
    p = ServoHydraulicTable(dt, FrameParams(), mass_factor=1.3)
    u = np.sin(2 * np.pi * 3 * np.arange(2000) * dt)
    worst = 0.0
    for uk in u:
        p.step(float(uk))
        o = p.outputs()
        fr, hp = p.frame, p.hydraulic
        lhs = (hp.m_t_kg * o.a_mm_s2 + fr.m1_kg * o.a1_mm_s2 + fr.m2_kg * o.a2_mm_s2) * 1e-3
        rhs = o.force_N - hp.c_t_N_s_m * o.v_mm_s * 1e-3
        worst = max(worst, abs(lhs - rhs) / max(abs(rhs), 1.0))
    assert worst < 1e-9


def test_gain_factor_scales_dc_velocity():
    dt = 1e-3
    for g in (0.9, 1.1):
        p = ServoHydraulicTable(dt, gain_factor=g)
        for _ in range(3000):
            p.step(0.01)
        assert p.outputs().v_mm_s == pytest.approx(0.01 * 66.0535 * g, rel=1e-3)


def test_make_plant_rejects_unknown_specimen():
    with pytest.raises(UserError, match="unknown specimen"):
        make_plant("three-storey", 1e-3)
