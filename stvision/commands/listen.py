"""`stvision listen`: receive the UDP feedback stream into CSV (not available yet, issue 7)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "receive the UDP feedback stream into CSV (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("listen", 7)
