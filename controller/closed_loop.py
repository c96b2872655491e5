"""The closed-loop stepper shared by the offline and the real-time runners.

One control period: read the plant's true outputs, check the stroke, hand them to the
feedback provider, take the newest feedback, let the controller compute its command, check
it, log it, and advance the plant with the valve voltage. :class:`ClosedLoop` holds the
controller, the plant, the feedback provider, the reference and the logs;
:func:`controller.simulate.run` steps it as fast as it can, the real-time runner of the
``loop`` package once per period of the monotonic clock.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from controller.api import Controller, Reference
from controller.motions import Motion
from controller.plant import Plant, PlantOutputs
from controller.results import OUTPUT_NAMES, SimResult
from stvision.errors import UserError
from stvision.records import Feedback

__all__ = ["ClosedLoop", "FeedbackProvider", "LoopDiverged"]


class LoopDiverged(UserError):
    """The closed loop left the stroke or produced non-finite values; the run was stopped.

    Attributes
    ----------
    reason : str
        What happened and when, without the controller's name (e.g. ``"non-finite command
        at t = 1.234 s"``).
    """

    def __init__(self, message: str, reason: str = "") -> None:
        super().__init__(message)
        self.reason = reason or message


class FeedbackProvider(Protocol):
    """Turns the plant's true motion into the feedback a controller receives."""

    def reset(self, dt_s: float) -> None:
        """Start a run with simulation period ``dt_s``."""

    def observe(self, t_s: float, truth: PlantOutputs) -> None:
        """The plant's true outputs at time ``t_s`` (called once per simulation step)."""

    def latest(self, t_s: float) -> Feedback:
        """The newest feedback available to the controller at ``t_s``."""


class ClosedLoop:
    """Reference -> controller -> plant -> feedback provider, one control period per step.

    Creating it resets the plant, the feedback provider and the controller (and gives the
    controller the preview of the drive record if it has a ``prepare`` method).

    Parameters
    ----------
    controller, plant, motion :
        ``plant.dt_s`` must equal ``motion.dt_s`` (the control period).
    feedback : FeedbackProvider
    stroke_mm : float
        :meth:`step` raises :class:`LoopDiverged` when the table leaves ``+-stroke_mm``.

    Attributes
    ----------
    k : int
        Number of completed steps (the next step is at ``t = k dt_s``).
    out : ndarray, shape (n, 9)
        Plant outputs per step, columns :data:`~controller.results.OUTPUT_NAMES`.
    u_V, d_cmd_mm : ndarray
        Commands per step.
    """

    def __init__(
        self,
        controller: Controller,
        plant: Plant,
        motion: Motion,
        feedback: FeedbackProvider,
        *,
        stroke_mm: float = 75.0,
    ) -> None:
        dt = motion.dt_s
        if abs(plant.dt_s - dt) > 1e-12:
            raise ValueError(f"plant period {plant.dt_s} != motion period {dt}")
        self.controller = controller
        self.plant = plant
        self.motion = motion
        self.feedback = feedback
        self.stroke_mm = stroke_mm
        self.dt_s = dt
        self.n = n = motion.d_mm.size
        plant.reset()
        feedback.reset(dt)
        controller.reset(dt)
        prep = getattr(controller, "prepare", None)
        if prep is not None:
            prep(motion.d_mm)  # preview of the drive record (known before a test)
        self.out = np.full((n, 9), np.nan)
        self.u_V = np.zeros(n)
        self.d_cmd_mm = np.zeros(n)
        self.diag_keys = list(controller.diagnostics().keys())
        self.diag = np.full((n, len(self.diag_keys)), np.nan)
        self.k = 0

    def step(self) -> PlantOutputs:
        """Run control period ``k`` (then ``k += 1``); returns the plant outputs it started from.

        Raises
        ------
        LoopDiverged
            If the table is beyond the stroke (``k`` is not advanced; the outputs are
            logged) or the command is not finite.
        """
        k = self.k
        t = k * self.dt_s
        name = self.controller.name
        y = self.plant.outputs()
        self.out[k] = y.kinematics()
        if not (abs(y.d_mm) <= self.stroke_mm):  # also catches NaN
            why = (
                f"table displacement {y.d_mm:.1f} mm beyond the stroke "
                f"(+-{self.stroke_mm:g} mm) at t = {t:.3f} s"
            )
            raise LoopDiverged(f"{name}: {why}; the loop was stopped", why)
        self.feedback.observe(t, y)
        fb = self.feedback.latest(t)
        m = self.motion
        cmd = self.controller.step(t, Reference(t, m.d_mm[k], m.v_mm_s[k], m.a_mm_s2[k]), fb)
        u = cmd.u_V
        if not math.isfinite(u) or not math.isfinite(cmd.d_cmd_mm):
            why = f"non-finite command at t = {t:.3f} s"
            raise LoopDiverged(f"{name}: {why}; stopped", why)
        self.u_V[k] = u
        self.d_cmd_mm[k] = cmd.d_cmd_mm
        if self.diag_keys:
            dg = self.controller.diagnostics()
            self.diag[k] = [dg[key] for key in self.diag_keys]
        self.plant.step(u)
        self.k = k + 1
        return y

    def result(self, specimen: str = "", wall_s: float = 0.0) -> SimResult:
        """The record of the completed steps (at least the initial sample when any)."""
        k = self.k
        if k == 0 and self.n > 0:
            k = 1  # keep one (initial) sample so that the record is well formed
            self.out[0] = self.plant.outputs().kinematics()
        m = self.motion
        return SimResult(
            controller=self.controller.name,
            specimen=specimen,
            motion=m.name,
            dt_s=self.dt_s,
            t_s=np.arange(k) * self.dt_s,
            ref={"d_mm": m.d_mm[:k], "v_mm_s": m.v_mm_s[:k], "a_mm_s2": m.a_mm_s2[:k]},
            out={nm: self.out[:k, i] for i, nm in enumerate(OUTPUT_NAMES)},
            u_V=self.u_V[:k],
            d_cmd_mm=self.d_cmd_mm[:k],
            diagnostics={key: self.diag[:k, i] for i, key in enumerate(self.diag_keys)},
            wall_s=wall_s,
        )
