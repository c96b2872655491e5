"""Bounds on numbers from the command line and from files: one rule, one message style.

Every number a user gives (an option, a field of a camera, targets, board or motion file)
is checked before work starts: it must be a finite number of the right kind inside a sane
range, and the error names the option or field::

    --fps must be a finite number in (0, 10000] frames/s, got nan
    board.yaml: square_mm must be a finite number in (0, 10000] mm, got 1e+300

- :func:`finite` and :func:`integer` check a value already parsed (a YAML field, a
  keyword argument) and raise a :class:`~stvision.errors.UserError` subclass (``err``);
- :func:`arg_float` and :func:`arg_int` make ``argparse`` ``type=`` functions with the same
  rule, so a bad option is a usage error (exit 2, the option named);
- :func:`check_memory` refuses work whose memory need, estimated before it starts, is above
  :func:`memory_limit_bytes` (default: half the machine's memory, at most 8 GiB; the
  environment variable ``STVISION_MEMORY_LIMIT_GB`` changes it), saying how much it would
  need.

References
----------
IEEE 754-2019, *Standard for Floating-Point Arithmetic*: NaN compares false with every
number, so a range check written ``not lo < x <= hi`` also refuses NaN, and ``inf`` is
refused by any finite bound.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from typing import Any

from stvision.errors import InputError, UserError

__all__ = [
    "MemoryLimitError",
    "finite",
    "show",
    "integer",
    "arg_float",
    "arg_int",
    "arg_seed",
    "range_text",
    "memory_limit_bytes",
    "check_memory",
    "format_bytes",
    "SEED_MAX",
]

#: largest seed accepted (NumPy's generators take any non-negative integer; OpenCV and the
#: renderer's derived seeds need 32 bits)
SEED_MAX = 2**32 - 1

_DEFAULT_LIMIT = 8 * 2**30


class MemoryLimitError(UserError):
    """The work asked for needs more memory than the limit (estimated before it starts)."""


def range_text(
    lo: float | None, hi: float | None, *, lo_open: bool = False, hi_open: bool = False
) -> str:
    """``"(0, 10000]"``, ``">= 0"``, ``"<= 5"`` or ``""`` for a range."""
    lo, hi = _num_text(lo), _num_text(hi)
    if lo is not None and hi is not None:
        return f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi}"
    return ""


def _num_text(x: float | None) -> str | None:
    if x is None:
        return None
    if isinstance(x, int) or (float(x).is_integer() and abs(x) < 1e7):
        return str(int(x))
    return f"{x:g}"


def _in_range(x: float, lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> bool:
    if lo is not None and not (x > lo if lo_open else x >= lo):
        return False
    if hi is not None and not (x < hi if hi_open else x <= hi):
        return False
    return True


def _want(kind: str, lo: Any, hi: Any, lo_open: bool, hi_open: bool, unit: str) -> str:
    """``"a finite number in (0, 10000] frames/s"``, ``"an integer >= 0"``."""
    rng = range_text(lo, hi, lo_open=lo_open, hi_open=hi_open)
    if rng[:1] in ("(", "["):
        rng = "in " + rng
    return " ".join(p for p in (kind, rng, unit) if p)


def show(value: Any, width: int = 40) -> str:
    """``repr(value)`` shortened to ``width`` characters (a message stays one line)."""
    text = repr(value)
    text = text.replace("\n", "\\n")
    return text if len(text) <= width else text[: width - 3] + "..."


def finite(
    name: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
    err: type[UserError] = InputError,
) -> float:
    """``value`` as a float, checked finite and inside the range.

    Parameters
    ----------
    name : str
        What to call it in the message: an option (``--fps``) or ``file: field``.
    value : object
        A number (``bool`` and strings are refused: a file's ``"12"`` is a typo, not 12).
    lo, hi : float, optional
        Bounds; ``lo_open``/``hi_open`` exclude them.
    unit : str
        Shown after the range.
    err : type
        The :class:`~stvision.errors.UserError` subclass raised.

    Raises
    ------
    UserError
        ``err``: "NAME must be a finite number in (LO, HI] UNIT, got VALUE".
    """
    want = _want("a finite number", lo, hi, lo_open, hi_open, unit)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:
            import numpy as np

            ok = isinstance(value, (np.integer, np.floating))
        except ImportError:  # pragma: no cover - numpy is a dependency
            ok = False
        if not ok:
            raise err(f"{name} must be {want}, got {show(value)}")
    try:
        x = float(value)
    except OverflowError:  # an integer beyond the float range
        raise err(f"{name} must be {want}, got {show(value)}") from None
    if not math.isfinite(x) or not _in_range(x, lo, hi, lo_open, hi_open):
        raise err(f"{name} must be {want}, got {x:g}")
    return x


def integer(
    name: str,
    value: Any,
    lo: int | None = None,
    hi: int | None = None,
    *,
    unit: str = "",
    err: type[UserError] = InputError,
) -> int:
    """``value`` as an int, checked inside ``[lo, hi]``; a float with a fractional part
    (``7.5``), a bool or a string is refused (never truncated)."""
    want = _want("an integer", lo, hi, False, False, unit)
    if isinstance(value, bool):
        raise err(f"{name} must be {want}, got {show(value)}")
    try:
        import numpy as np

        if isinstance(value, np.integer):
            value = int(value)
        elif isinstance(value, np.floating):
            value = float(value)
    except ImportError:  # pragma: no cover
        pass
    if isinstance(value, float):
        if not (math.isfinite(value) and value == int(value)):
            raise err(f"{name} must be {want}, got {show(value)}")
        value = int(value)
    if not isinstance(value, int):
        raise err(f"{name} must be {want}, got {show(value)}")
    if not _in_range(value, lo, hi, False, False):
        raise err(f"{name} must be {want}, got {show(value)}")
    return value


def arg_float(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
) -> Callable[[str], float]:
    """An ``argparse`` ``type=`` function: a finite float inside the range (else a usage
    error naming the option: "argument --fps: must be a finite number in (0, 10000] ...")."""
    want = _want("a finite number", lo, hi, lo_open, hi_open, unit)

    def parse(text: str) -> float:
        try:
            x = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be {want}, got {show(text)}") from None
        if not math.isfinite(x) or not _in_range(x, lo, hi, lo_open, hi_open):
            raise argparse.ArgumentTypeError(f"must be {want}, got {show(text)}")
        return x

    parse.__name__ = "number"
    return parse


def arg_int(
    lo: int | None = None, hi: int | None = None, *, unit: str = ""
) -> Callable[[str], int]:
    """An ``argparse`` ``type=`` function: an integer inside ``[lo, hi]``."""
    want = _want("an integer", lo, hi, False, False, unit)

    def parse(text: str) -> int:
        try:
            x = int(str(text).strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {want}, got {show(text)}") from None
        if not _in_range(x, lo, hi, False, False):
            raise argparse.ArgumentTypeError(f"must be {want}, got {show(text)}")
        return x

    parse.__name__ = "integer"
    return parse


#: ``type=`` of every ``--seed`` option
arg_seed = arg_int(0, SEED_MAX)


def format_bytes(n: float) -> str:
    """``23.8 GB``-style text (powers of 1000, like ``df -H``)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} PB"  # pragma: no cover


def _physical_bytes() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return None


def memory_limit_bytes() -> int:
    """The most memory one run may plan to use.

    ``STVISION_MEMORY_LIMIT_GB`` (a positive number of GB, 1e9 bytes) if set, else half the
    machine's physical memory, at most 8 GiB.

    Raises
    ------
    InputError
        ``STVISION_MEMORY_LIMIT_GB`` is not a positive finite number.
    """
    env = os.environ.get("STVISION_MEMORY_LIMIT_GB")
    if env:
        try:
            gb = float(env)
        except ValueError:
            gb = math.nan
        if not (math.isfinite(gb) and gb > 0):
            raise InputError(f"STVISION_MEMORY_LIMIT_GB must be a positive number, got {env!r}")
        return int(gb * 1e9)
    phys = _physical_bytes()
    return _DEFAULT_LIMIT if phys is None else int(min(_DEFAULT_LIMIT, phys // 2))


def check_memory(what: str, need_bytes: float, *, hint: str = "") -> None:
    """Refuse work estimated to need more than :func:`memory_limit_bytes`.

    Parameters
    ----------
    what : str
        The work, as the user asked for it ("simulate at 1e+07 Hz for 21 s").
    need_bytes : float
        The estimate (may be inf).
    hint : str
        What to change, appended to the message.

    Raises
    ------
    MemoryLimitError
        "WHAT would need about 88.2 GB of memory (limit 8.6 GB; STVISION_MEMORY_LIMIT_GB
        changes it); HINT".
    """
    limit = memory_limit_bytes()
    if not need_bytes <= limit:  # also inf / nan
        need = format_bytes(need_bytes) if math.isfinite(need_bytes) else "unbounded"
        raise MemoryLimitError(
            f"{what} would need about {need} of memory (limit {format_bytes(limit)}; "
            "STVISION_MEMORY_LIMIT_GB changes it)" + (f"; {hint}" if hint else "")
        )
