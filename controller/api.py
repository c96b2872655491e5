"""The controller plug-in interface and registry.

A controller is any object with ``name``, ``reset(dt_s)`` and
``step(t_s, ref, feedback) -> Command``. ``Command.d_cmd_mm`` is the displacement command to
the inner loop; ``Command.u_V`` is the servo-valve voltage that the inner loop (part of every
controller here, because the simulated plant is driven in volts) sends to the plant.

Controllers are found through the entry-point group ``stvision.controllers``: each entry
point names a factory ``f(**options) -> Controller``. The built-ins ``mrac``, ``loopshaping``
and ``pid`` register there the same way a lab's own package would::

    [project.entry-points."stvision.controllers"]
    mylab = "mylab.control:make_controller"
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Protocol, runtime_checkable

from stvision.errors import UserError
from stvision.records import Feedback

__all__ = [
    "GROUP",
    "Command",
    "Controller",
    "Reference",
    "accepts",
    "available",
    "create",
    "register",
]

log = logging.getLogger(__name__)

GROUP = "stvision.controllers"


@dataclass(frozen=True, slots=True)
class Reference:
    """One sample of the reference trajectory (the scaled ground motion) at ``t_s``."""

    t_s: float
    d_mm: float
    v_mm_s: float
    a_mm_s2: float


@dataclass(frozen=True, slots=True)
class Command:
    """A controller's output for one control period.

    Attributes
    ----------
    d_cmd_mm : float
        Displacement command to the inner loop (after the 50 Hz filter for the MRAC).
    u_V : float
        Servo-valve voltage sent to the plant.
    saturated : bool
        True when the valve command hit its limit this period.
    """

    d_cmd_mm: float
    u_V: float
    saturated: bool = False


@runtime_checkable
class Controller(Protocol):
    """What the closed-loop runner needs from a controller."""

    name: str

    def reset(self, dt_s: float) -> None:
        """Prepare for a run with control period ``dt_s`` (clears all internal state)."""

    def step(self, t_s: float, ref: Reference, feedback: Feedback) -> Command:
        """Compute the command for the period starting at ``t_s`` from the latest feedback."""

    def diagnostics(self) -> dict[str, float]:
        """Internal signals worth logging (e.g. adapted weights); may be empty."""


_LOCAL: dict[str, Callable[..., Controller]] = {}


def register(name: str, factory: Callable[..., Controller]) -> None:
    """Register a controller factory in-process (tests, notebooks)."""
    _LOCAL[name] = factory


def _entry_points() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def available() -> list[str]:
    """Names of all registered controllers (entry points plus in-process), sorted."""
    return sorted(set(_entry_points()) | set(_LOCAL))


def _factory(name: str) -> Callable[..., Controller]:
    if name in _LOCAL:
        return _LOCAL[name]
    eps = _entry_points()
    if name not in eps:
        known = ", ".join(available()) or "none"
        raise UserError(f"unknown controller {name!r} (registered: {known})")
    return eps[name].load()


def accepts(name: str, option: str) -> bool:
    """True if the factory of ``name`` declares the keyword ``option`` (e.g.
    ``design_delay_s``, the feedback delay a design assumes)."""
    import inspect

    try:
        sig = inspect.signature(_factory(name))
    except (TypeError, ValueError):
        return False
    return option in sig.parameters


def create(name: str, **options: Any) -> Controller:
    """Instantiate the controller registered as ``name``.

    Raises
    ------
    UserError
        If no controller of that name is registered (the message lists the known ones).
    """
    ctrl = _factory(name)(**options)
    log.debug("created controller %s", name)
    return ctrl
