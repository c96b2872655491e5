"""Command-line options shared by the commands that run the controller on the plant
(``stvision simulate`` and ``stvision control``): which record, which specimen, which
mismatch."""

from __future__ import annotations

import argparse
import math
from typing import Any

from stvision.cli_options import deprecated_alias
from stvision.errors import UserError
from stvision.outputs import add_force_argument
from stvision.validate import arg_float, arg_seed

__all__ = [
    "BYTES_PER_SAMPLE",
    "MAX_RECORD_S",
    "add_case_arguments",
    "check_case_size",
    "check_factors",
    "controller_options",
    "make_case_plant",
]

FACTORS = ("mass_factor", "stiffness_factor", "damping_factor", "gain_factor")

#: longest record (after --time-scale, before --duration) a run takes: earthquake records
#: last minutes; a longer one is a wrong DT or NPTS, or needs --duration
MAX_RECORD_S = 3600.0
#: memory per control-rate sample of one simulated run, measured with ``/usr/bin/time``
#: (peak RSS of ``simulate --rate-hz 4000`` and ``16000`` with ``-o``: 450 B per sample
#: over a 130 MB base), with a margin
BYTES_PER_SAMPLE = 500.0
_BASE_BYTES = 150e6


def add_case_arguments(parser: argparse.ArgumentParser) -> None:
    """``--motion --controller --specimen --mass-factor --stiffness-factor --damping-factor
    --gain-factor --peak-disp-mm --seed --rate-hz -o --force``."""
    parser.add_argument(
        "--motion",
        metavar="FILE",
        help="PEER .AT2 or CSV (time_s,acc_g | time_s,disp_mm); default: a "
        "seeded synthetic Kanai-Tajimi record",
    )
    parser.add_argument(
        "--controller", default="mrac", help="registered controller name", metavar="NAME"
    )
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
        type=arg_float(0, 100, lo_open=True),
        default=1.0,
        help="the plant's floor masses x this (the controllers do not know it)",
        metavar="X",
    )
    parser.add_argument(
        "--stiffness-factor",
        type=arg_float(0, 100, lo_open=True),
        default=1.0,
        help="the plant's storey stiffnesses x this (the controllers do not know it)",
        metavar="X",
    )
    parser.add_argument(
        "--damping-factor",
        type=arg_float(0, 100, lo_open=True),
        default=1.0,
        help="the plant's storey damping coefficients x this (the controllers do not know it)",
        metavar="X",
    )
    parser.add_argument(
        "--gain-factor",
        type=arg_float(0, 100, lo_open=True),
        default=1.0,
        help="valve gain x this (the controllers do not know it)",
        metavar="X",
    )
    parser.add_argument(
        "--peak-disp-mm",
        type=peak_disp_mm,
        default=40.0,
        metavar="MM|native",
        help="scale the reference to this peak displacement, mm ('native': keep the record's "
        "own; the scale is printed)",
    )
    parser.add_argument(
        "--seed", type=arg_seed, default=0, help="seed of the synthetic record", metavar="N"
    )
    parser.add_argument(
        "--rate-hz",
        type=arg_float(100, 1e6, lo_open=True, unit="Hz"),
        default=1000.0,
        help="control rate, Hz",
        metavar="HZ",
    )
    parser.add_argument("-o", "--out", dest="output", metavar="DIR", help="write results to DIR")
    deprecated_alias(parser, "--output", "--out")
    add_force_argument(parser)


_PEAK_MM = arg_float(0.1, 10_000, unit="mm")


def peak_disp_mm(text: str) -> float | None:
    """``--peak-disp-mm``: a peak in mm, or ``native`` (None: the record is not scaled)."""
    return None if text.strip().lower() == "native" else _PEAK_MM(text)


def motion_note(motion: Any, given: str | None) -> str:
    """What was done to the record's size: its native peak and the scale applied."""
    import numpy as np

    peak = float(np.max(np.abs(motion.d_mm)))
    native = peak / motion.scale if motion.scale else peak
    src = f"record {given}" if given else f"synthetic record {motion.name}"
    if abs(motion.scale - 1.0) < 1e-12:
        return f"{src}: peak displacement {peak:.4g} mm (native, not scaled)"
    return (
        f"{src}: native peak displacement {native:.4g} mm, scaled x{motion.scale:.4g} to "
        f"{peak:.4g} mm (--peak-disp-mm native keeps the record's own)"
    )


def check_case_size(
    rec: object,
    rate_hz: float,
    *,
    time_scale: float = 1.0,
    duration_s: float | None = None,
    runs: int = 1,
) -> None:
    """Refuse, before it starts, a run over a record longer than :data:`MAX_RECORD_S` or
    whose memory need (control-rate samples x :data:`BYTES_PER_SAMPLE` x ``runs``) is above
    :func:`stvision.validate.memory_limit_bytes`.

    Raises
    ------
    UserError
        Naming the record, its length, the rate and the memory it would need.
    """
    from stvision.errors import InputError
    from stvision.validate import check_memory

    length_s = rec.values.size * rec.dt_s * time_scale  # type: ignore[attr-defined]
    name = rec.name  # type: ignore[attr-defined]
    if duration_s is None and not length_s <= MAX_RECORD_S:
        raise InputError(
            f"{name}: the record lasts {length_s:.0f} s (more than {MAX_RECORD_S:.0f} s): "
            "give --duration-s to use a part of it"
        )
    use_s = length_s if duration_s is None else min(length_s, duration_s)
    samples = (use_s + 1.0) * rate_hz  # + the 0.5 s of padding at both ends
    check_memory(
        f"simulating {use_s:.0f} s of {name} at {rate_hz:g} Hz ({samples:.3g} samples"
        f"{f', {runs} runs' if runs > 1 else ''})",
        _BASE_BYTES + samples * BYTES_PER_SAMPLE * runs,
        hint="lower --rate-hz, or give --duration-s",
    )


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
