"""Command-line options shared by the commands that run the controller on the plant
(``stvision simulate`` and ``stvision control``): which record, which specimen, which
mismatch."""

from __future__ import annotations

import argparse
import math
from typing import Any

from stvision.errors import UserError

__all__ = ["add_case_arguments", "check_factors", "controller_options", "make_case_plant"]

FACTORS = ("mass_factor", "stiffness_factor", "damping_factor", "gain_factor")


def add_case_arguments(parser: argparse.ArgumentParser) -> None:
    """``--motion --controller --specimen --mass-factor --stiffness-factor --damping-factor
    --gain-factor --peak-disp-mm --seed --rate-hz -o``."""
    parser.add_argument(
        "--motion",
        metavar="FILE",
        help="PEER .AT2 or CSV (time_s,acc_g | time_s,disp_mm); default: a "
        "seeded synthetic Kanai-Tajimi record",
    )
    parser.add_argument("--controller", default="mrac", help="registered controller name")
    parser.add_argument(
        "--specimen",
        default="two-storey",
        metavar="bare|two-storey|FILE",
        help="the specimen on the table: 'bare', the built-in 'two-storey' frame, or a "
        "specimen file (YAML: name, floors bottom to top with mass_kg, stiffness_N_m and "
        "damping_N_s_m or damping_ratio; see docs/controller.md)",
    )
    parser.add_argument(
        "--mass-factor",
        type=float,
        default=1.0,
        help="the plant's floor masses x this (the controllers do not know it)",
    )
    parser.add_argument(
        "--stiffness-factor",
        type=float,
        default=1.0,
        help="the plant's storey stiffnesses x this (the controllers do not know it)",
    )
    parser.add_argument(
        "--damping-factor",
        type=float,
        default=1.0,
        help="the plant's storey damping coefficients x this (the controllers do not know it)",
    )
    parser.add_argument(
        "--gain-factor",
        type=float,
        default=1.0,
        help="valve gain x this (the controllers do not know it)",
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


def check_factors(args: argparse.Namespace) -> None:
    """Every mismatch factor positive and finite (a UserError naming the option)."""
    for name in FACTORS:
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"--{name.replace('_', '-')} must be a positive number, got {v}")


def make_case_plant(args: argparse.Namespace) -> Any:
    """The plant of the case (specimen and mismatch), sampled at ``--rate-hz``."""
    from controller.plant import make_plant

    return make_plant(
        args.specimen,
        1.0 / args.rate_hz,
        mass_factor=args.mass_factor,
        gain_factor=args.gain_factor,
        stiffness_factor=args.stiffness_factor,
        damping_factor=args.damping_factor,
    )


def controller_options(name: str, design_delay_s: float | None) -> dict[str, Any]:
    """Options for the controller factory: ``design_delay_s`` when the factory takes it."""
    from controller import api

    if design_delay_s is None or not api.accepts(name, "design_delay_s"):
        return {}
    return {"design_delay_s": design_delay_s}
