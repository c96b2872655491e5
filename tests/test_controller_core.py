"""Controllers, registry, filters, metrics, runner and the `stvision simulate` command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controller import api
from controller import simulate as sim
from controller.filters import butter50
from controller.loopshaping import loop_margins
from controller.metrics import nrmse_pct
from controller.motions import prepare, synthetic_record
from controller.mrac import MRAC, proj
from controller.pid import PID, PIDGains, pid_margins
from controller.results import (
    COMMAND_NAMES,
    OUTPUT_NAMES,
    TIMESERIES_LEADING,
    read_timeseries,
    write_timeseries,
)
from stvision.cli import main
from stvision.errors import UserError


@pytest.fixture(scope="module")
def motion():
    return prepare(synthetic_record(duration_s=6.0, seed=2), 1e-3, peak_disp_mm=40.0)


def test_registry_lists_builtins_and_rejects_unknown():
    names = api.available()
    assert {"mrac", "loopshaping", "pid"} <= set(names)
    for n in ("mrac", "loopshaping", "pid"):
        c = api.create(n)
        assert isinstance(c, api.Controller) and c.name == n
    with pytest.raises(UserError, match="registered: .*loopshaping.*mrac.*pid"):
        api.create("nope")


def test_nrmse_eq17():
    r = np.array([0.0, 2.0, -4.0, 1.0])
    m = np.array([0.0, 1.0, -4.0, 2.0])
    assert nrmse_pct(r, m) == pytest.approx(100 * math.sqrt(2 / 4) / 4)


def test_butterworth_50hz():
    b = butter50(1e-3)
    h = np.abs(b.freqz(np.array([0.0, 50.0, 200.0]), 1e-3))
    assert h[0] == pytest.approx(1.0) and h[1] == pytest.approx(2**-0.5, rel=1e-9)
    # step response of the DF-II implementation settles to 1
    y = [b.step(1.0) for _ in range(200)]
    assert y[-1] == pytest.approx(1.0, abs=1e-9)


def test_inner_loop_margins():
    m = loop_margins(dt_s=1e-3, delay_s=2e-3)
    assert m["gain_margin_db"] >= 6.0 and m["phase_margin_deg"] >= 40.0
    assert 3.0 < m["crossover_hz"] < 10.0 and m["bandwidth_hz"] > 5.0


def test_pid_tuning_rule():
    m = pid_margins()
    assert m["gain_margin_db"] >= 6.0 and m["phase_margin_deg"] >= 40.0
    g = PIDGains()
    bigger = pid_margins(PIDGains(g.kp_V_mm * 1.1, g.ki_V_mm_s * 1.1))
    assert bigger["gain_margin_db"] < 6.0 or bigger["phase_margin_deg"] < 40.0


def test_projection_keeps_weight_bounded():
    w, bound = 0.0, 1.0
    for _ in range(20000):
        w += 1e-3 * proj(w, 50.0, bound, 0.1)
    assert abs(w) <= bound + 1e-9
    assert proj(0.2, 3.0, bound) == 3.0  # interior: unchanged


def test_mrac_lyapunov_and_reference_model(motion):
    c = MRAC()
    c.reset(1e-3)
    assert np.all(np.linalg.eigvals(c.a_ref).real < 0)
    q = np.diag(c.design.q_lyap)
    res = c.a_ref.T @ c.P + c.P @ c.a_ref + q
    assert np.max(np.abs(res)) < 1e-9 * np.max(np.abs(c.P))
    assert np.all(np.linalg.eigvalsh(c.P) > 0)


def test_ideal_sensor_delay_and_noise():
    from controller.plant import PlantOutputs

    fb = sim.IdealSensorFeedback(
        sim.SensorModel(delay_s=3e-3, noise_d_mm=0, noise_v_mm_s=0, noise_a_mm_s2=0), has_frame=True
    )
    fb.reset(1e-3)
    out = []
    for k in range(10):
        fb.observe(k * 1e-3, PlantOutputs(float(k), 0, 0, 0, 0, 0, 0, 0, 0))
        out.append(fb.latest(k * 1e-3).states["table"].x_mm)
    assert out[:3] == [0.0, 0.0, 0.0] and out[3:] == [float(k) for k in range(7)]
    f = fb.latest(0.01)
    assert set(f.states) == {"table", "floor1", "floor2"}


def test_interaction_degrades_loopshaping(motion):
    bare = sim.run_case("loopshaping", motion, specimen="bare", sensor=sim.SensorModel.perfect())
    fr = sim.run_case(
        "loopshaping", motion, specimen="two-storey", sensor=sim.SensorModel.perfect()
    )
    assert fr.nrmse_pct["displacement"] > 1.1 * bare.nrmse_pct["displacement"]


@pytest.mark.slow
def test_mrac_better_than_loopshaping_on_bare_table(motion):
    m = sim.run_case("mrac", motion, specimen="bare")
    ls = sim.run_case("loopshaping", motion, specimen="bare")
    assert m.nrmse_pct["displacement"] < ls.nrmse_pct["displacement"]
    assert all(np.isfinite(v) for v in m.nrmse_pct.values())
    assert set(m.diagnostics) >= {"w_floor1", "w_floor2", "gain_hat"}


def test_diverging_loop_is_stopped(motion):
    wild = PID(PIDGains(kp_V_mm=2.0, ki_V_mm_s=0.0))
    with pytest.raises(sim.LoopDiverged, match="stopped"):
        sim.run_case(wild, motion, specimen="bare")


@pytest.mark.slow
def test_cli_simulate_writes_outputs(tmp_path, capsys):
    rc = main(["simulate", "--controller", "loopshaping", "--duration", "3", "-o", str(tmp_path)])
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["controller"] == "loopshaping" and m["specimen"] == "two-storey"
    assert set(m["nrmse_pct"]) == {"displacement", "velocity", "acceleration"}
    ts = read_timeseries(tmp_path / "timeseries.csv")
    names = [*TIMESERIES_LEADING, *OUTPUT_NAMES, *COMMAND_NAMES]
    assert list(ts)[: len(names)] == names and (tmp_path / "plot.png").exists()
    assert ts["time_s"][1] == pytest.approx(m["dt_s"])
    assert len({v.size for v in ts.values()}) == 1
    assert "loopshaping" in capsys.readouterr().out


def test_timeseries_round_trip(tmp_path):
    cols = {"time_s": np.arange(4) * 1e-3, "d_mm": np.array([0.0, 1.5, -2.25, 1e-7])}
    write_timeseries(tmp_path / "t.csv", cols)
    back = read_timeseries(tmp_path / "t.csv")
    assert list(back) == ["time_s", "d_mm"]
    np.testing.assert_allclose(back["d_mm"], cols["d_mm"], rtol=1e-6)


def test_cli_simulate_errors(tmp_path, capsys):
    # out-of-range numbers are usage errors of the parser (exit status 2, the option named)
    for opt, bad in (("--camera-fps", "0"), ("--latency-ms", "-1")):
        with pytest.raises(SystemExit) as exc:
            main(["simulate", "--feedback", "vision", opt, bad, "--duration", "1"])
        assert exc.value.code == 2 and f"argument {opt}" in capsys.readouterr().err
    assert main(["simulate", "--controller", "nope", "--duration", "1"]) == 2
    assert "registered" in capsys.readouterr().err
    bad = tmp_path / "bad.AT2"
    bad.write_text("a\nb\nc\nNPTS= 2, DT= .01\n 0.1 zz\n")
    assert main(["simulate", "--motion", str(bad)]) == 2
    assert "bad.AT2:5" in capsys.readouterr().err
    assert main(["simulate", "--peak-disp-mm", "500", "--duration", "1"]) == 2
    assert "stroke" in capsys.readouterr().err
