"""The ``stvision`` command line: a thin layer that parses arguments and wires stages.

Each subcommand is a module registered in the entry-point group ``stvision.commands``
(:data:`GROUP`; the measurement commands live in :mod:`stvision.commands`, ``simulate`` and
``control`` in :mod:`loop.commands`) that provides ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``, optionally ``DESCRIPTION``. A lab's own
package adds a subcommand the same way::

    [project.entry-points."stvision.commands"]
    mylab = "mylab.cli_command"

``stvision --help`` lists the built-in commands in the order of :data:`ORDER`, then any
others sorted by name. Heavy modules (cv2, scipy) are imported inside ``run`` so that
``stvision --help`` stays fast.

Exit status: 0 on success, 2 on bad usage or input (a one-line message on stderr, no
traceback unless ``--debug``; also an output that is refused or cannot be written), 1 on an
unexpected internal error, 130 on Ctrl-C, 143 on SIGTERM and 129 on SIGHUP (which behave
like Ctrl-C: what was measured is written).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from importlib.metadata import EntryPoint, entry_points

from stvision import __version__
from stvision.cli_options import HelpFormatter, add_logging_options

#: Entry-point group of the subcommands.
GROUP = "stvision.commands"
#: The built-in subcommands, in the order shown by ``--help``.
ORDER = (
    "demo",
    "synth",
    "synth-calib",
    "calibrate",
    "board",
    "tags",
    "extract",
    "compare",
    "live",
    "listen",
    "control",
    "simulate",
    "recover",
    "bench",
)


def commands() -> dict[str, EntryPoint]:
    """The registered subcommands, name -> entry point, in ``--help`` order."""
    eps = {ep.name: ep for ep in entry_points(group=GROUP)}
    names = [n for n in ORDER if n in eps] + sorted(n for n in eps if n not in ORDER)
    return {n: eps[n] for n in names}


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    """Build the full argument parser (imports every command module's light part)."""
    parser = _Parser(
        prog="stvision",
        description="Measure every floor of a shake-table specimen with one camera, "
        "and feed the measurements to the table's controller.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"stvision {__version__}")
    add_logging_options(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, ep in commands().items():
        mod = ep.load()
        p = sub.add_parser(
            name,
            help=mod.HELP,
            description=getattr(mod, "DESCRIPTION", mod.HELP),
            formatter_class=HelpFormatter,
        )
        mod.add_arguments(p)
        add_logging_options(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stvision`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.debug else (logging.INFO if args.verbose else logging.WARNING)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    from stvision.errors import UserError
    from stvision.outputs import last_signal, restore_signals, terminate_like_interrupt

    handlers = {}
    if threading.current_thread() is threading.main_thread():
        # SIGTERM/SIGHUP behave like Ctrl-C: what was measured is kept
        handlers = terminate_like_interrupt()
    try:
        code = int(args._run(args) or 0)
        sig = last_signal()
        return 128 + sig if code == 130 and sig is not None else code
    except UserError as exc:
        if args.debug:
            raise
        print(f"stvision {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"stvision {args.command}: interrupted", file=sys.stderr)
        sig = last_signal()
        return 130 if sig is None else 128 + sig
    except BrokenPipeError:
        return 1
    except Exception as exc:  # an internal error: one line, unless --debug
        if args.debug:
            raise
        print(
            f"stvision {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1
    finally:
        restore_signals(handlers)


def console_main() -> int:
    """The ``stvision`` console script: :func:`main`, then SIGTERM/SIGHUP ignored while the
    interpreter shuts down (the run is over and its outputs are complete: a late signal must
    not turn a finished run into a killed one)."""
    code = main()
    if threading.current_thread() is threading.main_thread():
        for name in ("SIGTERM", "SIGHUP"):
            sig = getattr(signal, name, None)
            if sig is not None:
                signal.signal(sig, signal.SIG_IGN)
    return code


if __name__ == "__main__":
    sys.exit(console_main())
