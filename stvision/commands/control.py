"""`stvision control`: run a controller and plant in real time from the live stream (not available yet, issue 7)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "run a controller and plant in real time from the live stream (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("control", 7)
