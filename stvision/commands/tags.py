"""`stvision tags`: write printable AprilTag targets with IDs and a scale bar (not available yet, issue 3)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "write printable AprilTag targets with IDs and a scale bar (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("tags", 3)
