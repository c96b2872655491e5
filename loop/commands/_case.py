"""Command-line options shared by the commands that run the controller on the plant
(``stvision simulate`` and ``stvision control``): which record, which specimen, which
mismatch."""

from __future__ import annotations

import argparse

__all__ = ["add_case_arguments"]


def add_case_arguments(parser: argparse.ArgumentParser) -> None:
    """``--motion --controller --specimen --mass-factor --gain-factor --peak-disp-mm --seed
    --rate-hz -o``."""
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
        type=float,
        default=1.0,
        help="specimen masses x this (unknown to the controllers)",
    )
    parser.add_argument(
        "--gain-factor",
        type=float,
        default=1.0,
        help="valve gain x this (unknown to the controllers)",
    )
    parser.add_argument(
        "--peak-disp-mm",
        type=float,
        default=40.0,
        help="scale the reference to this peak displacement, mm",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic record")
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="control rate, Hz")
    parser.add_argument("-o", "--output", metavar="DIR", help="write results to DIR")
