"""`stvision board`: write a printable calibration board at its exact physical size."""

from __future__ import annotations

import argparse

HELP = "write a printable calibration board at its exact physical size"
DESCRIPTION = (
    "Render the board of a BOARD.yaml (checkerboard, charuco or aprilgrid) as an image whose "
    "pixels are exactly 25.4/DPI mm (the DPI is stored in the PNG); print it at 100 percent scale "
    "and measure a square to check."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run", "write_png_dpi"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("board", metavar="BOARD.yaml", help="board definition")
    parser.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="board.png",
        help="image to write (PNG recommended)",
    )
    parser.add_argument("--dpi", type=float, default=300.0, help="printer resolution")


def write_png_dpi(path: str, img: object, dpi: float) -> None:
    """Write an image; PNGs get a ``pHYs`` chunk so printing programs know its size."""
    import struct
    import zlib
    from pathlib import Path

    import cv2

    from stvision.errors import InputError

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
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
    try:
        p.write_bytes(data)
    except OSError as exc:
        raise InputError(f"cannot write {p}: {exc.strerror}") from None


def run(args: argparse.Namespace) -> int:
    from calib.boards import load_board
    from stvision.errors import InputError

    if not args.dpi > 0:
        raise InputError("--dpi must be positive")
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
    return 0
