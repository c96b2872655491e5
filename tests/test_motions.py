"""Ground-motion readers and preprocessing."""

from __future__ import annotations

import numpy as np
import pytest

from controller.metrics import nrmse_pct
from controller.motions import (
    G_MM_S2,
    integrate,
    load_record,
    prepare,
    read_csv,
    read_peer,
    synthetic_record,
)
from stvision.errors import InputError

HEAD = "PEER NGA STRONG MOTION DATABASE RECORD\nEvent\nACCELERATION TIME SERIES IN UNITS OF G\n"


def _write(tmp_path, text, name="x.AT2"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "line4",
    [
        "NPTS=    6, DT=   .0100 SEC",
        "NPTS=    6, DT=   .0100 SEC,",
        "DT= 0.01 SEC, NPTS= 6",
        "6   0.0100   NPTS, DT",
        "6 0.01",
    ],
)
def test_peer_header_layouts(tmp_path, line4):
    p = _write(tmp_path, HEAD + line4 + "\n  .1E-01  .2E-01 -.3E-01\n .4 .5 .6\n")
    r = read_peer(p)
    assert r.dt_s == pytest.approx(0.01) and r.unit == "g"
    np.testing.assert_allclose(r.values, [0.01, 0.02, -0.03, 0.4, 0.5, 0.6])


def test_peer_bad_value_has_line_number(tmp_path):
    p = _write(tmp_path, HEAD + "NPTS= 4, DT= .01 SEC\n 0.1 0.2\n 0.3 x0.4\n")
    with pytest.raises(InputError, match=r"x\.AT2:6: not a number"):
        read_peer(p)


def test_peer_npts_mismatch_and_missing_header(tmp_path):
    with pytest.raises(InputError, match="NPTS=5"):
        read_peer(_write(tmp_path, HEAD + "NPTS= 5, DT= .01\n 1 2 3\n"))
    with pytest.raises(InputError, match="no 'NPTS="):
        read_peer(_write(tmp_path, "garbage\n1 2 3\n", "y.AT2"))
    with pytest.raises(InputError, match="not found"):
        load_record(tmp_path / "missing.AT2")


def test_csv_reader(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("time_s,acc_g\n0,0\n0.01,0.1\n0.02,-0.1\n0.03,0\n")
    r = read_csv(p)
    assert r.unit == "g" and r.dt_s == pytest.approx(0.01) and r.values.size == 4
    p.write_text("time_s,acc_g\n0,0\n0.01,abc\n")
    with pytest.raises(InputError, match=":3: bad row"):
        read_csv(p)
    p.write_text("t,a\n0,0\n")
    with pytest.raises(InputError, match="expected columns"):
        read_csv(p)


def test_integrate_exact_for_linear_acceleration():
    dt = 0.01
    t = np.arange(0, 2, dt)
    a = 3.0 + 2.0 * t
    v, d = integrate(a, dt)
    np.testing.assert_allclose(v, 3 * t + t**2, atol=1e-12)
    np.testing.assert_allclose(d, 1.5 * t**2 + t**3 / 3, atol=1e-12)


@pytest.mark.parametrize("stem", ["RSN1006_NORTHR_UCL090", "RSN4013_SANSIMEO_36258021"])
def test_integration_matches_peer_vt2_dt2(stem, shared_dir):
    motions = shared_dir / "motions"
    if not (motions / f"{stem}.AT2").exists():
        pytest.skip("shared motions not available")
    a = read_peer(motions / f"{stem}.AT2")
    vt = read_peer(motions / f"{stem}.VT2")
    dt = read_peer(motions / f"{stem}.DT2")
    assert vt.unit == "cm/s" and dt.unit == "cm"
    v, d = integrate(a.values * G_MM_S2 / 10.0, a.dt_s)  # cm/s^2 -> cm/s, cm
    assert nrmse_pct(vt.values, v) < 0.1
    assert nrmse_pct(dt.values, d) < 0.1


def test_prepare_consistent_scaled_and_at_rest():
    rec = synthetic_record(duration_s=8.0, seed=3)
    m = prepare(rec, 1e-3, peak_disp_mm=40.0)
    assert np.max(np.abs(m.d_mm)) == pytest.approx(40.0)
    assert m.d_mm[0] == 0 and m.v_mm_s[0] == 0 and abs(m.d_mm[-1]) < 1e-9
    v, d = integrate(m.a_mm_s2, m.dt_s)
    assert np.max(np.abs(d - m.d_mm)) < 1e-3 * 40  # d, v, a mutually consistent
    assert np.max(np.abs(v - m.v_mm_s)) < 1e-3 * np.max(np.abs(m.v_mm_s))
    m2 = prepare(rec, 1e-3, peak_disp_mm=40.0, time_scale=0.5)
    assert m2.duration_s == pytest.approx(0.5 * 8.0 + 1.0, abs=0.01)


def test_prepare_stroke_handling():
    rec = synthetic_record(duration_s=6.0, seed=1)
    with pytest.raises(InputError, match="beyond the table's stroke"):
        prepare(rec, 1e-3, peak_disp_mm=100.0, stroke_mm=75.0)
    big = synthetic_record(duration_s=6.0, seed=1, pga_g=5.0)
    m = prepare(big, 1e-3, stroke_mm=75.0)
    assert np.max(np.abs(m.d_mm)) == pytest.approx(0.9 * 75.0)


def test_synthetic_is_seeded():
    a = synthetic_record(duration_s=5.0, seed=7).values
    b = synthetic_record(duration_s=5.0, seed=7).values
    c = synthetic_record(duration_s=5.0, seed=8).values
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.max(np.abs(a)) == pytest.approx(0.3)
