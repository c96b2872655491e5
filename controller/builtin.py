"""Factories of the built-in controllers, registered as entry points ``stvision.controllers``."""

from __future__ import annotations

from typing import Any

from controller.api import Controller

__all__ = ["mrac", "loopshaping", "pid"]


def mrac(**options: Any) -> Controller:
    """The adaptive controller of the paper, made correct (:mod:`controller.mrac`)."""
    from controller.mrac import MRAC

    return MRAC(**options)


def loopshaping(**options: Any) -> Controller:
    """The inner loop-shaping displacement controller alone (:mod:`controller.loopshaping`)."""
    from controller.loopshaping import LoopShaping

    return LoopShaping(**options)


def pid(**options: Any) -> Controller:
    """The PID baseline (:mod:`controller.pid`)."""
    from controller.pid import PID

    return PID(**options)
