"""Command-line options shared by the commands that run the controller on the plant
(``stvision simulate`` and ``stvision control``): which record, which specimen, which
mismatch."""

from __future__ import annotations

import argparse

from stvision.outputs import add_force_argument
from stvision.validate import arg_float, arg_seed

__all__ = ["add_case_arguments", "check_case_size", "MAX_RECORD_S", "BYTES_PER_SAMPLE"]

#: longest record (after --time-scale, before --duration) a run takes: earthquake records
#: last minutes; a longer one is a wrong DT or NPTS, or needs --duration
MAX_RECORD_S = 3600.0
#: memory per control-rate sample of one simulated run, measured with ``/usr/bin/time``
#: (peak RSS of ``simulate --rate-hz 4000`` and ``16000`` with ``-o``: 450 B per sample
#: over a 130 MB base), with a margin
BYTES_PER_SAMPLE = 500.0
_BASE_BYTES = 150e6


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
            "give --duration to use a part of it"
        )
    use_s = length_s if duration_s is None else min(length_s, duration_s)
    samples = (use_s + 1.0) * rate_hz  # + the 0.5 s of padding at both ends
    check_memory(
        f"simulating {use_s:.0f} s of {name} at {rate_hz:g} Hz ({samples:.3g} samples"
        f"{f', {runs} runs' if runs > 1 else ''})",
        _BASE_BYTES + samples * BYTES_PER_SAMPLE * runs,
        hint="lower --rate-hz, or give --duration",
    )
