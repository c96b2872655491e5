"""`stvision recover`: rewrite an interrupted MCAP recording into a complete one."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "rewrite an interrupted MCAP recording into a complete one"
DESCRIPTION = (
    "Read an MCAP recording sequentially up to its last complete chunk (e.g. after the "
    "recording process was killed) and write a complete, indexed copy that any MCAP tool "
    "opens. The input is never modified."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="recording to recover (.mcap)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="complete copy (.mcap)")
    parser.add_argument("--force", action="store_true", help="overwrite OUTPUT if it exists")


def run(args: argparse.Namespace) -> int:
    from stvision.errors import InputError
    from stvision.recording import recover

    if not args.input.is_file():
        raise InputError(f"recording not found: {args.input}")
    if args.output.resolve() == args.input.resolve():
        raise InputError("OUTPUT must differ from INPUT (the damaged file is kept as it is)")
    if args.output.exists() and not args.force:
        raise InputError(f"{args.output} exists (use --force to overwrite)")
    rep = recover(args.input, args.output)
    state = "was complete" if rep.was_complete else f"was cut short ({rep.stopped_because})"
    print(
        f"{args.input} {state}: wrote {rep.messages} messages on {rep.channels} channels, "
        f"{rep.metadata} metadata records to {args.output}"
    )
    return 0
