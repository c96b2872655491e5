"""Result CSV sink (``stvision extract -o``): one row per frame and target.

Columns (:data:`stvision.records.RESULT_COLUMNS`)::

    frame,time_s,target,x_mm,y_mm,vx_mm_s,vy_mm_s,ax_mm_s2,ay_mm_s2,valid

- ``x_mm, y_mm``: displacement in the reference plane relative to the target's rest
  position (frame 0 or the rest window), x toward image-right, y toward image-up.
- ``vx..ay``: velocity and acceleration from the state estimator; an empty cell where they
  are not estimated (never a made-up number). Every non-finite number is an empty cell.
- ``valid``: 1 when the state is valid: measured, or bridged by the estimator within its
  coast time, and consistent with the data (each axis passed the estimator's self-checks,
  or is its measured positions); else 0. Without the estimator: tracked.
- With ``std=True`` (``stvision extract --std``) the columns :data:`STD_COLUMNS` follow
  ``valid``: the standard deviations of ``x_mm .. ay_mm_s2`` (the same as the MCAP
  recording's), an empty cell where not known.
- ``target``: the name from the targets file, quoted (RFC 4180) when it holds a comma or
  a quote.
- Rows follow the targets file's order within a frame. The reference target is included
  by default (like ``truth.csv``): its displacement should stay near 0 and so checks the
  camera's stability; the pipeline can leave it out.

Rows are written as they arrive (to a temporary file in the same folder) and flushed every
``flush_every`` frames; ``close`` fsyncs and renames it into place (:mod:`stvision.outputs`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from stvision.outputs import AtomicFile
from stvision.records import RESULT_COLUMNS, Feedback, Observation

__all__ = ["CsvSink", "COLUMNS", "STD_COLUMNS", "read_result_csv", "csv_field"]

COLUMNS = RESULT_COLUMNS
#: The optional standard-deviation columns, in the order of :attr:`State.std`.
STD_COLUMNS = (
    "x_std_mm",
    "y_std_mm",
    "vx_std_mm_s",
    "vy_std_mm_s",
    "ax_std_mm_s2",
    "ay_std_mm_s2",
)
_STD_FORMATS = (".4g",) * 6  # four significant digits


def csv_field(text: str) -> str:
    """``text`` as one CSV field (RFC 4180): quoted, with doubled quotes, when it holds a
    comma, a quote or a line break; as it is otherwise (so :func:`read_result_csv` and any
    CSV reader read back the same string)."""
    if any(c in text for c in ',"\r\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


def _num(x: float, fmt: str) -> str:
    x = float(x)
    return format(x, fmt) if math.isfinite(x) else ""


def _std_cells(std: object) -> str:
    """``,x_std,...`` of a state's six standard deviations (empty cells where unknown)."""
    v = np.asarray(std if std is not None else (), dtype=float).reshape(-1)
    return "".join("," + (_num(v[i], f) if i < v.size else "") for i, f in enumerate(_STD_FORMATS))


class CsvSink:
    """Write result rows (see module docstring).

    Parameters
    ----------
    path : str or Path
        Output CSV (parent folders are created). Written to a temporary name in the same
        folder and renamed over ``path`` by :meth:`close`; :meth:`abort` (or a failed
        write) removes it and leaves an earlier file untouched.
    target_names : sequence of str, optional
        Targets to write, in this order; None: every state of each feedback, in its order.
    flush_every : int
        Flush to the OS every this many frames.
    std : bool
        Also write the standard-deviation columns :data:`STD_COLUMNS`.
    """

    #: The result CSV holds states only.
    wants_observations = False

    def __init__(
        self,
        path: str | os.PathLike[str],
        target_names: Sequence[str] | None = None,
        *,
        flush_every: int = 100,
        std: bool = False,
    ) -> None:
        self.path = Path(path)
        # written under a temporary name, renamed into place by close() (stvision.outputs)
        self._f: AtomicFile | None = AtomicFile(self.path, "w", newline="", encoding="utf-8")
        self.std = bool(std)
        self._f.write(",".join(COLUMNS + (STD_COLUMNS if self.std else ())) + "\n")
        self.names = list(target_names) if target_names is not None else None
        self.flush_every = max(1, int(flush_every))
        self.rows = 0
        self._frames = 0

    def write(
        self, feedback: Feedback, observations: Mapping[str, Observation] | None = None
    ) -> None:
        """Write one frame's rows (``observations`` is not used)."""
        if self._f is None:
            raise ValueError("CsvSink is closed")
        names = self.names if self.names is not None else list(feedback.states)
        lines = []
        for name in names:
            s = feedback.states.get(name)
            if s is None:
                continue
            t = s.t_s if math.isfinite(s.t_s) else feedback.t_s
            lines.append(
                f"{int(s.frame)},{_num(t, '.6f')},{csv_field(name)},{_num(s.x_mm, '.6f')},"
                f"{_num(s.y_mm, '.6f')},{_num(s.vx_mm_s, '.5f')},{_num(s.vy_mm_s, '.5f')},"
                f"{_num(s.ax_mm_s2, '.4f')},{_num(s.ay_mm_s2, '.4f')},{1 if s.valid else 0}"
                + (_std_cells(s.std) if self.std else "")
                + "\n"
            )
        self._f.write("".join(lines))
        self.rows += len(lines)
        self._frames += 1
        if self._frames % self.flush_every == 0:
            self._f.flush()

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        """Flush, fsync and rename the file into place; idempotent.

        Raises
        ------
        OutputError
            It could not be written whole (the temporary is removed, an earlier file kept).
        """
        if self._f is not None:
            f, self._f = self._f, None
            f.commit()

    def abort(self) -> None:
        """Discard what was written (an earlier file at ``path`` is untouched)."""
        if self._f is not None:
            f, self._f = self._f, None
            f.abort()

    def __enter__(self) -> CsvSink:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def read_result_csv(path: str | os.PathLike[str]) -> dict[str, dict[str, np.ndarray]]:
    """Read a result (or truth) CSV into ``{target: {column: array}}``, rows in file order.

    Empty cells become NaN; ``frame`` and ``valid`` are integer arrays.
    """
    import csv

    data: dict[str, dict[str, list]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        cols = [c for c in (reader.fieldnames or []) if c != "target"]
        for row in reader:
            d = data.setdefault(row["target"], {c: [] for c in cols})
            for c in cols:
                v = row.get(c, "")
                d[c].append(float(v) if v not in ("", None) else math.nan)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name, d in data.items():
        out[name] = {}
        for c, v in d.items():
            a = np.asarray(v, dtype=np.float64)
            if c in ("frame", "valid", "seq") and np.all(np.isfinite(a)):
                a = a.astype(np.int64)
            out[name][c] = a
    return out
