"""Closed-loop simulation runner: reference -> controller -> plant -> feedback provider.

The controller never sees the plant: it sees :class:`stvision.records.Feedback` records with
one :class:`stvision.records.State` per target (``table``, ``floor1``, ``floor2``), produced
by a *feedback provider*. :class:`IdealSensorFeedback` samples the plant's true kinematics
through a :class:`SensorModel` (sample rate, delay, white noise); a vision provider
(issue 8) implements the same two methods and renders/tracks frames instead.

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
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from controller import api
from controller.api import Controller, Reference
from controller.metrics import nrmse_pct, peak
from controller.motions import Motion
from controller.plant import Plant, PlantOutputs, make_plant
from stvision.errors import UserError
from stvision.records import Feedback, State

__all__ = [
    "FeedbackProvider",
    "IdealSensorFeedback",
    "LoopDiverged",
    "SensorModel",
    "SimResult",
    "run",
    "run_case",
]

log = logging.getLogger(__name__)

TARGETS = ("table", "floor1", "floor2")


#: Plant outputs logged by the runners, in column order (table, floor 1, floor 2).
OUTPUT_NAMES = (
    "d_mm",
    "v_mm_s",
    "a_mm_s2",
    "d1_mm",
    "v1_mm_s",
    "a1_mm_s2",
    "d2_mm",
    "v2_mm_s",
    "a2_mm_s2",
)


class LoopDiverged(UserError):
    """The closed loop left the stroke or produced non-finite values; the run was stopped."""


@dataclass(frozen=True, slots=True)
class SensorModel:
    """Sampling, latency and white noise between the plant and the controller.

    The defaults (:meth:`vision`) stand for an online vision estimate (issue 5): position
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


class FeedbackProvider(Protocol):
    """Turns the plant's true motion into the feedback a controller receives."""

    def reset(self, dt_s: float) -> None:
        """Start a run with simulation period ``dt_s``."""

    def observe(self, t_s: float, truth: PlantOutputs) -> None:
        """The plant's true outputs at time ``t_s`` (called once per simulation step)."""

    def latest(self, t_s: float) -> Feedback:
        """The newest feedback available to the controller at ``t_s``."""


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


@dataclass
class SimResult:
    """Outcome of a closed-loop run. Arrays are sampled at the control period."""

    controller: str
    specimen: str
    motion: str
    dt_s: float
    t_s: np.ndarray
    ref: dict[str, np.ndarray]
    out: dict[str, np.ndarray]
    u_V: np.ndarray
    d_cmd_mm: np.ndarray
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    wall_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def nrmse_pct(self) -> dict[str, float]:
        """NRMSE of eq. (17) in percent, reference vs achieved (true plant outputs)."""
        return {
            "displacement": nrmse_pct(self.ref["d_mm"], self.out["d_mm"]),
            "velocity": nrmse_pct(self.ref["v_mm_s"], self.out["v_mm_s"]),
            "acceleration": nrmse_pct(self.ref["a_mm_s2"], self.out["a_mm_s2"]),
        }

    @property
    def peaks(self) -> dict[str, float]:
        p = {f"ref_{k}": peak(v) for k, v in self.ref.items()}
        p.update({k: peak(v) for k, v in self.out.items() if np.all(np.isfinite(v))})
        p["u_V"] = peak(self.u_V)
        return p

    def metrics(self) -> dict[str, Any]:
        """The ``metrics.json`` document (see CONTRACTS.md)."""
        return {
            "controller": self.controller,
            "specimen": self.specimen,
            "motion": self.motion,
            "nrmse_pct": self.nrmse_pct,
            "peak": self.peaks,
            "dt_s": self.dt_s,
            "wall_s": self.wall_s,
            **self.info,
        }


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
    dt = motion.dt_s
    if abs(plant.dt_s - dt) > 1e-12:
        raise ValueError(f"plant period {plant.dt_s} != motion period {dt}")
    fbp = feedback or IdealSensorFeedback(has_frame=plant.has_frame)
    n = motion.d_mm.size
    plant.reset()
    fbp.reset(dt)
    controller.reset(dt)
    prep = getattr(controller, "prepare", None)
    if prep is not None:
        prep(motion.d_mm)  # preview of the drive record (known before a test)
    rd, rv, ra = motion.d_mm, motion.v_mm_s, motion.a_mm_s2
    out = np.full((n, 9), np.nan)
    u_log = np.zeros(n)
    c_log = np.zeros(n)
    diag_keys = list(controller.diagnostics().keys())
    diag = np.full((n, len(diag_keys)), np.nan)
    t0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        y = plant.outputs()
        out[k] = y.kinematics()
        if not (abs(y.d_mm) <= stroke_mm):  # also catches NaN
            raise LoopDiverged(
                f"{controller.name}: table displacement {y.d_mm:.1f} mm beyond the stroke "
                f"(+-{stroke_mm:g} mm) at t = {t:.3f} s; the loop was stopped"
            )
        fbp.observe(t, y)
        fb = fbp.latest(t)
        cmd = controller.step(t, Reference(t, rd[k], rv[k], ra[k]), fb)
        u = cmd.u_V
        if not math.isfinite(u) or not math.isfinite(cmd.d_cmd_mm):
            raise LoopDiverged(f"{controller.name}: non-finite command at t = {t:.3f} s; stopped")
        u_log[k] = u
        c_log[k] = cmd.d_cmd_mm
        if diag_keys:
            dg = controller.diagnostics()
            diag[k] = [dg[key] for key in diag_keys]
        plant.step(u)
    wall = time.perf_counter() - t0
    names = OUTPUT_NAMES
    return SimResult(
        controller=controller.name,
        specimen=specimen,
        motion=motion.name,
        dt_s=dt,
        t_s=np.arange(n) * dt,
        ref={"d_mm": rd, "v_mm_s": rv, "a_mm_s2": ra},
        out={nm: out[:, i] for i, nm in enumerate(names)},
        u_V=u_log,
        d_cmd_mm=c_log,
        diagnostics={key: diag[:, i] for i, key in enumerate(diag_keys)},
        wall_s=wall,
    )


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
