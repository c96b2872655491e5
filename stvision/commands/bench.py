"""`stvision bench`: run every benchmark and print one table (not available yet, issue 8)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "run every benchmark and print one table (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("bench", 8)
