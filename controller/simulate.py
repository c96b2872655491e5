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
from controller.divergence import DivergenceLimits
from controller.motions import Motion
from controller.plant import Plant, PlantOutputs, make_plant
from controller.results import OUTPUT_NAMES, SimResult
from controller.specimen import ShearFrame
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
    """Feedback from the table's and the floors' own sensors through a :class:`SensorModel`.

    A sample taken at ``t`` becomes available at ``t + delay`` (fractional delays by linear
    interpolation between simulation steps); samples are taken at ``rate_hz`` and held. The
    states are ``table`` and, with a frame, ``floor1`` ... ``floorN`` (exactly the plant's
    floors; ``has_frame=True`` with a plant output without floors gives ``floor1`` and
    ``floor2`` at rest). With :meth:`SensorModel.perfect` this is the *ideal* feedback.
    """

    def __init__(self, sensor: SensorModel | None = None, has_frame: bool = True) -> None:
        self.sensor = sensor or SensorModel()
        self.has_frame = has_frame
        self._buf: deque = deque()
        self._fb: Feedback | None = None
        self._seq = 0
        self._next_sample = 0.0
        self._rng = np.random.default_rng(self.sensor.seed)
        self._noise = np.zeros((0, 3))
        self._k = 0
        self._nf = 0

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
        self._nf = 0
        self._noise = np.zeros((0, 3))
        self._sigma = np.array([s.noise_d_mm, s.noise_v_mm_s, s.noise_a_mm_s2])
        self._noisy = bool(np.any(self._sigma > 0))

    def observe(self, t_s: float, truth: PlantOutputs) -> None:
        if self.has_frame and not self._nf:
            self._nf = truth.n_floors or 2  # outputs without floors: two floors at rest
        n = 3 + 3 * self._nf if self.has_frame else 3
        self._buf.append(truth.kinematics(self._nf)[:n])

    def _noise_row(self, n: int) -> list[float]:
        if self._k >= self._noise.shape[0] or self._noise.shape[1] != n:
            sig = np.tile(self._sigma, n // 3)
            self._noise = self._rng.standard_normal((4096, n)) * sig
            self._k = 0
        row = self._noise[self._k]
        self._k += 1
        return row.tolist()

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
        width = len(buf[-1])
        if i0 >= n:  # nothing measured yet: the table is at rest
            vals = [0.0] * width
        else:
            a = buf[n - 1 - i0]
            if frac > 0 and i0 + 1 < n:
                b = buf[n - 2 - i0]
                vals = [x + frac * (y - x) for x, y in zip(a, b, strict=True)]
            else:
                vals = list(a)
        if self._noisy:
            vals = [x + e for x, e in zip(vals, self._noise_row(width), strict=True)]
        v = [0.0 if x != x else x for x in vals]  # a plant without floors: floors at rest
        k = self._seq
        states = {"table": State(k, t_meas, "table", v[0], 0.0, v[1], 0.0, v[2], 0.0, _NAN6, True)}
        for i in range(1, width // 3):
            j = 3 * i
            name = f"floor{i}"
            states[name] = State(k, t_meas, name, v[j], 0.0, v[j + 1], 0.0, v[j + 2], 0.0, _NAN6)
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
    divergence: DivergenceLimits | None = None,
) -> SimResult:
    """Simulate the closed loop over the whole motion at the motion's sample period.

    Raises
    ------
    LoopDiverged
        If the table leaves ``stroke_mm``, a signal becomes non-finite, or the divergence
        watchdog (``divergence``, default :class:`~controller.divergence.DivergenceLimits`)
        sees a growing oscillation or a saturated valve.
    """
    fbp = feedback or IdealSensorFeedback(has_frame=plant.has_frame)
    loop = ClosedLoop(controller, plant, motion, fbp, stroke_mm=stroke_mm, divergence=divergence)
    t0 = time.perf_counter()
    for _ in range(loop.n):
        loop.step()
    return loop.result(specimen, wall_s=time.perf_counter() - t0)


def run_case(
    controller: str | Controller,
    motion: Motion,
    specimen: str | ShearFrame | None = "two-storey",
    mass_factor: float = 1.0,
    gain_factor: float = 1.0,
    sensor: SensorModel | None = None,
    feedback: FeedbackProvider | None = None,
    *,
    stiffness_factor: float = 1.0,
    damping_factor: float = 1.0,
    divergence: DivergenceLimits | None = None,
    options: dict[str, Any] | None = None,
) -> SimResult:
    """Build the plant and the feedback, run one controller on one motion.

    Parameters
    ----------
    controller : str or Controller
        A registered name (see :func:`controller.api.available`) or an instance.
    specimen : str, ShearFrame or None
        ``'bare'``, ``'two-storey'``, a specimen file or a frame
        (:func:`controller.plant.resolve_specimen`).
    mass_factor, gain_factor, stiffness_factor, damping_factor : float
        Mismatch of the plant (unknown to the controller).
    sensor : SensorModel
        Used by the default sensor feedback (ignored if ``feedback`` is given; default
        :class:`SensorModel`, the noisy 2 ms model; :meth:`SensorModel.perfect` is ideal).
    options : dict, optional
        Keyword options of the controller factory (with a registered name only).
    """
    ctrl = api.create(controller, **(options or {})) if isinstance(controller, str) else controller
    plant = make_plant(
        specimen,
        motion.dt_s,
        mass_factor=mass_factor,
        gain_factor=gain_factor,
        stiffness_factor=stiffness_factor,
        damping_factor=damping_factor,
    )
    fbp = feedback or IdealSensorFeedback(sensor, has_frame=plant.has_frame)
    label = _label(specimen, plant)
    res = run(
        ctrl,
        plant,
        motion,
        fbp,
        specimen=label,
        stroke_mm=plant.hydraulic.stroke_mm,
        divergence=divergence,
    )
    res.info.update(
        {
            "mass_factor": mass_factor,
            "gain_factor": gain_factor,
            "stiffness_factor": stiffness_factor,
            "damping_factor": damping_factor,
        }
    )
    if plant.frame is not None:
        res.info["ideal_floor_weights_V_per_mm_s2"] = list(plant.ideal_floor_weights())
        res.info["specimen_modes_hz"] = plant.frame.modes_hz().tolist()
        res.info["specimen_damping_ratios"] = plant.frame.damping_ratios().tolist()
    return res


def _label(specimen: Any, plant: Any) -> str:
    if isinstance(specimen, str) and specimen in ("bare", "two-storey"):
        return specimen
    return plant.frame.name if plant.frame is not None else "bare"
