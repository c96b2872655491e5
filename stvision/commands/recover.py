"""`stvision recover`: rewrite an interrupted MCAP recording into a complete one (not available yet, issue 7)."""

from __future__ import annotations

import argparse

from stvision.commands._unavailable import add_arguments, not_available

HELP = "rewrite an interrupted MCAP recording into a complete one (not available yet)"

__all__ = ["HELP", "add_arguments", "run"]


def run(args: argparse.Namespace) -> int:
    raise not_available("recover", 7)
