"""`stvision simulate`: closed-loop shake-table simulation (not available yet, issue 6)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "closed-loop shake-table simulation (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("simulate", 6)
