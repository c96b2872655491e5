"""Factories of the built-in controllers, registered as entry points ``stvision.controllers``.

``design_delay_s`` is the feedback delay a design assumes (``stvision simulate
--sensor-delay-ms``); the loop-shaping and PID designs are fixed and do not use it.
"""

from __future__ import annotations

from typing import Any

from controller.api import Controller

__all__ = ["mrac", "mrac_fixed", "loopshaping", "loopshaping_ff", "pid"]


def mrac(design_delay_s: float | None = None, **options: Any) -> Controller:
    """The adaptive controller of the paper, made correct (:mod:`controller.mrac`)."""
    from controller.mrac import MRAC

    return MRAC(design_delay_s=design_delay_s, **options)


def mrac_fixed(design_delay_s: float | None = None, **options: Any) -> Controller:
    """The MRAC with adaptation off: weights fixed at their start (valve gain 1, no specimen
    mass, hence no specimen-force compensation)."""
    from controller.mrac import MRAC, MRACDesign

    design = options.pop("design", None) or MRACDesign()
    import dataclasses

    ctrl = MRAC(dataclasses.replace(design, adapt=False), design_delay_s=design_delay_s, **options)
    ctrl.name = "mrac-fixed"
    return ctrl


def loopshaping(design_delay_s: float | None = None, **options: Any) -> Controller:
    """The inner loop-shaping displacement controller alone (:mod:`controller.loopshaping`)."""
    from controller.loopshaping import LoopShaping

    return LoopShaping(**options)


def loopshaping_ff(design_delay_s: float | None = None, **options: Any) -> Controller:
    """Loop-shaping with the MRAC's preview feedforward and 50 Hz filter
    (:mod:`controller.loopshaping_ff`)."""
    from controller.loopshaping_ff import LoopShapingFF

    if design_delay_s is not None:
        options["design_delay_s"] = design_delay_s
    return LoopShapingFF(**options)


def pid(design_delay_s: float | None = None, **options: Any) -> Controller:
    """The PID baseline (:mod:`controller.pid`)."""
    from controller.pid import PID

    return PID(**options)
