"""Plant models against independent truth (scipy.signal.lsim of eqs. 15/16)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from controller.plant import (
    EQ15_DEN,
    EQ15_NUM,
    EQ16_DEN,
    EQ16_NUM,
    ServoHydraulicTable,
    TransferFunctionTable,
    bode_overlay,
    make_plant,
)
from controller.specimen import two_storey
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
    f = two_storey().modes_hz()
    assert 2.0 <= f[0] <= 6.0
    assert f[1] > f[0]


def test_frame_base_shear_obeys_eq1():
    # m_t a_t + m_1 a_1 + m_2 a_2 = F - c_t v_t (eq. 1 with table friction)
    dt = 1e-3
    p = ServoHydraulicTable(dt, two_storey(), mass_factor=1.3)
    u = np.sin(2 * np.pi * 3 * np.arange(2000) * dt)
    worst = 0.0
    for uk in u:
        p.step(float(uk))
        o = p.outputs()
        fr, hp = p.frame, p.hydraulic
        m1, m2 = fr.masses_kg
        lhs = (hp.m_t_kg * o.a_mm_s2 + m1 * o.a1_mm_s2 + m2 * o.a2_mm_s2) * 1e-3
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


# --- n-storey frames and specimen files -------------------------------------------------

SPEC = """name: my-frame
floors:
  - {mass_kg: 150, stiffness_N_m: 139.5E+3, damping_N_s_m: 296}
  - {mass_kg: 150, stiffness_N_m: 139.5e3, damping_ratio: 0.02}
  - {mass_kg: 1.2e2, stiffness_N_m: 1e5, damping_ratio: 0.02}
"""


def _write(tmp_path, text, name="frame.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_specimen_file_reads_yaml12_numbers(tmp_path):
    from controller.specimen import load_specimen

    fr = load_specimen(_write(tmp_path, SPEC))
    assert fr.name == "my-frame" and fr.n_floors == 3
    assert fr.masses_kg == (150.0, 150.0, 120.0)
    assert fr.stiffness_N_m == (139500.0, 139500.0, 100000.0)
    assert fr.damping_N_s_m[0] == 296.0
    # a ratio is stiffness-proportional damping with that ratio in the first mode:
    # c_i = 2 zeta k_i / w_1, w_1 from the undamped fixed-base eigenproblem (computed here)
    m = np.diag(fr.masses_kg)
    k = np.array([[279000.0, -139500.0, 0], [-139500.0, 239500.0, -1e5], [0, -1e5, 1e5]])
    w1 = np.sqrt(scipy.linalg.eigh(k, m, eigvals_only=True)[0])
    assert fr.damping_N_s_m[1] == pytest.approx(2 * 0.02 * 139.5e3 / w1, rel=1e-12)
    assert fr.damping_N_s_m[2] == pytest.approx(2 * 0.02 * 1e5 / w1, rel=1e-12)


def test_equal_damping_ratios_give_that_ratio_in_the_first_mode(tmp_path):
    from controller.specimen import load_specimen

    text = "floors:\n" + "".join(
        f"  - {{mass_kg: {m}, stiffness_N_m: {k}, damping_ratio: 0.015}}\n"
        for m, k in ((200, 4e5), (150, 3e5), (100, 2e5))
    )
    fr = load_specimen(_write(tmp_path, text))
    assert fr.name == "frame"  # the file's stem when the file has no name
    m, c, k = fr.matrices()
    n = fr.n_floors
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(m, k), -np.linalg.solve(m, c)]])
    lam = np.linalg.eigvals(a)
    lam = lam[lam.imag > 0]
    first = lam[np.argmin(np.abs(lam))]
    assert -first.real / abs(first) == pytest.approx(0.015, rel=1e-9)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("floors:\n  - {stiffness_N_m: 1e5, damping_ratio: 0.02}\n", "floors[0].mass_kg"),
        (
            "floors:\n  - {mass_kg: 100, stiffness_N_m: -1e5, damping_ratio: 0.02}\n",
            "floors[0].stiffness_N_m",
        ),
        (
            "floors:\n  - {mass_kg: 100, stiffness_N_m: 1e5, damping_ratio: 0.02, "
            "damping_N_s_m: 3}\n",
            "exactly one of damping_N_s_m and damping_ratio",
        ),
        (
            "floors:\n  - {mass_kg: 100, stiffness_N_m: abc, damping_ratio: 0.02}\n",
            "floors[0].stiffness_N_m: expected a number",
        ),
        (
            "floors:\n  - {mass_kg: 100, stiffness_N_m: 1e5, damping_ratio: 1.5}\n",
            "floors[0].damping_ratio",
        ),
        (
            "floors:\n  - {mass_kg: 100, stiffness_N_m: 1e5, damping: 0.02}\n",
            "unknown key(s) damping",
        ),
        ("floors: []\n", "floors: expected a non-empty list"),
        ("name: x\nfloor: []\n", "unknown key(s) floor"),
        ("floors: [\n", "not valid YAML"),
        (
            "floors:\n  - {mass_kg: 1e300, stiffness_N_m: 1e5, damping_ratio: 0.02}\n",
            "floors[0].mass_kg must be a finite number in (0, 1000000]",
        ),
        (
            "floors:\n  - {mass_kg: 100, stiffness_N_m: .inf, damping_ratio: 0.02}\n",
            "floors[0].stiffness_N_m must be a finite number",
        ),
        (
            "floors:\n" + "  - {mass_kg: 1, stiffness_N_m: 1e5, damping_ratio: 0.02}\n" * 51,
            "floors: at most 50 floors, got 51",
        ),
    ],
)
def test_bad_specimen_files_name_the_field(tmp_path, text, field):
    from controller.specimen import SpecimenError, load_specimen

    p = _write(tmp_path, text)
    with pytest.raises(SpecimenError) as exc:
        load_specimen(p)
    assert field in str(exc.value) and str(p) in str(exc.value)
    assert isinstance(exc.value, UserError)


def test_uniform_frame_modes_match_the_closed_form():
    from controller.specimen import ShearFrame

    n, m, k = 5, 80.0, 3e5
    fr = ShearFrame((m,) * n, (k,) * n, (0.0,) * n)
    # uniform shear building: w_j = 2 sqrt(k/m) sin((2j - 1) pi / (2 (2n + 1)))
    j = np.arange(1, n + 1)
    w = 2 * np.sqrt(k / m) * np.sin((2 * j - 1) * np.pi / (2 * (2 * n + 1)))
    np.testing.assert_allclose(fr.modes_hz(), w / (2 * np.pi), rtol=1e-10)


def test_floors_follow_the_fixed_base_frame_driven_by_the_table():
    """The plant's floors against scipy.signal.lsim of M x'' + C x' + K x = base forces,
    driven by the plant's own table displacement and velocity."""
    from controller.specimen import from_ratios

    fr = from_ratios((120.0, 100.0, 80.0), (4e5, 3e5, 2e5), 0.03)
    dt = 1e-3
    p = ServoHydraulicTable(dt, fr)
    u = 0.2 * np.sin(2 * np.pi * 2.3 * np.arange(3000) * dt)
    u += 0.05 * np.random.default_rng(3).standard_normal(u.size)
    rows = []
    for uk in u:
        o = p.outputs()
        rows.append((o.d_mm, o.v_mm_s, *o.floors))
        p.step(float(uk))
    y = np.array(rows)
    m, c, k = fr.matrices()
    n = fr.n_floors
    # x'' = M^-1 (-C x' - K x + e1 (k1 d_t + c1 v_t)) with absolute floor coordinates
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(m, k), -np.linalg.solve(m, c)]])
    b = np.zeros((2 * n, 2))
    b[n, 0] = fr.stiffness_N_m[0] / fr.masses_kg[0]
    b[n, 1] = fr.damping_N_s_m[0] / fr.masses_kg[0]
    cc = np.vstack([np.eye(2 * n)[:n], a[n:]])
    dd = np.vstack([np.zeros((n, 2)), b[n:]])
    t = np.arange(u.size) * dt
    _, yo, _ = scipy.signal.lsim((a, b, cc, dd), y[:, :2], t)
    d_fl = y[:, 2::3][:, :n]
    a_fl = y[:, 4::3][:, :n]
    assert np.max(np.abs(d_fl - yo[:, :n])) < 2e-3 * np.max(np.abs(d_fl))
    assert np.max(np.abs(a_fl - yo[:, n:])) < 2e-2 * np.max(np.abs(a_fl))


def test_mismatch_factors_change_only_the_plant():
    from controller.specimen import two_storey

    base = two_storey()
    p = make_plant("two-storey", 1e-3, stiffness_factor=2.0, damping_factor=3.0, mass_factor=0.5)
    np.testing.assert_allclose(p.frame.modes_hz(), base.modes_hz() * 2.0, rtol=1e-12)
    assert p.frame.damping_N_s_m == (888.0, 888.0)
    assert base.stiffness_N_m == (139.5e3, 139.5e3)  # the nominal specimen is untouched
    with pytest.raises(UserError, match="--stiffness-factor"):
        make_plant("two-storey", 1e-3, stiffness_factor=0.0)
