"""`stvision extract`: extract per-target displacement (mm) from a video (not available yet, issue 4)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "extract per-target displacement (mm) from a video (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("extract", 4)
