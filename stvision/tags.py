"""AprilTag families: cells, border, data bit layout and code words.

The one place that knows what a tag of each family looks like. Calibration boards, tag
sheets, the synthetic renderers and the trackers' model fits all take their patterns from
here, so what is printed, rendered and fitted is the same pattern the detector decodes.

Geometry of a tag, in cells
---------------------------
- The detector reports the four corners of a square of :attr:`TagFamily.border_cells`
  cells (``width_at_border`` in the apriltag library); a tag's ``size_mm`` is the edge of
  that square, so one cell is ``size_mm / border_cells``.
- Classic families (``tag36h11``, ``tag36h10``, ``tag25h9``, ``tag16h5``,
  :attr:`TagFamily.outer_border` True): that square is the outer edge of a one-cell black
  border around the data bits, with white paper outside.
- ``tagCircle21h7`` and ``tagStandard41h12`` (reversed border): the square is the outer
  edge of a one-cell *white* ring, inside a one-cell black ring; data bits lie inside the
  white ring and outside the black one.
- The printed pattern (:meth:`TagFamily.cells`) spans :attr:`TagFamily.pattern_cells`
  cells: the border square for classic families, the library's ``total_width`` otherwise.
  Its first cell lies :attr:`TagFamily.offset_cells` cells outside the border square.

Orientation
-----------
``canonical=True`` is the apriltag library's orientation (its ``apriltag_to_image``; Kalibr's
aprilgrids). The default is that pattern rotated 180 degrees, the way OpenCV's
``generateImageMarker`` draws the same codes: the project's tag sheets, synthetic scenes and
model fits use it. Detection and tracking do not depend on a tag's rotation.

Source
------
The code words and bit layout are read from the apriltag library that the detector uses
(the ``libapriltag`` shipped with the ``apriltag`` binding, through :mod:`ctypes`), never
copied into this repository; OpenCV's aruco dictionaries hold the same codes for the classic
families (checked by the tests).
"""

from __future__ import annotations

import ctypes
import ctypes.util
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import numpy as np

from stvision.errors import ConfigError

__all__ = ["FAMILIES", "TagFamily", "family", "tag_cells"]

#: Every AprilTag family the project accepts (targets files, boards, sheets, synthetic scenes).
FAMILIES = ("tag36h11", "tag36h10", "tag25h9", "tag16h5", "tagCircle21h7", "tagStandard41h12")


@dataclass(frozen=True, eq=False)
class TagFamily:
    """One AprilTag family as the apriltag library defines it.

    Attributes
    ----------
    name : str
        Family name (``tag36h11`` ...).
    border_cells : int
        Cells across the square whose corners the detector reports (a tag's ``size_mm``).
    pattern_cells : int
        Cells across the printed pattern (``border_cells`` for classic families).
    outer_border : bool
        True for the classic families: the black border is the pattern's outer edge, with
        white paper outside (what the edge and model fits of :mod:`stvision.track` need).
    bit_xy : ndarray
        ``(nbits, 2)`` int cell ``(x, y)`` of each data bit, most significant bit first,
        relative to the border square's top-left cell (negative: outside it), canonical
        orientation.
    codes : ndarray
        ``(n_ids,)`` uint64 code word of each ID.
    min_hamming : int
        Minimum Hamming distance between two code words.
    """

    name: str
    border_cells: int
    pattern_cells: int
    outer_border: bool
    bit_xy: np.ndarray
    codes: np.ndarray
    min_hamming: int

    @property
    def n_ids(self) -> int:
        """Number of IDs (code words) of the family."""
        return int(self.codes.size)

    @property
    def offset_cells(self) -> int:
        """Cells between the printed pattern's edge and the border square (0: classic)."""
        return (self.pattern_cells - self.border_cells) // 2

    def check_id(self, tag_id: int) -> None:
        """Raise :class:`~stvision.errors.ConfigError` unless ``tag_id`` is an ID of the family."""
        if not 0 <= int(tag_id) < self.n_ids:
            raise ConfigError(f"tag id {tag_id} out of range for {self.name} (0..{self.n_ids - 1})")

    def cells(self, tag_id: int, *, canonical: bool = False) -> np.ndarray:
        """The printed pattern of ``tag_id``: ``(pattern_cells, pattern_cells)`` uint8, 1 = white.

        Rows top to bottom. ``canonical`` selects the library's orientation (see the module
        docstring); the default is rotated 180 degrees from it.

        Raises
        ------
        ConfigError
            If ``tag_id`` is not an ID of the family.
        """
        self.check_id(tag_id)
        n, off, b = self.pattern_cells, self.offset_cells, self.border_cells
        img = np.zeros((n, n), np.uint8)
        if not self.outer_border:  # the white ring just inside the border square's edge
            img[off : off + b, off : off + b] = 1
            img[off + 1 : off + b - 1, off + 1 : off + b - 1] = 0
        code = int(self.codes[int(tag_id)])
        nbits = len(self.bit_xy)
        for i, (x, y) in enumerate(self.bit_xy):
            if (code >> (nbits - 1 - i)) & 1:
                img[y + off, x + off] = 1
        return img if canonical else np.ascontiguousarray(img[::-1, ::-1])


def tag_cells(family_name: str, tag_id: int, *, canonical: bool = False) -> np.ndarray:
    """Shortcut for ``family(family_name).cells(tag_id, canonical=canonical)``."""
    return family(family_name).cells(tag_id, canonical=canonical)


@cache
def family(name: str) -> TagFamily:
    """The :class:`TagFamily` called ``name``.

    Raises
    ------
    ConfigError
        If ``name`` is not one of :data:`FAMILIES`.
    """
    if name not in FAMILIES:
        raise ConfigError(f"unknown AprilTag family {name!r} ({', '.join(FAMILIES)})")
    return _read_family(name)


class _FamilyStruct(ctypes.Structure):
    """``struct apriltag_family`` of the apriltag library (apriltag.h, version 3)."""

    _fields_ = [
        ("ncodes", ctypes.c_uint32),
        ("codes", ctypes.POINTER(ctypes.c_uint64)),
        ("width_at_border", ctypes.c_int),
        ("total_width", ctypes.c_int),
        ("reversed_border", ctypes.c_bool),
        ("nbits", ctypes.c_uint32),
        ("bit_x", ctypes.POINTER(ctypes.c_int32)),  # uint32_t in the header; may be negative
        ("bit_y", ctypes.POINTER(ctypes.c_int32)),
        ("h", ctypes.c_uint32),
        ("name", ctypes.c_char_p),
        ("impl", ctypes.c_void_p),
    ]


@lru_cache(maxsize=1)
def _library() -> ctypes.CDLL:
    """The apriltag C library of the installed ``apriltag`` binding.

    Its shared library next to the binding (or, linked statically, the binding itself), else
    a system ``libapriltag``: the first that defines the families' constructors.
    """
    import apriltag

    here = Path(apriltag.__file__).parent
    files = sorted(p for p in here.iterdir() if "apriltag" in p.name and p.is_file())
    libs = [p for p in files if p.name.startswith("lib")] + [
        p for p in files if not p.name.startswith("lib") and p.suffix in (".so", ".pyd", ".dylib")
    ]
    system = ctypes.util.find_library("apriltag")
    for path in [*map(str, libs), *([system] if system else [])]:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        if hasattr(lib, "tag36h11_create"):
            return lib
    raise ConfigError(f"cannot load the apriltag C library (looked in {here})")


def _read_family(name: str) -> TagFamily:
    lib = _library()
    create = getattr(lib, f"{name}_create")
    destroy = getattr(lib, f"{name}_destroy")
    create.restype = ctypes.POINTER(_FamilyStruct)
    destroy.argtypes = [ctypes.POINTER(_FamilyStruct)]
    ptr = create()
    try:
        s = ptr.contents
        if s.name.decode() != name:
            raise ConfigError(f"the apriltag library returned family {s.name!r} for {name!r}")
        codes = np.ctypeslib.as_array(s.codes, (s.ncodes,)).astype(np.uint64)
        bx = np.ctypeslib.as_array(s.bit_x, (s.nbits,)).astype(np.int64)
        by = np.ctypeslib.as_array(s.bit_y, (s.nbits,)).astype(np.int64)
        wab, total, reversed_border, h = s.width_at_border, s.total_width, s.reversed_border, s.h
    finally:
        destroy(ptr)
    outer = not reversed_border
    pattern = wab if outer else total
    bit_xy = np.stack([bx, by], axis=1)
    bit_xy.setflags(write=False)
    codes.setflags(write=False)
    return TagFamily(name, int(wab), int(pattern), outer, bit_xy, codes, int(h))
