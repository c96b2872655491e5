"""`stvision calibrate`: calibrate a camera from board images or videos (not available yet, issue 3)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "calibrate a camera from board images or videos (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("calibrate", 3)
