"""The adaptive part of the MRAC against independent truth (the plant's true specimen terms)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller import simulate as sim
from controller.motions import prepare, synthetic_record
from controller.mrac import MRAC, MRACDesign, SpecimenModel
from controller.plant import FrameParams, ServoHydraulicTable


@pytest.fixture(scope="module")
def motion():
    return prepare(synthetic_record(duration_s=16.0, seed=3), 1e-3, peak_disp_mm=40.0)


def test_specimen_model_matches_plant_force_balance():
    # the voltage that balances a steady force, from the controller's nominal model, equals
    # the plant's own ideal weight per kg (computed from the plant's hydraulic constants)
    plant = ServoHydraulicTable(1e-3, FrameParams())
    w1, _ = plant.ideal_floor_weights()
    assert SpecimenModel().v_per_n * 1e-3 * plant.frame.m1_kg == pytest.approx(w1, rel=1e-6)
    # and L(0) = 1, with the 8 Hz pole of L (eq. 15's zero) visible as a drop above it
    lr = SpecimenModel().force_inverse_response(np.array([0.01, 20.0]))
    assert abs(lr[0] - 1) < 1e-3 and abs(lr[1]) < 0.5


@pytest.mark.slow
@pytest.mark.parametrize(("mass_factor", "gain_factor"), [(1.4, 0.92), (0.6, 1.08)])
def test_weights_converge_to_ideal(motion, mass_factor, gain_factor):
    res = sim.run_case(
        "mrac", motion, "two-storey", mass_factor, gain_factor, sim.SensorModel.perfect()
    )
    ideal = res.info["ideal_floor_weights_V_per_mm_s2"]
    w = [res.diagnostics["w_floor1"][-1], res.diagnostics["w_floor2"][-1]]
    for wi, ii in zip(w, ideal, strict=True):
        assert wi == pytest.approx(ii, rel=0.05)
    assert res.diagnostics["gain_hat"][-1] == pytest.approx(gain_factor, rel=0.01)
    # the weights started at zero: they did move (a test that could not fail otherwise)
    assert res.diagnostics["w_floor1"][0] == 0.0


@pytest.mark.slow
def test_weights_converge_with_vision_noise_and_delay(motion):
    res = sim.run_case("mrac", motion, "two-storey", 1.3, 0.95, sim.SensorModel())
    ideal = res.info["ideal_floor_weights_V_per_mm_s2"]
    dg = res.diagnostics
    w = np.array([dg["w_floor1"][-1], dg["w_floor2"][-1]])
    # white acceleration noise in the regressors (errors in variables) biases the split
    # between the two strongly correlated floors; the base shear they predict (the sum) holds
    assert np.all(np.abs(w / np.array(ideal) - 1) < 0.35)
    assert w.sum() == pytest.approx(sum(ideal), rel=0.1)
    assert dg["gain_hat"][-1] == pytest.approx(0.95, rel=0.02)
    assert all(math.isfinite(v) for v in res.nrmse_pct.values())


@pytest.mark.slow
def test_adaptation_on_beats_off_with_mass_mismatch(motion):
    on = sim.run_case("mrac", motion, "two-storey", 1.5, 0.9, sim.SensorModel())
    off = sim.run_case(
        MRAC(MRACDesign(adapt=False)), motion, "two-storey", 1.5, 0.9, sim.SensorModel()
    )
    n_on, n_off = on.nrmse_pct, off.nrmse_pct
    assert n_on["displacement"] < 0.6 * n_off["displacement"]
    assert n_on["velocity"] < 0.6 * n_off["velocity"]
    assert n_on["acceleration"] < n_off["acceleration"]
    assert np.all(off.diagnostics["w_floor1"] == 0.0)


@pytest.mark.slow
def test_projection_keeps_estimates_in_their_sets(motion):
    # absurdly fast adaptation with the gradient law: the projection must hold the bounds
    des = MRACDesign(law="gradient", gamma=(1e4, 1e4, 1e4), gain_bounds=(0.8, 1.25))
    res = sim.run_case(MRAC(des), motion, "two-storey", 1.0, 1.0, sim.SensorModel())
    g = res.diagnostics["gain_hat"]
    assert np.all((g >= 0.8 - 1e-9) & (g <= 1.25 + 1e-9))
    m = res.diagnostics["m1_hat_kg"]
    assert np.all((m >= -1e-9) & (m <= des.mass_bound_kg + 1e-9))
