"""Conventions shared by every ``stvision`` subcommand's options.

- **Help**: :class:`HelpFormatter` shows ``(default: X)`` only when there is a default to
  show (never ``(default: None)``, never twice) and ``(required)`` on required options.
- **Renamed options** keep their old spelling until the next major version:
  :func:`deprecated_alias` adds it, hidden from ``--help``; using it prints one line on
  stderr naming the new spelling and does exactly what the new one does.
- **Logging options** ``-v/--verbose`` and ``--debug`` are accepted before and after the
  subcommand (:func:`add_logging_options`).

Spellings (what a renamed option follows): a folder output is ``-o/--out DIR``, a file
output ``-o/--output FILE``; a time option carries its unit (``--duration-s``,
``--timeout-ms``); one name per quantity (``--fps``, ``--size-mm`` like the targets file's
``size_mm``, ``--peak-disp-mm``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

__all__ = [
    "HelpFormatter",
    "deprecated_alias",
    "add_logging_options",
    "DEPRECATED_UNTIL",
]

#: When deprecated spellings go away.
DEPRECATED_UNTIL = "the next major version"


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Option help with ``(default: X)`` where a default exists and ``(required)`` on
    required options; 100 columns."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=32, width=100)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or "(default" in text:
            return text
        if action.required:
            return (text + " (required)").strip()
        d = action.default
        if d is None or d is False or d is argparse.SUPPRESS or d == []:
            return text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return text
        return text + " (default: %(default)s)"


class _Deprecated(argparse.Action):
    """An old spelling of ``target``: one notice on stderr, then ``target``'s action."""

    def __init__(self, option_strings: Sequence[str], dest: str, *, target: argparse.Action):
        super().__init__(
            option_strings,
            dest,
            nargs=target.nargs,
            const=target.const,
            type=target.type,
            choices=target.choices,
            default=argparse.SUPPRESS,
            help=argparse.SUPPRESS,
            metavar=target.metavar,
        )
        self.target = target

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        new = self.target.option_strings[-1]
        print(
            f"{parser.prog}: {option_string} is deprecated, use {new} "
            f"(the old spelling is accepted until {DEPRECATED_UNTIL})",
            file=sys.stderr,
        )
        self.target(parser, namespace, values, new)


def _find(parser: argparse.ArgumentParser, option: str) -> argparse.Action:
    for a in parser._actions:
        if option in a.option_strings:
            return a
    raise KeyError(option)


def deprecated_alias(parser: argparse.ArgumentParser, old: str, new: str) -> None:
    """Accept ``old`` as a hidden, deprecated spelling of the existing option ``new``.

    Examples
    --------
    >>> p = argparse.ArgumentParser(prog="stvision synth")
    >>> _ = p.add_argument("--size-mm", dest="tag_mm", type=float)
    >>> deprecated_alias(p, "--tag-mm", "--size-mm")
    >>> p.parse_args(["--tag-mm", "120"]).tag_mm  # doctest: +SKIP
    120.0
    """
    target = _find(parser, new)
    parser.add_argument(old, action=_Deprecated, dest=target.dest, target=target)


def add_logging_options(parser: argparse.ArgumentParser, *, top: bool = False) -> None:
    """``-v/--verbose`` and ``--debug``; on a subcommand (``top=False``) they default to
    "not given" so that the top-level spelling (``stvision -v extract``) is not undone."""
    kw: dict[str, Any] = {} if top else {"default": argparse.SUPPRESS}
    parser.add_argument(
        "--debug", action="store_true", help="show tracebacks and debug logging on errors", **kw
    )
    parser.add_argument(
        "-v", "--verbose", action="store_true", help="log progress (INFO level)", **kw
    )
