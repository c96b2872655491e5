"""The sink interface: where estimated states go (CSV, MCAP, plot, UDP).

A sink receives one :class:`~stvision.records.Feedback` per frame, optionally with the
raw pixel observations of that frame, and must make what it has received durable on
``close()`` (also on Ctrl-C: the pipeline calls ``close`` in a ``finally``). Sinks never
block the pipeline for long (a live UDP sink drops rather than waits).

A sink that uses the observations says so with ``wants_observations = True``: an offline
extraction rebuilds them from its arrays only when some sink wants them (the MCAP
recording stores them; the CSV and the plot do not).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

from stvision.records import Feedback, Observation

__all__ = ["Sink"]


@runtime_checkable
class Sink(Protocol):
    """Protocol of a sink (see module docstring)."""

    #: Whether :meth:`write` uses the ``observations`` argument.
    wants_observations: bool

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        """Record one frame's states (and, optionally, its raw observations by target name)."""
        ...

    def close(self) -> None:
        """Flush and close; idempotent."""
        ...
