"""Closed-loop simulation runner: reference -> controller -> plant -> feedback provider.

The controller never sees the plant: it sees :class:`stvision.records.Feedback` records with
one :class:`stvision.records.State` per target (``table``, ``floor1``, ``floor2``), produced
by a *feedback provider* (:class:`~controller.closed_loop.FeedbackProvider`).
:class:`IdealSensorFeedback` samples the plant's true kinematics through a
:class:`SensorModel` (sample rate, delay, white noise); the vision provider of the ``loop``
package implements the same three methods and renders and tracks camera frames instead.

Usage from Python::

    from controller import simulate as sim
    res = sim.run_case("mrac", motion, specimen="two-storey", mass_factor=1.3)
    res.nrmse_pct   # {'displacement': ..., 'velocity': ..., 'acceleration': ...}
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller import api
from controller.api import Controller
from controller.closed_loop import ClosedLoop, FeedbackProvider, LoopDiverged
from controller.motions import Motion
from controller.plant import Plant, PlantOutputs, make_plant
from controller.results import OUTPUT_NAMES, SimResult
from stvision.records import Feedback, State

__all__ = [
    "OUTPUT_NAMES",
    "FeedbackProvider",
    "IdealSensorFeedback",
    "LoopDiverged",
    "SensorModel",
    "SimResult",
    "run",
    "run_case",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class SensorModel:
    """Sampling, latency and white noise between the plant and the controller.

    The defaults (:meth:`vision`) stand for an online vision estimate: position
    noise 0.02 mm, velocity 1 mm/s, acceleration 100 mm/s^2 (about 0.01 g) RMS, 2 ms of
    latency, resampled at 1 kHz. Use :meth:`perfect` for a noiseless, delay-free sensor.
    """

    rate_hz: float = 1000.0
    delay_s: float = 2e-3
    noise_d_mm: float = 0.02
    noise_v_mm_s: float = 1.0
    noise_a_mm_s2: float = 100.0
    seed: int = 0

    @classmethod
    def vision(cls, **kw: Any) -> SensorModel:
        return cls(**kw)

    @classmethod
    def perfect(cls) -> SensorModel:
        return cls(rate_hz=1e9, delay_s=0.0, noise_d_mm=0.0, noise_v_mm_s=0.0, noise_a_mm_s2=0.0)


_NAN6 = np.full(6, np.nan)
_NAN6.setflags(write=False)


class IdealSensorFeedback:
    """Feedback from ideal sensors (LVDT/accelerometers) with a :class:`SensorModel`.

    A sample taken at ``t`` becomes available at ``t + delay`` (fractional delays by linear
    interpolation between simulation steps); samples are taken at ``rate_hz`` and held.
    """

    def __init__(self, sensor: SensorModel | None = None, has_frame: bool = True) -> None:
        self.sensor = sensor or SensorModel()
        self.has_frame = has_frame
        self._buf: deque = deque()
        self._fb: Feedback | None = None
        self._seq = 0
        self._next_sample = 0.0
        self._rng = np.random.default_rng(self.sensor.seed)
        self._noise = np.zeros((0, 9))
        self._k = 0

    def reset(self, dt_s: float) -> None:
        s = self.sensor
        self._dt = dt_s
        self._nd = s.delay_s / dt_s
        self._buf = deque(maxlen=int(math.ceil(self._nd)) + 2)
        self._fb = None
        self._seq = 0
        self._next_sample = 0.0
        self._rng = np.random.default_rng(s.seed)
        self._k = 0
        self._noise = np.zeros((0, 9))
        self._sigma = np.array([s.noise_d_mm, s.noise_v_mm_s, s.noise_a_mm_s2] * 3)

    def observe(self, t_s: float, truth: PlantOutputs) -> None:
        self._buf.append(
            (
                truth.d_mm,
                truth.v_mm_s,
                truth.a_mm_s2,
                truth.d1_mm,
                truth.v1_mm_s,
                truth.a1_mm_s2,
                truth.d2_mm,
                truth.v2_mm_s,
                truth.a2_mm_s2,
            )
        )

    def _noise_row(self) -> np.ndarray:
        if self._k >= self._noise.shape[0]:
            self._noise = self._rng.standard_normal((4096, 9)) * self._sigma
            self._k = 0
        row = self._noise[self._k]
        self._k += 1
        return row

    def latest(self, t_s: float) -> Feedback:
        if self._fb is not None and t_s + 1e-12 < self._next_sample:
            return self._fb
        buf = self._buf
        nd = self._nd
        i0 = int(math.floor(nd))
        frac = nd - i0
        n = len(buf)
        t_meas = t_s - self.sensor.delay_s
        if n == 0:
            raise RuntimeError("latest() before observe()")
        if i0 >= n:  # nothing measured yet: the table is at rest
            vals = [0.0] * 9
        else:
            a = buf[n - 1 - i0]
            if frac > 0 and i0 + 1 < n:
                b = buf[n - 2 - i0]
                vals = [x + frac * (y - x) for x, y in zip(a, b, strict=True)]
            else:
                vals = list(a)
        nz = self._noise_row()
        v = [x + e for x, e in zip(vals, nz, strict=True)]
        k = self._seq
        states = {"table": State(k, t_meas, "table", v[0], 0.0, v[1], 0.0, v[2], 0.0, _NAN6, True)}
        if self.has_frame:
            states["floor1"] = State(k, t_meas, "floor1", v[3], 0.0, v[4], 0.0, v[5], 0.0, _NAN6)
            states["floor2"] = State(k, t_meas, "floor2", v[6], 0.0, v[7], 0.0, v[8], 0.0, _NAN6)
        self._fb = Feedback(k, k, t_meas, states)
        self._seq += 1
        self._next_sample = (
            self._next_sample if self._seq > 1 else t_s
        ) + 1.0 / self.sensor.rate_hz
        return self._fb


def run(
    controller: Controller,
    plant: Plant,
    motion: Motion,
    feedback: FeedbackProvider | None = None,
    specimen: str = "",
    stroke_mm: float = 75.0,
) -> SimResult:
    """Simulate the closed loop over the whole motion at the motion's sample period.

    Raises
    ------
    LoopDiverged
        If the table leaves ``stroke_mm`` or a signal becomes non-finite.
    """
    fbp = feedback or IdealSensorFeedback(has_frame=plant.has_frame)
    loop = ClosedLoop(controller, plant, motion, fbp, stroke_mm=stroke_mm)
    t0 = time.perf_counter()
    for _ in range(loop.n):
        loop.step()
    return loop.result(specimen, wall_s=time.perf_counter() - t0)


def run_case(
    controller: str | Controller,
    motion: Motion,
    specimen: str = "two-storey",
    mass_factor: float = 1.0,
    gain_factor: float = 1.0,
    sensor: SensorModel | None = None,
    feedback: FeedbackProvider | None = None,
) -> SimResult:
    """Build the plant and the feedback, run one controller on one motion.

    Parameters
    ----------
    controller : str or Controller
        A registered name (see :func:`controller.api.available`) or an instance.
    sensor : SensorModel
        Used by the default ideal-sensor feedback (ignored if ``feedback`` is given).
    """
    ctrl = api.create(controller) if isinstance(controller, str) else controller
    plant = make_plant(specimen, motion.dt_s, mass_factor=mass_factor, gain_factor=gain_factor)
    fbp = feedback or IdealSensorFeedback(sensor, has_frame=plant.has_frame)
    res = run(ctrl, plant, motion, fbp, specimen=specimen, stroke_mm=plant.hydraulic.stroke_mm)
    res.info.update({"mass_factor": mass_factor, "gain_factor": gain_factor})
    if hasattr(plant, "ideal_floor_weights"):
        w1, w2 = plant.ideal_floor_weights()
        res.info["ideal_floor_weights_V_per_mm_s2"] = [w1, w2]
    return res
