"""`stvision board`: write a printable calibration board at its exact physical size."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from stvision.outputs import add_force_argument
from stvision.validate import arg_float

HELP = "write a printable calibration board at its exact physical size"

#: Example board files, one per kind (``stvision board --example KIND`` prints one).
EXAMPLES = {
    "checkerboard": """\
# a chessboard of 10 x 7 squares: 9 x 6 inner corners (across, down), 30 mm squares
kind: checkerboard
inner_corners: [9, 6]
square_mm: 30
# margin_mm: 30        # white border around the pattern (default: one square, >= 5 mm)
""",
    "charuco": """\
# OpenCV ChArUco: 8 x 6 chessboard squares of 40 mm carrying 30 mm ArUco markers;
# partial views still calibrate (every corner has its id)
kind: charuco
squares: [8, 6]
square_mm: 40
marker_mm: 30
dictionary: DICT_5X5_100   # any cv2.aruco DICT_* with enough markers
""",
    "aprilgrid": """\
# Kalibr's AprilGrid: 6 x 4 tag36h11 tags of 60 mm (black border edge), gaps of
# 0.3 x 60 mm with black squares at the crossings
kind: aprilgrid
tags: [6, 4]
tag_mm: 60
spacing: 0.3
family: tag36h11           # tag36h11, tag36h10, tag25h9 or tag16h5
""",
}

DESCRIPTION = (
    "Render the board of a BOARD.yaml as an image whose pixels are exactly 25.4/DPI mm (the "
    "DPI is stored in the PNG); print it at 100 percent scale and measure a square to check. "
    "A board file is YAML of one of three kinds (all lengths in mm): "
    "{kind: checkerboard, inner_corners: [9, 6], square_mm: 30} (inner corners across and "
    "down: 10 x 7 squares); "
    "{kind: charuco, squares: [8, 6], square_mm: 40, marker_mm: 30, dictionary: DICT_5X5_100}; "
    "{kind: aprilgrid, tags: [6, 4], tag_mm: 60, spacing: 0.3, family: tag36h11}; each may add "
    "margin_mm (the white border). 'stvision board --example checkerboard > board.yaml' writes "
    "a commented example. The same file goes to 'stvision calibrate --board'. An existing "
    "output needs --force (it is replaced only once the new image is complete)."
)

__all__ = [
    "HELP",
    "DESCRIPTION",
    "EXAMPLES",
    "add_arguments",
    "run",
    "write_png_dpi",
    "paper_warning",
    "add_paper_argument",
    "PAPER_MM",
    "check_image_output",
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "board", metavar="BOARD.yaml", nargs="?", default=None, help="board definition"
    )
    parser.add_argument(
        "-o",
        "--output",
        metavar="board.png",
        help="image to write (PNG recommended; required unless --example)",
    )
    parser.add_argument(
        "--example",
        choices=sorted(EXAMPLES),
        default=None,
        help="print an example board file of this kind and exit",
    )
    parser.add_argument(
        "--dpi",
        type=arg_float(0, 10_000, lo_open=True, unit="dots/inch"),
        default=300.0,
        help="printer resolution",
        metavar="DPI",
    )
    add_paper_argument(parser)
    add_force_argument(parser)


#: Paper sizes (mm, portrait) of ``--paper``; printers leave about 5 mm unprinted per edge.
PAPER_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0)}
PRINTER_MARGIN_MM = 5.0


def add_paper_argument(parser: argparse.ArgumentParser) -> None:
    """``--paper`` for the printable sheets of ``board`` and ``tags``."""
    parser.add_argument(
        "--paper",
        choices=[*PAPER_MM, "none"],
        default="a4",
        help="the paper it is printed on: a warning when the sheet does not fit (either "
        "orientation, 5 mm printer margins); none: no check",
    )


def paper_warning(width_mm: float, height_mm: float, paper: str) -> str | None:
    """A warning when a ``width_mm`` x ``height_mm`` sheet does not fit ``paper``
    (:data:`PAPER_MM`, either orientation, :data:`PRINTER_MARGIN_MM` per edge); None when
    it fits or ``paper`` is ``"none"``."""
    if paper == "none":
        return None
    pw, ph = (x - 2 * PRINTER_MARGIN_MM for x in PAPER_MM[paper])
    fits = (width_mm <= pw and height_mm <= ph) or (width_mm <= ph and height_mm <= pw)
    if fits:
        return None
    bigger = [p for p, (a, b) in PAPER_MM.items() if _fits(width_mm, height_mm, a, b)]
    hint = f"print it on {bigger[0].upper()} (--paper {bigger[0]})" if bigger else "split it"
    return (
        f"the sheet is {width_mm:.0f} x {height_mm:.0f} mm, larger than the printable "
        f"{pw:.0f} x {ph:.0f} mm of {paper.upper()}: {hint}; 'fit to page' would scale it "
        "and its sizes would no longer be the ones in the file"
    )


def _fits(w: float, h: float, a: float, b: float) -> bool:
    a, b = a - 2 * PRINTER_MARGIN_MM, b - 2 * PRINTER_MARGIN_MM
    return (w <= a and h <= b) or (w <= b and h <= a)


def write_png_dpi(path: str, img: object, dpi: float) -> None:
    """Write an image; PNGs get a ``pHYs`` chunk so printing programs know its size."""
    import struct
    import zlib

    import cv2

    from stvision.errors import InputError
    from stvision.outputs import AtomicFile

    p = Path(path)
    ext = p.suffix.lower() or ".png"
    ok, buf = cv2.imencode(ext, img)
    if not ok:
        raise InputError(f"cannot encode an image as {ext!r}: use .png")
    data = buf.tobytes()
    if ext == ".png":
        ppm = int(round(dpi / 0.0254))
        body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
        chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
        end_ihdr = 8 + 8 + 13 + 4  # signature + IHDR length/type + data + crc
        data = data[:end_ihdr] + chunk + data[end_ihdr:]
    with AtomicFile(p, "wb") as f:  # renamed into place once complete
        f.write(data)


def check_image_output(path: str, *, inputs: list[str], force: bool) -> None:
    """Refuse, before rendering, an image output that is an input, exists without
    ``--force``, cannot be written or has a suffix OpenCV does not encode."""
    import cv2

    from stvision.outputs import OutputError, check_outputs

    check_outputs({"-o": path}, inputs=inputs, force=force)
    ext = Path(path).suffix.lower() or ".png"
    if not cv2.haveImageWriter("x" + ext):
        raise OutputError(f"cannot write {path}: {ext!r} is not an image format (use .png)")


def run(args: argparse.Namespace) -> int:
    from calib.boards import load_board
    from stvision.errors import InputError

    if args.example is not None:
        print(EXAMPLES[args.example], end="")
        return 0
    if args.board is None or args.output is None:
        raise InputError("give BOARD.yaml and -o board.png (or --example KIND)")
    check_image_output(args.output, inputs=[args.board], force=args.force)
    board = load_board(args.board)
    img = board.render(args.dpi)
    write_png_dpi(args.output, img, args.dpi)
    w, h = board.size_mm
    print(f"wrote {args.output}: {board.describe()}")
    print(
        f"image {img.shape[1]}x{img.shape[0]} px at {args.dpi:g} dpi = "
        f"{img.shape[1] * 25.4 / args.dpi:.1f} x {img.shape[0] * 25.4 / args.dpi:.1f} mm; "
        "print at 100 % (no 'fit to page') and measure a square"
    )
    warn = paper_warning(img.shape[1] * 25.4 / args.dpi, img.shape[0] * 25.4 / args.dpi, args.paper)
    if warn:
        print(f"stvision board: warning: {warn}", file=sys.stderr)
    return 0
