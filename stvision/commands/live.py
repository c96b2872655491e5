"""`stvision live`: live camera to UDP feedback stream (not available yet, issue 7)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "live camera to UDP feedback stream (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("live", 7)
