"""Divergence watchdog: stop a closed loop that oscillates or saturates, long before the stroke.

An unstable loop on a shake table does not always run into the stroke: a specimen mode
driven unstable by the controller grows until the valve saturates and then rings as a limit
cycle at a few millimetres, shaking the specimen far harder than the record. The watchdog
watches, per window of ``window_s``, the table's tracking error normalised by the record's
own peak (displacement and acceleration, the larger of the two; the reference is known
before the test) and the share of saturated valve samples, and declares the loop diverged
when

1. the valve was saturated in more than ``saturation_share`` of the window, or
2. the error envelope rose by at least ``growth`` from each window to the next for
   ``rising_windows`` consecutive windows and is above ``envelope_floor`` (a growing
   oscillation), or
3. the error envelope exceeds ``runaway`` (an error several times the record's peak is not
   tracking, whatever its shape).

The defaults are stated in :class:`DivergenceLimits`; a well-tuned loop stays far from them
(the benchmarks report the largest envelope each controller reached). The watchdog uses the
table's own transducers (the plant's outputs), never the feedback stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DivergenceLimits", "DivergenceWatchdog"]


@dataclass(frozen=True, slots=True)
class DivergenceLimits:
    """Thresholds of the divergence watchdog (see the module docstring).

    Attributes
    ----------
    window_s : float
        Window length.
    saturation_share : float
        Largest share of saturated valve samples in a window.
    growth, rising_windows, envelope_floor : float, int, float
        A growing oscillation: the normalised error envelope grows by ``growth`` per window for
        ``rising_windows`` windows in a row and ends above ``envelope_floor``.
    runaway : float
        Normalised error envelope that stops the run at once.
    enabled : bool
        False disables the watchdog (the stroke and non-finite checks stay).
    """

    window_s: float = 0.25
    saturation_share: float = 0.2
    growth: float = 1.2
    rising_windows: int = 4
    envelope_floor: float = 2.0
    runaway: float = 4.0
    enabled: bool = True


class DivergenceWatchdog:
    """Per-sample update, per-window decision (see the module docstring).

    Parameters
    ----------
    limits : DivergenceLimits
    dt_s : float
        Sample period.
    ref_peak_d_mm, ref_peak_a_mm_s2 : float
        Peaks of the reference record (the normalisation).
    """

    def __init__(
        self, limits: DivergenceLimits, dt_s: float, ref_peak_d_mm: float, ref_peak_a_mm_s2: float
    ) -> None:
        self.limits = limits
        self.n_win = max(1, int(round(limits.window_s / dt_s)))
        self.dt_s = dt_s
        self._sd = 1.0 / max(ref_peak_d_mm, 1e-9)
        self._sa = 1.0 / max(ref_peak_a_mm_s2, 1e-9)
        self._i = 0
        self._ed = 0.0
        self._ea = 0.0
        self._sat = 0
        self._prev = math.inf
        self._rising = 0
        #: largest normalised error envelope of any window so far
        self.max_envelope = 0.0
        #: largest share of saturated samples in any window so far
        self.max_saturation_share = 0.0

    def update(self, t_s: float, e_d_mm: float, e_a_mm_s2: float, saturated: bool) -> str:
        """One sample; returns ``""`` or, when the loop diverged, why (with the time)."""
        ed = abs(e_d_mm)
        ea = abs(e_a_mm_s2)
        if ed > self._ed:
            self._ed = ed
        if ea > self._ea:
            self._ea = ea
        if saturated:
            self._sat += 1
        self._i += 1
        if self._i < self.n_win:
            return ""
        return self._close_window(t_s)

    def _close_window(self, t_s: float) -> str:
        lim = self.limits
        env = max(self._ed * self._sd, self._ea * self._sa)
        share = self._sat / self._i
        self._i, self._ed, self._ea, self._sat = 0, 0.0, 0.0, 0
        self.max_envelope = max(self.max_envelope, env)
        self.max_saturation_share = max(self.max_saturation_share, share)
        t0 = t_s - (self.n_win - 1) * self.dt_s
        when = f"{t0:.2f}-{t_s + self.dt_s:.2f} s"
        if share > lim.saturation_share:
            return (
                f"valve saturated {100 * share:.0f} % of the time in {when} (limit "
                f"{100 * lim.saturation_share:.0f} %)"
            )
        if env > lim.runaway:
            return f"tracking error {env:.1f}x the record's peak in {when} (limit {lim.runaway:g}x)"
        self._rising = self._rising + 1 if env >= lim.growth * self._prev else 0
        self._prev = env
        if self._rising >= lim.rising_windows and env > lim.envelope_floor:
            return (
                f"growing oscillation: tracking error envelope rose {lim.growth:g}x per "
                f"{lim.window_s:g} s window for {self._rising} windows to {env:.1f}x the "
                f"record's peak in {when}"
            )
        return ""
