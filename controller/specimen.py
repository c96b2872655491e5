"""Specimens: n-storey shear frames, their specimen files, modes and mismatch.

A specimen is a shear frame on the table: floors bottom to top, each with its mass ``m_i``,
the stiffness ``k_i`` and viscous damping ``c_i`` of the storey below it (storey 1 joins the
table to floor 1). Fixed-base equations of motion (floor displacements ``x`` relative to the
table, ``u_g`` the table's displacement)::

    M x'' + C x' + K x = -M 1 u_g''

with ``M = diag(m)`` and ``K``, ``C`` the tridiagonal storey matrices. The base shear the
frame exerts on the table is ``F_b = sum_i m_i d_i''`` (absolute floor accelerations,
eq. 1 of the paper).

Specimen file (YAML, SI units, floors bottom to top)::

    name: my-frame
    floors:
      - {mass_kg: 150, stiffness_N_m: 139.5E+3, damping_N_s_m: 296}
      - {mass_kg: 150, stiffness_N_m: 139.5e3, damping_ratio: 0.02}

Each storey's damping is either a dashpot ``damping_N_s_m`` or a ratio ``damping_ratio``
``zeta_i``, meaning stiffness-proportional damping ``c_i = 2 zeta_i k_i / w_1`` with ``w_1``
the frame's first (undamped, fixed-base) circular frequency: when every storey gives the same
ratio, the first mode's damping ratio is exactly ``zeta`` (and mode ``j`` has ``zeta w_j /
w_1``). Numbers such as ``139.5e3`` or ``1e5`` are read as numbers (YAML 1.1, which PyYAML
implements, would read them as strings). A bad file raises :class:`SpecimenError` naming the
file and the field.

References
----------
A. K. Chopra, *Dynamics of Structures*, 4th ed., Prentice Hall, 2012, ch. 9-11 (shear
buildings, classical damping, modal analysis).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from stvision.errors import ConfigError
from stvision.validate import finite, show

__all__ = [
    "FLOOR_KEYS",
    "ShearFrame",
    "SpecimenError",
    "floor_names",
    "load_specimen",
    "parse_specimen",
    "specimen_family",
    "two_storey",
]

#: Keys of one floor in a specimen file.
FLOOR_KEYS = ("mass_kg", "stiffness_N_m", "damping_N_s_m", "damping_ratio")


class SpecimenError(ConfigError):
    """A specimen file or specimen description has a bad key or value."""


def floor_names(n: int) -> tuple[str, ...]:
    """The target names of ``n`` floors: ``floor1`` ... ``floorN`` (bottom to top)."""
    return tuple(f"floor{i + 1}" for i in range(n))


@dataclass(frozen=True, slots=True)
class ShearFrame:
    """An n-storey shear frame (SI units; floors bottom to top).

    Attributes
    ----------
    masses_kg, stiffness_N_m, damping_N_s_m : tuple of float
        Floor masses and the stiffness and damping of the storey below each floor.
    name : str
        A label (the specimen file's ``name``).
    """

    masses_kg: tuple[float, ...]
    stiffness_N_m: tuple[float, ...]
    damping_N_s_m: tuple[float, ...]
    name: str = "frame"

    def __post_init__(self) -> None:
        n = len(self.masses_kg)
        if n < 1 or len(self.stiffness_N_m) != n or len(self.damping_N_s_m) != n:
            raise SpecimenError(
                f"specimen {self.name!r}: masses, stiffnesses and dampings must be given for "
                f"the same (>= 1) number of floors"
            )
        for i in range(n):
            m, k, c = self.masses_kg[i], self.stiffness_N_m[i], self.damping_N_s_m[i]
            if not (math.isfinite(m) and m > 0 and math.isfinite(k) and k > 0):
                raise SpecimenError(
                    f"specimen {self.name!r}: floor {i + 1}: mass and stiffness > 0"
                )
            if not (math.isfinite(c) and c >= 0):
                raise SpecimenError(f"specimen {self.name!r}: floor {i + 1}: damping >= 0")

    @property
    def n_floors(self) -> int:
        return len(self.masses_kg)

    @property
    def total_mass_kg(self) -> float:
        return float(sum(self.masses_kg))

    def scaled(
        self, mass_factor: float = 1.0, stiffness_factor: float = 1.0, damping_factor: float = 1.0
    ) -> ShearFrame:
        """The frame with every mass, stiffness and damping coefficient multiplied."""
        return ShearFrame(
            tuple(m * mass_factor for m in self.masses_kg),
            tuple(k * stiffness_factor for k in self.stiffness_N_m),
            tuple(c * damping_factor for c in self.damping_N_s_m),
            self.name,
        )

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fixed-base ``M``, ``C``, ``K`` (n x n)."""
        n = self.n_floors
        m = np.diag(np.asarray(self.masses_kg, float))
        return m, _storey_matrix(self.damping_N_s_m, n), _storey_matrix(self.stiffness_N_m, n)

    def modes_hz(self) -> np.ndarray:
        """Undamped natural frequencies of the fixed-base frame, Hz (ascending)."""
        m, _, k = self.matrices()
        w2 = scipy.linalg.eigh(k, m, eigvals_only=True)
        return np.sqrt(np.maximum(w2, 0.0)) / (2 * np.pi)

    def damping_ratios(self) -> np.ndarray:
        """Damping ratio of each fixed-base mode (from the damped eigenvalues, ascending)."""
        m, c, k = self.matrices()
        n = self.n_floors
        a = np.zeros((2 * n, 2 * n))
        a[:n, n:] = np.eye(n)
        a[n:, :n] = -np.linalg.solve(m, k)
        a[n:, n:] = -np.linalg.solve(m, c)
        lam = np.linalg.eigvals(a)
        lam = lam[lam.imag > 0] if np.any(lam.imag > 0) else lam
        lam = lam[np.argsort(np.abs(lam))]
        return -lam.real / np.abs(lam)

    def describe(self) -> str:
        """One line: name, floors, total mass, first modes and damping."""
        f = self.modes_hz()
        z = self.damping_ratios()
        modes = ", ".join(f"{fi:.2f} Hz" for fi in f[:3])
        return (
            f"{self.name}: {self.n_floors} floor(s), {self.total_mass_kg:g} kg, modes {modes}"
            + (" ..." if f.size > 3 else "")
            + (f", first-mode damping {100 * z[0]:.2g} %" if z.size else "")
        )


def _storey_matrix(values: tuple[float, ...], n: int) -> np.ndarray:
    """Tridiagonal matrix of storey springs/dashpots ``values`` (storey i below floor i)."""
    out = np.zeros((n, n))
    for i, v in enumerate(values):
        out[i, i] += v
        if i > 0:
            out[i - 1, i - 1] += v
            out[i - 1, i] -= v
            out[i, i - 1] -= v
    return out


def first_mode_rad_s(masses_kg: tuple[float, ...], stiffness_N_m: tuple[float, ...]) -> float:
    """First undamped fixed-base circular frequency of the frame."""
    n = len(masses_kg)
    k = _storey_matrix(stiffness_N_m, n)
    w2 = scipy.linalg.eigh(k, np.diag(masses_kg), eigvals_only=True)
    return float(math.sqrt(w2[0]))


def from_ratios(
    masses_kg: tuple[float, ...],
    stiffness_N_m: tuple[float, ...],
    damping_ratio: float | tuple[float, ...],
    name: str = "frame",
) -> ShearFrame:
    """A frame with stiffness-proportional damping: ``c_i = 2 zeta_i k_i / w_1``."""
    n = len(masses_kg)
    z = (damping_ratio,) * n if isinstance(damping_ratio, int | float) else tuple(damping_ratio)
    w1 = first_mode_rad_s(tuple(masses_kg), tuple(stiffness_N_m))
    c = tuple(2 * zi * ki / w1 for zi, ki in zip(z, stiffness_N_m, strict=True))
    return ShearFrame(tuple(masses_kg), tuple(stiffness_N_m), c, name)


def two_storey() -> ShearFrame:
    """The built-in ``two-storey`` specimen: 150 + 150 kg, 139.5 kN/m per storey, 296 N s/m
    (stiffness-proportional, 2 % in the first mode): modes 3.00 and 7.85 Hz."""
    return ShearFrame((150.0, 150.0), (139.5e3, 139.5e3), (296.0, 296.0), "two-storey")


def design_frame(
    n: int,
    first_mode_hz: float,
    damping_ratio: float,
    total_mass_kg: float,
    rng: np.random.Generator,
    name: str,
) -> ShearFrame:
    """A random n-storey frame with the given first mode, first-mode damping and mass.

    Floor masses: ``total_mass_kg`` split in random shares (0.7-1.3 of equal); storey
    stiffnesses decreasing upward (``k_i ~ (n - i + 1)/n``, each x a random 0.7-1.3), scaled
    so that the first mode is ``first_mode_hz``; stiffness-proportional damping with
    ``damping_ratio`` in the first mode.
    """
    share = rng.uniform(0.7, 1.3, n)
    masses = tuple(float(v) for v in total_mass_kg * share / share.sum())
    prof = np.array([(n - i) / n for i in range(n)]) * rng.uniform(0.7, 1.3, n)
    w1 = first_mode_rad_s(masses, tuple(float(v) for v in prof))
    k = prof * (2 * math.pi * first_mode_hz / w1) ** 2
    return from_ratios(masses, tuple(float(v) for v in k), damping_ratio, name)


def specimen_family(count: int = 10, seed: int = 17) -> list[ShearFrame]:
    """A seeded family of frames spanning 1-5 storeys, first modes 1.5-16 Hz and first-mode
    damping 0.3-10 %.

    The first four are the corners of (first mode, damping) -- (1.5 Hz, 0.3 %), (16 Hz,
    0.3 %), (1.5 Hz, 10 %), (16 Hz, 10 %) -- with 1, 5, 5 and 1 storeys; the others are a
    Latin hypercube over log first mode, log damping and the number of storeys. Total masses
    150-450 kg (uniform). Names ``fam<i>-<n>s-<f1>Hz-<zeta>pc``.
    """
    rng = np.random.default_rng(seed)
    corners = [(1, 1.5, 0.003), (5, 16.0, 0.003), (5, 1.5, 0.10), (1, 16.0, 0.10)]
    m = max(0, count - len(corners))
    cells = (np.arange(m)[None, :] + rng.uniform(0, 1, (3, m))) / max(m, 1)
    for row in cells:
        rng.shuffle(row)
    lf = math.log(1.5) + cells[0] * (math.log(16.0) - math.log(1.5))
    lz = math.log(0.003) + cells[1] * (math.log(0.10) - math.log(0.003))
    ns = 1 + np.floor(cells[2] * 5).astype(int)
    drawn = [(int(ns[i]), float(math.exp(lf[i])), float(math.exp(lz[i]))) for i in range(m)]
    out = []
    for i, (n, f1, z) in enumerate((corners + drawn)[:count]):
        mass = float(rng.uniform(150.0, 450.0))
        name = f"fam{i}-{n}s-{f1:.3g}Hz-{100 * z:.2g}pc"
        out.append(design_frame(n, f1, z, mass, rng, name))
    return out


# --- the specimen file --------------------------------------------------------------------

_FLOAT_12 = re.compile(r"^[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?$")


def _yaml_loader() -> Any:
    """A safe YAML loader that also reads YAML 1.2 floats (``139.5e3``, ``1e5``) as floats."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))
    return Loader


#: Bounds of a specimen file's values (a number beyond them is a typo or a unit error).
MAX_FLOORS = 50
MAX_MASS_KG = 1e6
MAX_STIFFNESS_N_M = 1e12
MAX_DAMPING_N_S_M = 1e10


def _number(src: str, field: str, value: Any, lo: float, hi: float, lo_open: bool) -> float:
    """``value`` as a finite float in the range, else a SpecimenError naming the field."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SpecimenError(f"{src}: {field}: expected a number, got {show(value)}")
    return finite(f"{src}: {field}", value, lo, hi, lo_open=lo_open, err=SpecimenError)


def _floor(src: str, i: int, item: Any) -> tuple[float, float, float | None, float | None]:
    """``(mass, stiffness, damping or None, ratio or None)`` of floor ``i`` (0-based)."""
    where = f"floors[{i}]"
    if not isinstance(item, dict):
        raise SpecimenError(f"{src}: {where}: expected a mapping of {', '.join(FLOOR_KEYS)}")
    unknown = sorted(set(map(str, item)) - set(FLOOR_KEYS))
    if unknown:
        raise SpecimenError(
            f"{src}: {where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(FLOOR_KEYS)})"
        )
    for key in ("mass_kg", "stiffness_N_m"):
        if key not in item:
            raise SpecimenError(f"{src}: {where}.{key}: missing")
    m = _number(src, f"{where}.mass_kg", item["mass_kg"], 0, MAX_MASS_KG, True)
    k = _number(src, f"{where}.stiffness_N_m", item["stiffness_N_m"], 0, MAX_STIFFNESS_N_M, True)
    has_c, has_z = "damping_N_s_m" in item, "damping_ratio" in item
    if has_c == has_z:
        raise SpecimenError(f"{src}: {where}: give exactly one of damping_N_s_m and damping_ratio")
    if has_c:
        c = _number(
            src, f"{where}.damping_N_s_m", item["damping_N_s_m"], 0, MAX_DAMPING_N_S_M, False
        )
        return m, k, c, None
    z = _number(src, f"{where}.damping_ratio", item["damping_ratio"], 0, 0.99, False)
    return m, k, None, z


def parse_specimen(doc: Any, source: str = "specimen", default_name: str = "frame") -> ShearFrame:
    """A :class:`ShearFrame` from a parsed specimen document (see the module docstring).

    Raises
    ------
    SpecimenError
        Naming ``source`` and the field, for a missing, unknown or bad key or value.
    """
    if not isinstance(doc, dict):
        raise SpecimenError(f"{source}: expected a mapping with 'floors' (and 'name')")
    unknown = sorted(set(map(str, doc)) - {"name", "floors"})
    if unknown:
        raise SpecimenError(f"{source}: unknown key(s) {', '.join(unknown)} (known: name, floors)")
    name = doc.get("name", default_name)
    if not isinstance(name, str | int | float) or isinstance(name, bool) or str(name) == "":
        raise SpecimenError(f"{source}: name: expected a text, got {name!r}")
    floors = doc.get("floors")
    if not isinstance(floors, list) or not floors:
        raise SpecimenError(f"{source}: floors: expected a non-empty list of floors")
    if len(floors) > MAX_FLOORS:
        raise SpecimenError(f"{source}: floors: at most {MAX_FLOORS} floors, got {len(floors)}")
    rows = [_floor(source, i, item) for i, item in enumerate(floors)]
    masses = tuple(r[0] for r in rows)
    stiff = tuple(r[1] for r in rows)
    w1 = first_mode_rad_s(masses, stiff)
    damp = tuple(r[2] if r[2] is not None else 2 * r[3] * r[1] / w1 for r in rows)
    return ShearFrame(masses, stiff, damp, str(name))


def load_specimen(path: str | Path) -> ShearFrame:
    """Read a specimen file (YAML; see the module docstring).

    Raises
    ------
    SpecimenError
        If the file is missing, is not YAML, or has a bad field (named in the message).
    """
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SpecimenError(f"--specimen {p}: cannot read ({exc.strerror or exc})") from None
    try:
        doc = yaml.load(text, Loader=_yaml_loader())  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise SpecimenError(f"{p}: not valid YAML{where}") from None
    return parse_specimen(doc, str(p), p.stem)
