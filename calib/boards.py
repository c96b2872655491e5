"""Calibration boards: YAML definitions, object points and exact printable rendering.

Three kinds::

    {kind: checkerboard, inner_corners: [9, 6], square_mm: 30}
    {kind: charuco, squares: [cols, rows], square_mm: 40, marker_mm: 30, dictionary: DICT_5X5_100}
    {kind: aprilgrid, tags: [cols, rows], tag_mm: 60, spacing: 0.3, family: tag36h11}

Frames
------
- *Print frame*: millimetres on the paper, ``x`` to the right, ``y`` down, origin at the
  paper's top-left corner (the board's white quiet zone included).
- *Board frame*: the frame of the object points, ``x`` right, ``y`` down, ``z = 0`` on the
  board (``z`` into the board, right-handed). It is the print frame shifted by
  :attr:`Board.origin_mm`:
  - checkerboard: origin at the top-left *inner* corner; point ``j * cols + i`` is inner corner
    ``(i, j)`` (OpenCV's ``findChessboardCorners`` order), the top-left square is black;
  - charuco: OpenCV's ``CharucoBoard`` frame (origin at the board's outer top-left corner);
    point ids are OpenCV's ChArUco corner ids;
  - aprilgrid (Kalibr's layout): tag ``id = r * cols + c`` with ``r`` counted from the
    *bottom* row and ``c`` from the left; black squares of side ``spacing * tag_mm`` sit at
    every gap crossing; the origin is the top-left corner of the top-left tag. Point id
    ``4 * tag_id + k``, ``k`` = bottom-left, bottom-right, top-right, top-left corner of the
    tag's black square as printed (the order the ``apriltag`` binding reports). Tags are printed
    in the canonical AprilTag orientation (``canonical=True`` of :mod:`stvision.tags`: OpenCV's
    ``generateImageMarker`` output rotated 180 degrees), as Kalibr prints them, so that the
    binding's corner order names the printed corners. Only families whose black border is the
    tag's outer edge fit the grid (the black squares at the gap crossings touch the tags'
    corners): ``tag36h11``, ``tag36h10``, ``tag25h9``, ``tag16h5``.

Rendering is exact: each board is a list of axis-aligned black/white rectangles in the print
frame, rasterised by exact pixel-area coverage (no staircase, any resolution), so a printed
board at ``dpi`` has its edges exactly where the object points say.

(About 660 lines: the four board kinds share one parser, one rectangle rasteriser and one
set of object points; split by kind they would repeat the file format's checks.)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stvision import tags
from stvision.errors import ConfigError, InputError
from stvision.validate import check_memory, finite, integer

__all__ = [
    "Board",
    "Checkerboard",
    "CharucoBoard",
    "AprilGrid",
    "APRILGRID_FAMILIES",
    "load_board",
    "parse_board",
    "rasterize",
    "cells_rects",
    "tag_rects",
]

log = logging.getLogger(__name__)

#: AprilTag families an :class:`AprilGrid` can use (black border = the tag's outer edge).
APRILGRID_FAMILIES = tuple(f for f in tags.FAMILIES if tags.family(f).outer_border)

# (x0, y0, x1, y1, value) in print-frame mm; value 0 = black, 255 = white
Rect = tuple[float, float, float, float, float]

_BAND_BYTES = 64 * 2**20  # rasterise in bands of rows of about this size
#: most squares, tags or corners along one side of a board
MAX_PER_SIDE = 500
#: largest square, tag or marker edge and margin, mm
MAX_MM = 10_000.0


def rasterize(
    rects: list[Rect],
    width_mm: float,
    height_mm: float,
    px_per_mm: float,
    x0_mm: float = 0.0,
    y0_mm: float = 0.0,
    shape: tuple[int, int] | None = None,
    paper: float = 255.0,
) -> np.ndarray:
    """Rasterise rectangles painted in order on white paper, with exact area coverage.

    Pixel ``(col, row)`` covers ``[x0 + col / s, x0 + (col + 1) / s]`` mm horizontally
    (``s = px_per_mm``), likewise vertically; its value is the area-weighted mean of the paint.

    Parameters
    ----------
    rects : list of (x0, y0, x1, y1, value)
        Rectangles in print-frame mm, painted in order (later ones on top).
    width_mm, height_mm : float
        Extent to rasterise (ignored if ``shape`` is given).
    px_per_mm : float
        Resolution.
    x0_mm, y0_mm : float
        Print-frame position of the top-left corner of pixel (0, 0).
    shape : (rows, cols), optional
        Output shape; default ``round(size * px_per_mm)``.
    paper : float
        Value of the unpainted paper.

    Returns
    -------
    ndarray
        float32 image.
    """
    if not (math.isfinite(px_per_mm) and px_per_mm > 0):
        raise ConfigError(f"the resolution must be finite and > 0 px/mm, got {px_per_mm}")
    if shape is None:
        size = (height_mm * px_per_mm, width_mm * px_per_mm)
        if not all(math.isfinite(v) and 0 < v < 1e12 for v in size):
            raise ConfigError(
                f"cannot render {width_mm:g} x {height_mm:g} mm at {px_per_mm:g} px/mm"
            )
        shape = (max(1, int(round(size[0]))), max(1, int(round(size[1]))))
    rows, cols = shape
    xs = np.unique(np.array([paper_edge for r in rects for paper_edge in (r[0], r[2])]))
    ys = np.unique(np.array([paper_edge for r in rects for paper_edge in (r[1], r[3])]))
    # paint on the cell grid defined by all rectangle edges (+ paper outside)
    xs = np.concatenate([[-1e9], xs, [1e9]])
    ys = np.concatenate([[-1e9], ys, [1e9]])
    band = int(min(rows, max(1, _BAND_BYTES // (8 * (cols + ys.size)))))
    # the float32 image and the 8-bit copy callers make, the weights, one band
    need = 5.0 * rows * cols + 8.0 * cols * (xs.size + ys.size)
    need += 8.0 * band * (ys.size + cols) + 8.0 * xs.size * ys.size
    check_memory(
        f"rendering a {cols} x {rows} px image",
        need,
        hint="use a lower --dpi or a smaller size",
    )
    cells = np.full((ys.size - 1, xs.size - 1), paper, dtype=np.float64)
    for x0, y0, x1, y1, value in rects:
        c0, c1 = np.searchsorted(xs, [x0, x1])
        r0, r1 = np.searchsorted(ys, [y0, y1])
        cells[r0:r1, c0:c1] = value

    def weights(edges: np.ndarray, p: np.ndarray, start: float) -> np.ndarray:
        # overlap length (in pixels) of pixel p with cell c
        p0 = start * px_per_mm + p[:, None]
        e = edges * px_per_mm
        lo = np.maximum(p0, e[None, :-1])
        hi = np.minimum(p0 + 1.0, e[None, 1:])
        return np.clip(hi - lo, 0.0, None)

    # in bands of rows, so that the memory used is the image's (float32) and one band's
    cx = cells @ weights(xs, np.arange(cols), x0_mm).T  # (cells rows, cols)
    out = np.empty((rows, cols), dtype=np.float32)
    for r0 in range(0, rows, band):
        r1 = min(rows, r0 + band)
        out[r0:r1] = weights(ys, np.arange(r0, r1), y0_mm) @ cx
    return out


def cells_rects(cells: np.ndarray, x0: float, y0: float, size: float) -> list[Rect]:
    """A black square of edge ``size`` (top-left at ``(x0, y0)``) with the white ``cells``.

    ``cells`` is ``(n, n)``, 1 = white (a marker's pattern incl. its border).
    """
    n = cells.shape[0]
    b = size / n
    rects: list[Rect] = [(x0, y0, x0 + size, y0 + size, 0.0)]
    for i, j in zip(*np.nonzero(cells), strict=True):
        rects.append((x0 + j * b, y0 + i * b, x0 + (j + 1) * b, y0 + (i + 1) * b, 255.0))
    return rects


def tag_rects(
    family: str, tag_id: int, x0: float, y0: float, size_mm: float, *, canonical: bool = False
) -> list[Rect]:
    """Rectangles printing an AprilTag whose border square (edge ``size_mm``) is at ``(x0, y0)``.

    The pattern of :func:`stvision.tags.tag_cells`; for families with data bits outside the
    border square it extends :attr:`~stvision.tags.TagFamily.offset_cells` cells beyond it.

    Raises
    ------
    ConfigError
        For an unknown family or an ID out of range.
    """
    fam = tags.family(family)
    cells = fam.cells(tag_id, canonical=canonical)
    if fam.outer_border:
        return cells_rects(cells, x0, y0, size_mm)
    ext = fam.offset_cells * size_mm / fam.border_cells
    return cells_rects(cells, x0 - ext, y0 - ext, size_mm + 2 * ext)


@dataclass(frozen=True)
class Board:
    """Base class of calibration boards.

    Attributes
    ----------
    margin_mm : float
        White quiet zone around the pattern on the printout.
    """

    margin_mm: float = field(default=-1.0, kw_only=True)

    kind = "board"

    # each kind implements these
    @property
    def pattern_size_mm(self) -> tuple[float, float]:
        """``(width, height)`` of the pattern without margin."""
        raise NotImplementedError

    def _pattern_rects(self) -> list[Rect]:
        """Black/white rectangles of the pattern, pattern's top-left at (0, 0)."""
        raise NotImplementedError

    def object_points(self) -> tuple[np.ndarray, np.ndarray]:
        """All points of the board: ``(ids (N,) int, points (N, 3) float64 mm, board frame)``."""
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        """The YAML definition."""
        raise NotImplementedError

    @property
    def _pattern_origin_mm(self) -> tuple[float, float]:
        """Board-frame origin in pattern coordinates."""
        raise NotImplementedError

    @property
    def min_corners(self) -> int:
        """Fewest points a usable (partial) view must have."""
        return 8

    @property
    def margin(self) -> float:
        """Effective margin in mm (default: one pattern unit, at least 5 mm)."""
        if self.margin_mm >= 0:
            return float(self.margin_mm)
        return float(max(5.0, self._default_margin()))

    def _default_margin(self) -> float:
        return 10.0

    @property
    def size_mm(self) -> tuple[float, float]:
        """``(width, height)`` of the printout including the margin."""
        w, h = self.pattern_size_mm
        return (w + 2 * self.margin, h + 2 * self.margin)

    @property
    def origin_mm(self) -> tuple[float, float]:
        """Print-frame position of the board frame's origin."""
        ox, oy = self._pattern_origin_mm
        return (ox + self.margin, oy + self.margin)

    def rects(self) -> list[Rect]:
        """Rectangles in the print frame (pattern shifted by the margin)."""
        m = self.margin
        return [(x0 + m, y0 + m, x1 + m, y1 + m, v) for x0, y0, x1, y1, v in self._pattern_rects()]

    def points_print_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Object points in the print frame: ``(ids, (N, 2) mm)``."""
        ids, pts = self.object_points()
        return ids, pts[:, :2] + np.asarray(self.origin_mm)

    def render(self, dpi: float = 300.0) -> np.ndarray:
        """The printable image (uint8, white paper) at its exact physical size.

        Pixel ``(col, row)`` covers print-frame mm ``[col, col + 1] * 25.4 / dpi`` (likewise
        rows); the image is ``round(size_mm * dpi / 25.4)`` pixels, so its physical size
        matches :attr:`size_mm` to within half a pixel per side.
        """
        dpi = finite("--dpi", dpi, 0, 10_000, lo_open=True, err=ConfigError)
        w, h = self.size_mm
        img = rasterize(self.rects(), w, h, dpi / 25.4)
        np.rint(img, out=img)
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8)

    def describe(self) -> str:
        """One line: kind, layout and physical size."""
        w, h = self.size_mm
        return f"{self.kind} {self._layout_text()}, printed size {w:.1f} x {h:.1f} mm"

    def _layout_text(self) -> str:
        return ""


def _check_pair(key: str, value: Any, lo: int) -> tuple[int, int]:
    """``[cols, rows]``: two integers in ``lo .. MAX_PER_SIDE`` (never truncated)."""
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ConfigError(f"'{key}' must be a list [cols, rows], got {value!r}")
    return (
        integer(f"'{key}' cols", value[0], lo, MAX_PER_SIDE, err=ConfigError),
        integer(f"'{key}' rows", value[1], lo, MAX_PER_SIDE, err=ConfigError),
    )


def _check_mm(key: str, value: Any) -> float:
    return finite(key, value, 0, MAX_MM, lo_open=True, unit="mm", err=ConfigError)


def _check_margin(board: Board) -> None:
    m = board.margin_mm
    if not (isinstance(m, (int, float)) and not isinstance(m, bool) and m == -1.0):
        m = finite("margin_mm", m, 0, MAX_MM, unit="mm", err=ConfigError)  # -1: the default
    object.__setattr__(board, "margin_mm", float(m))


@dataclass(frozen=True)
class Checkerboard(Board):
    """A chessboard of ``(cols + 1) x (rows + 1)`` squares; ``inner_corners = (cols, rows)``."""

    inner_corners: tuple[int, int] = (9, 6)
    square_mm: float = 30.0

    kind = "checkerboard"

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "inner_corners", _check_pair("inner_corners", self.inner_corners, 2)
        )
        object.__setattr__(self, "square_mm", _check_mm("square_mm", self.square_mm))
        _check_margin(self)

    def _default_margin(self) -> float:
        return self.square_mm

    @property
    def pattern_size_mm(self) -> tuple[float, float]:
        c, r = self.inner_corners
        return ((c + 1) * self.square_mm, (r + 1) * self.square_mm)

    @property
    def _pattern_origin_mm(self) -> tuple[float, float]:
        return (self.square_mm, self.square_mm)

    def _pattern_rects(self) -> list[Rect]:
        c, r = self.inner_corners
        s = self.square_mm
        return [
            (i * s, j * s, (i + 1) * s, (j + 1) * s, 0.0)
            for j in range(r + 1)
            for i in range(c + 1)
            if (i + j) % 2 == 0
        ]

    def object_points(self) -> tuple[np.ndarray, np.ndarray]:
        c, r = self.inner_corners
        jj, ii = np.mgrid[0:r, 0:c]
        pts = np.stack(
            [ii.ravel() * self.square_mm, jj.ravel() * self.square_mm, np.zeros(c * r)], axis=1
        )
        return np.arange(c * r), pts.astype(np.float64)

    @property
    def min_corners(self) -> int:
        c, r = self.inner_corners
        return c * r

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "inner_corners": list(self.inner_corners),
            "square_mm": float(self.square_mm),
        }

    def _layout_text(self) -> str:
        c, r = self.inner_corners
        return f"{c}x{r} inner corners, {self.square_mm:g} mm squares"


@dataclass(frozen=True)
class CharucoBoard(Board):
    """OpenCV ChArUco board: ``squares = (cols, rows)`` chessboard squares with markers."""

    squares: tuple[int, int] = (8, 6)
    square_mm: float = 40.0
    marker_mm: float = 30.0
    dictionary: str = "DICT_5X5_100"

    kind = "charuco"

    def __post_init__(self) -> None:
        import cv2

        c, r = _check_pair("squares", self.squares, 2)
        object.__setattr__(self, "squares", (c, r))
        object.__setattr__(self, "square_mm", _check_mm("square_mm", self.square_mm))
        object.__setattr__(self, "marker_mm", _check_mm("marker_mm", self.marker_mm))
        _check_margin(self)
        if not 0 < self.marker_mm < self.square_mm:
            raise ConfigError("charuco needs 0 < marker_mm < square_mm")
        if not str(self.dictionary).startswith("DICT_") or not hasattr(
            cv2.aruco, str(self.dictionary)
        ):
            raise ConfigError(f"unknown aruco dictionary {self.dictionary!r}")
        nmark = (c * r) // 2
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        if nmark > d.bytesList.shape[0]:
            raise ConfigError(
                f"charuco {c}x{r} needs {nmark} markers, {self.dictionary} has "
                f"{d.bytesList.shape[0]}"
            )

    def cv_board(self) -> Any:
        """The ``cv2.aruco.CharucoBoard`` (units mm)."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            tuple(self.squares), float(self.square_mm), float(self.marker_mm), d
        )

    def _default_margin(self) -> float:
        return self.square_mm / 2

    @property
    def pattern_size_mm(self) -> tuple[float, float]:
        c, r = self.squares
        return (c * self.square_mm, r * self.square_mm)

    @property
    def _pattern_origin_mm(self) -> tuple[float, float]:
        return (0.0, 0.0)

    def _pattern_rects(self) -> list[Rect]:
        import cv2

        b = self.cv_board()
        d = b.getDictionary()
        n = d.markerSize + 2
        s = self.square_mm
        marker_pts = [np.asarray(p).reshape(4, 3) for p in b.getObjPoints()]
        centres = np.array([p[:, :2].mean(axis=0) for p in marker_pts])
        cols, rows = self.squares
        rects: list[Rect] = []
        occupied = {(int(cx // s), int(cy // s)) for cx, cy in centres}
        for j in range(rows):
            for i in range(cols):
                if (i, j) not in occupied:
                    rects.append((i * s, j * s, (i + 1) * s, (j + 1) * s, 0.0))
        for mid, p in zip(b.getIds().ravel(), marker_pts, strict=True):
            img = cv2.aruco.generateImageMarker(d, int(mid), n, borderBits=1)
            x0, y0 = p[:, 0].min(), p[:, 1].min()
            rects += cells_rects((img > 127).astype(np.uint8), x0, y0, self.marker_mm)
        return rects

    def object_points(self) -> tuple[np.ndarray, np.ndarray]:
        pts = np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        return np.arange(pts.shape[0]), pts

    @property
    def min_corners(self) -> int:
        return 6

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "squares": list(self.squares),
            "square_mm": float(self.square_mm),
            "marker_mm": float(self.marker_mm),
            "dictionary": self.dictionary,
        }

    def _layout_text(self) -> str:
        c, r = self.squares
        return (
            f"{c}x{r} squares of {self.square_mm:g} mm, {self.marker_mm:g} mm markers "
            f"({self.dictionary})"
        )


@dataclass(frozen=True)
class AprilGrid(Board):
    """Kalibr's AprilGrid: ``tags = (cols, rows)`` AprilTags of ``tag_mm``, gaps of
    ``spacing * tag_mm`` with black squares at the gap crossings."""

    tags: tuple[int, int] = (6, 6)
    tag_mm: float = 60.0
    spacing: float = 0.3
    family: str = "tag36h11"

    kind = "aprilgrid"

    def __post_init__(self) -> None:
        c, r = _check_pair("tags", self.tags, 1)
        object.__setattr__(self, "tags", (c, r))
        if c * r < 2:
            raise ConfigError(f"aprilgrid needs at least 2 tags, got {c}x{r}")
        object.__setattr__(self, "tag_mm", _check_mm("tag_mm", self.tag_mm))
        spacing = finite("spacing", self.spacing, 0, 2, lo_open=True, hi_open=True, err=ConfigError)
        object.__setattr__(self, "spacing", spacing)
        _check_margin(self)
        if self.tag_mm <= 0 or not 0 < self.spacing < 2:
            raise ConfigError("aprilgrid needs tag_mm > 0 and 0 < spacing < 2")
        if self.family not in APRILGRID_FAMILIES:
            raise ConfigError(
                f"aprilgrid family {self.family!r} is not one of {', '.join(APRILGRID_FAMILIES)}"
            )
        tags.family(self.family).check_id(c * r - 1)  # raises if too many tags

    @property
    def gap_mm(self) -> float:
        return self.spacing * self.tag_mm

    @property
    def pitch_mm(self) -> float:
        return self.tag_mm + self.gap_mm

    def _default_margin(self) -> float:
        return self.tag_mm / 4

    @property
    def pattern_size_mm(self) -> tuple[float, float]:
        c, r = self.tags
        g = self.gap_mm
        return (c * self.tag_mm + (c + 1) * g, r * self.tag_mm + (r + 1) * g)

    @property
    def _pattern_origin_mm(self) -> tuple[float, float]:
        return (self.gap_mm, self.gap_mm)

    def tag_top_left_mm(self, tag_id: int) -> tuple[float, float]:
        """Board-frame top-left corner of a tag's black square."""
        c, r = self.tags
        col, row_from_bottom = tag_id % c, tag_id // c
        return (col * self.pitch_mm, (r - 1 - row_from_bottom) * self.pitch_mm)

    def _pattern_rects(self) -> list[Rect]:
        c, r = self.tags
        g, p = self.gap_mm, self.pitch_mm
        rects: list[Rect] = []
        for j in range(r + 1):
            for i in range(c + 1):
                rects.append((i * p, j * p, i * p + g, j * p + g, 0.0))
        for tid in range(c * r):
            x, y = self.tag_top_left_mm(tid)
            rects += tag_rects(self.family, tid, x + g, y + g, self.tag_mm, canonical=True)
        return rects

    def object_points(self) -> tuple[np.ndarray, np.ndarray]:
        c, r = self.tags
        t = self.tag_mm
        out = []
        for tid in range(c * r):
            x, y = self.tag_top_left_mm(tid)
            # bottom-left, bottom-right, top-right, top-left (y down)
            out += [(x, y + t, 0.0), (x + t, y + t, 0.0), (x + t, y, 0.0), (x, y, 0.0)]
        return np.arange(4 * c * r), np.asarray(out, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "tags": list(self.tags),
            "tag_mm": float(self.tag_mm),
            "spacing": float(self.spacing),
            "family": self.family,
        }

    def _layout_text(self) -> str:
        c, r = self.tags
        return f"{c}x{r} {self.family} tags of {self.tag_mm:g} mm, spacing {self.spacing:g}"


_KINDS: dict[str, tuple[type[Board], dict[str, str]]] = {
    "checkerboard": (Checkerboard, {"inner_corners": "pair", "square_mm": "float"}),
    "charuco": (
        CharucoBoard,
        {"squares": "pair", "square_mm": "float", "marker_mm": "float", "dictionary": "str"},
    ),
    "aprilgrid": (
        AprilGrid,
        {"tags": "pair", "tag_mm": "float", "spacing": "float", "family": "str"},
    ),
}


def _yaml_number(source: str, key: str, value: Any) -> Any:
    """A number; also a string such as ``3e1`` (YAML 1.1, PyYAML's, reads an exponent
    without a dot as a string)."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            raise ConfigError(f"{source}: '{key}' must be a number, got {value!r}") from None
    return value


def parse_board(data: Any, source: str = "board") -> Board:
    """Build a board from its YAML mapping.

    Raises
    ------
    ConfigError
        On an unknown kind, a missing or bad key.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a board must be a mapping with 'kind'")
    kind = data.get("kind")
    if kind not in _KINDS:
        raise ConfigError(f"{source}: unknown board kind {kind!r} ({', '.join(_KINDS)})")
    cls, spec = _KINDS[kind]
    kwargs: dict[str, Any] = {}
    optional = {"dictionary", "family", "spacing"}
    for key, typ in spec.items():
        if key not in data:
            if key in optional:
                continue
            raise ConfigError(f"{source}: {kind} board lacks '{key}'")
        value = data[key]
        if typ == "pair":
            if not isinstance(value, (list, tuple)) or len(value) != 2:
                raise ConfigError(f"{source}: '{key}' must be a list [cols, rows], got {value!r}")
            value = tuple(value)
        elif typ == "str":
            if not isinstance(value, str):
                raise ConfigError(f"{source}: '{key}' must be a string, got {value!r}")
        else:
            value = _yaml_number(source, key, value)
        kwargs[key] = value  # numbers are checked (finite, in range) by the board itself
    if "margin_mm" in data:
        kwargs["margin_mm"] = _yaml_number(source, "margin_mm", data["margin_mm"])
    unknown = set(data) - set(spec) - {"kind", "margin_mm"}
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_board(path: str | Path) -> Board:
    """Read a board YAML file.

    Raises
    ------
    InputError
        If the file is missing or not YAML.
    ConfigError
        If its content is not a valid board.
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise InputError(f"board file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"cannot read board file {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(f"board file {path} is not a text file (YAML expected)") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"cannot read board file {path}: not valid YAML{at}") from None
    return parse_board(data, str(path))
