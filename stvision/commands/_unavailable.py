"""Shared behaviour of subcommands whose issue has not landed yet."""

from __future__ import annotations

import argparse

from stvision.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


def not_available(name: str, issue: int) -> UserError:
    return UserError(f"'stvision {name}' is not available yet in this version (issue {issue})")
