"""`stvision bench`: run every benchmark of the project and print one table.

The benchmarks are not part of the installed package: they are the ``benchmarks/`` folder
of the source checkout the package is installed from (``pip install -e .``), found next to
the ``stvision`` package directory.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from stvision.errors import UserError

HELP = "run every benchmark of the project and print one table"

__all__ = ["HELP", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="smaller cases (minutes, not tens)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    parser.add_argument(
        "--only", nargs="*", metavar="AREA", help="only these areas (e.g. synth track)"
    )


def find_benchmarks() -> Path:
    """The source checkout holding ``benchmarks/`` (the parent of the package directory)."""
    import stvision

    root = Path(stvision.__file__).resolve().parents[1]
    if not (root / "benchmarks" / "__main__.py").is_file():
        raise UserError(
            f"the benchmarks need a source checkout of stvision: no benchmarks/ folder in "
            f"{root} (clone the repository and install it with 'pip install -e .')"
        )
    return root


def run(args: argparse.Namespace) -> int:
    root = find_benchmarks()
    sys.path.insert(0, str(root))
    from benchmarks.__main__ import main as bench_main

    argv = (["--quick"] if args.quick else []) + (["--json"] if args.json else [])
    if args.only:
        argv += ["--only", *args.only]
    return bench_main(argv)
