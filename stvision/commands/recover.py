"""`stvision recover`: rewrite an interrupted MCAP recording into a complete one."""

from __future__ import annotations

import argparse
from pathlib import Path

from stvision.outputs import add_force_argument

HELP = "rewrite an interrupted MCAP recording into a complete one"
DESCRIPTION = (
    "Read an MCAP recording sequentially up to its last complete chunk (e.g. after the "
    "recording process was killed) and write a complete, indexed copy that any MCAP tool "
    "opens. A damaged chunk in the middle is skipped and reading resynchronises on the next "
    "valid one; what was lost is reported. The input is never modified; an existing OUTPUT "
    "needs --force and is replaced only once the copy is complete."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="recording to recover (.mcap or .mcap.part)")
    parser.add_argument(
        "-o", "--output", type=Path, required=True, help="complete copy (.mcap)", metavar="MCAP"
    )
    add_force_argument(parser)


def run(args: argparse.Namespace) -> int:
    from stvision.errors import InputError
    from stvision.outputs import check_outputs
    from stvision.recording import recover

    if not args.input.is_file():
        raise InputError(f"recording not found: {args.input}")
    if args.output.resolve() == args.input.resolve():
        raise InputError("OUTPUT must differ from INPUT (the damaged file is kept as it is)")
    check_outputs({"-o": args.output}, inputs=[args.input], force=args.force)
    rep = recover(args.input, args.output)
    if rep.was_complete and not rep.damage:
        state = "was complete"
    elif rep.damage:
        state = f"had {len(rep.damage)} damaged stretch(es), skipped"
        if not rep.was_complete:
            state += f", and was cut short ({rep.stopped_because})"
    else:
        state = f"was cut short ({rep.stopped_because})"
    print(f"{args.input} {state}:")
    print("  " + rep.text().replace("\n", "\n  "))
    print(
        f"wrote {rep.messages} messages on {rep.channels} channels, {rep.metadata} metadata "
        f"records to {args.output}"
    )
    return 0
