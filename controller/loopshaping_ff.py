"""``loopshaping-ff``: the loop-shaping inner loop with the MRAC's preview feedforward.

The honest baseline for the MRAC: the same offline stable inverse of the nominal inner loop
(:class:`controller.preview.PreviewFeedforward`, from the whole drive record, rolled off at
30 Hz) and the same 50 Hz Butterworth as the MRAC, driving the same loop-shaping inner loop
on the measured table displacement -- without the MRAC's outer loop, adaptation,
specimen-force compensation or model-based feedback. What the MRAC gains over it is what
its adaptive parts give.
"""

from __future__ import annotations

from controller.api import Command, Reference
from controller.filters import butter50
from controller.loopshaping import LoopShaping, LoopShapingDesign
from controller.preview import PreviewFeedforward
from stvision.records import Feedback

__all__ = ["LoopShapingFF"]


class LoopShapingFF:
    """Preview feedforward -> 50 Hz Butterworth -> loop-shaping inner loop.

    Parameters
    ----------
    inner : LoopShapingDesign, optional
        The inner loop (default design).
    design_delay_s : float
        Feedback delay assumed by the inversion (as the MRAC's ``design_delay_s``).
    filter_hz, preview_cut_hz : float
        The Butterworth and the roll-off of the inverse (the MRAC's defaults).
    """

    name = "loopshaping-ff"

    def __init__(
        self,
        inner: LoopShapingDesign | None = None,
        *,
        design_delay_s: float = 2e-3,
        filter_hz: float = 50.0,
        preview_cut_hz: float = 30.0,
    ) -> None:
        self.inner_design = inner or LoopShapingDesign()
        self.design_delay_s = float(design_delay_s)
        self.filter_hz = float(filter_hz)
        self._ff = PreviewFeedforward(
            self.inner_design, self.design_delay_s, self.filter_hz, preview_cut_hz
        )
        self._dt = 1e-3

    def reset(self, dt_s: float) -> None:
        self._dt = float(dt_s)
        self.inner = LoopShaping(self.inner_design)
        self.inner.reset(dt_s)
        self.filt = butter50(dt_s, self.filter_hz)
        self._ff = PreviewFeedforward(
            self.inner_design, self.design_delay_s, self.filter_hz, self._ff.cut_hz
        )

    def prepare(self, d_mm) -> None:
        """Precompute the preview command for the whole reference (after :meth:`reset`)."""
        self._ff.prepare(d_mm, self._dt)

    def step(self, t_s: float, ref: Reference, feedback: Feedback) -> Command:
        u_ff = self._ff.at(int(t_s / self._dt + 0.5)) if self._ff.ready else ref.d_mm
        d_cmd = self.filt.step(u_ff)
        u, sat = self.inner.inner(d_cmd, feedback.states["table"].x_mm)
        return Command(d_cmd, u, sat)

    def diagnostics(self) -> dict[str, float]:
        return {}
