"""`stvision bench`: run every benchmark of the project and print one table."""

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


def _find_benchmarks() -> Path:
    here = Path(__file__).resolve()
    for root in (Path.cwd(), *here.parents):
        if (root / "benchmarks" / "__main__.py").is_file():
            return root
    raise UserError("the benchmarks/ folder was not found: run from a checkout of stvision")


def run(args: argparse.Namespace) -> int:
    root = _find_benchmarks()
    sys.path.insert(0, str(root))
    from benchmarks.__main__ import main as bench_main

    argv = (["--quick"] if args.quick else []) + (["--json"] if args.json else [])
    if args.only:
        argv += ["--only", *args.only]
    return bench_main(argv)
