"""Command-line options shared by the commands that run the controller on the plant
(``stvision simulate`` and ``stvision control``): which record, which specimen, which
mismatch."""

from __future__ import annotations

import argparse

from stvision.outputs import add_force_argument
from stvision.validate import arg_float, arg_seed

__all__ = ["add_case_arguments"]


def add_case_arguments(parser: argparse.ArgumentParser) -> None:
    """``--motion --controller --specimen --mass-factor --gain-factor --peak-disp-mm --seed
    --rate-hz -o --force``."""
    parser.add_argument(
        "--motion",
        metavar="FILE",
        help="PEER .AT2 or CSV (time_s,acc_g | time_s,disp_mm); default: a "
        "seeded synthetic Kanai-Tajimi record",
    )
    parser.add_argument("--controller", default="mrac", help="registered controller name")
    parser.add_argument("--specimen", choices=("bare", "two-storey"), default="two-storey")
    parser.add_argument(
        "--mass-factor",
        type=arg_float(0, 100, lo_open=True),
        default=1.0,
        help="specimen masses x this (unknown to the controllers)",
    )
    parser.add_argument(
        "--gain-factor",
        type=arg_float(0, 100, lo_open=True),
        default=1.0,
        help="valve gain x this (unknown to the controllers)",
    )
    parser.add_argument(
        "--peak-disp-mm",
        type=arg_float(0.1, 10_000, unit="mm"),
        default=40.0,
        help="scale the reference to this peak displacement, mm",
    )
    parser.add_argument("--seed", type=arg_seed, default=0, help="seed of the synthetic record")
    parser.add_argument(
        "--rate-hz",
        type=arg_float(100, 1e6, lo_open=True, unit="Hz"),
        default=1000.0,
        help="control rate, Hz",
    )
    parser.add_argument("-o", "--output", metavar="DIR", help="write results to DIR")
    add_force_argument(parser)
