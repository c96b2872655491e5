"""The divergence watchdog: growing oscillations and a saturated valve stop the run, long
before the stroke, offline and in the real-time loop; well-behaved runs are never stopped."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller import simulate as sim
from controller.divergence import DivergenceLimits, DivergenceWatchdog
from controller.motions import prepare, synthetic_record
from controller.pid import PID, PIDGains

DT = 1e-3


def _feed(wd: DivergenceWatchdog, e_a: np.ndarray, sat: np.ndarray) -> tuple[int, str]:
    for k in range(e_a.size):
        why = wd.update(k * DT, 0.0, float(e_a[k]), bool(sat[k]))
        if why:
            return k, why
    return -1, ""


def test_saturation_share_of_a_window_stops_the_run():
    lim = DivergenceLimits(window_s=0.25, saturation_share=0.2)
    n = 250
    for share, fires in ((0.3, True), (0.1, False)):
        sat = np.zeros(4 * n, bool)
        for w in range(4):
            sat[w * n : w * n + int(share * n)] = True
        k, why = _feed(DivergenceWatchdog(lim, DT, 10.0, 1000.0), np.zeros(4 * n), sat)
        assert (k == n - 1) == fires and (("saturated 30 %" in why) == fires)


def test_growing_oscillation_is_caught_and_a_steady_error_is_not():
    lim = DivergenceLimits()
    t = np.arange(0, 6.0, DT)
    # an oscillation growing 1.5x per 0.25 s window from 5 % of the record's peak (1000 mm/s^2)
    grow = 50.0 * 1.5 ** (t / 0.25) * np.sin(2 * np.pi * 7.0 * t)
    k, why = _feed(DivergenceWatchdog(lim, DT, 10.0, 1000.0), grow, np.zeros(t.size, bool))
    assert "growing oscillation" in why
    env_at_stop = np.max(np.abs(grow[max(0, k - 249) : k + 1]))
    assert 2000.0 < env_at_stop < 4000.0  # above the floor, before the runaway limit
    # a large but steady error (1.5x the peak) is a bad controller, not a diverging loop
    steady = 1500.0 * np.sin(2 * np.pi * 7.0 * t)
    assert _feed(DivergenceWatchdog(lim, DT, 10.0, 1000.0), steady, np.zeros(t.size, bool))[0] < 0
    # an error far beyond anything tracking is stopped at once
    k3, why3 = _feed(
        DivergenceWatchdog(lim, DT, 10.0, 1000.0), 4500.0 * np.ones(t.size), np.zeros(t.size, bool)
    )
    assert k3 == 249 and "4.5x the record's peak" in why3


@pytest.fixture(scope="module")
def motion():
    return prepare(synthetic_record(duration_s=8.0, seed=2), DT, peak_disp_mm=20.0)


def test_unstable_loop_is_stopped_long_before_the_stroke(motion):
    """PID at 2.9x its gain: the loop's 12 Hz mode grows until the valve saturates and then
    rings as a limit cycle inside the stroke (the stroke check alone never fires); the
    watchdog stops it early, with the table within a few millimetres."""
    wild = PIDGains(kp_V_mm=0.13 * 2.9, ki_V_mm_s=0.13 * 2 * math.pi)
    free = sim.run_case(
        PID(wild),
        motion,
        "bare",
        sensor=sim.SensorModel.perfect(),
        divergence=DivergenceLimits(enabled=False),
    )
    assert np.max(np.abs(free.out["d_mm"])) < 75.0  # never left the stroke ...
    assert free.nrmse_pct["acceleration"] > 100.0  # ... but it is not tracking at all
    assert np.mean(np.abs(free.u_V) >= 10.0) > 0.2  # and the valve is saturated
    with pytest.raises(sim.LoopDiverged) as exc:
        sim.run_case(PID(wild), motion, "bare", sensor=sim.SensorModel.perfect())
    why = exc.value.reason
    assert "oscillation" in why or "saturated" in why or "record's peak" in why
    assert "diverged" in str(exc.value)
    t_stop = float(why.split(" in ")[-1].split("-")[1].split(" ")[0])
    k = int(round(t_stop / DT))
    assert t_stop < 0.5 * motion.duration_s
    assert np.max(np.abs(free.out["d_mm"][:k] - motion.d_mm[:k])) < 0.2 * 75.0


@pytest.mark.slow
def test_well_behaved_runs_stay_far_from_the_limits(motion):
    """Even the weakest baseline on a record rich in 5-15 Hz stays below the floor of the
    growth test; the MRAC far below it."""
    lim = DivergenceLimits()
    for name in ("pid", "loopshaping", "loopshaping-ff", "mrac", "mrac-fixed"):
        res = sim.run_case(name, motion, "two-storey", 1.5, 0.9, sim.SensorModel())
        assert res.info["watchdog_max_envelope"] < 0.85 * lim.envelope_floor, name
        assert res.info["watchdog_max_saturation_share"] == 0.0
        if name.startswith("mrac"):
            assert res.info["watchdog_max_envelope"] < 0.25 * lim.envelope_floor
