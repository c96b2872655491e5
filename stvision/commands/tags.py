"""`stvision tags`: write printable AprilTag targets with their IDs and a scale bar."""

from __future__ import annotations

import argparse
import sys

from stvision.commands.board import add_paper_argument
from stvision.outputs import add_force_argument
from stvision.tags import FAMILIES
from stvision.validate import arg_float, arg_int

HELP = "write printable AprilTag targets with IDs and a scale bar"
DESCRIPTION = (
    "Lay out AprilTags (the square the detector finds - the black border of the classic "
    "families - of exactly --size-mm, white quiet zone around) with their family and ID "
    "printed under each and a 100 mm scale bar (or shorter, to fit), at the exact physical "
    "size for --dpi. Print at 100 percent scale and check the bar. An existing output needs "
    "--force (it is replaced only once the new image is complete)."
)

__all__ = ["HELP", "DESCRIPTION", "add_arguments", "run", "parse_ids", "render_tags"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--ids", required=True, metavar="LIST", help="tag IDs, e.g. '0-3' or '0,2,5-7'"
    )
    parser.add_argument(
        "--size-mm",
        type=arg_float(0, 2000, lo_open=True, unit="mm"),
        required=True,
        help="side of each tag's border square (the corners the detector reports), mm",
        metavar="MM",
    )
    parser.add_argument("-o", "--output", required=True, metavar="tags.png", help="image to write")
    parser.add_argument(
        "--dpi",
        type=arg_float(0, 10_000, lo_open=True, unit="dots/inch"),
        default=300.0,
        help="printer resolution",
        metavar="DPI",
    )
    parser.add_argument(
        "--family", default="tag36h11", help=f"tag family ({', '.join(FAMILIES)})", metavar="FAMILY"
    )
    parser.add_argument(
        "--columns",
        type=arg_int(1, 1000),
        default=None,
        help="tags per row (default: auto)",
        metavar="N",
    )
    add_paper_argument(parser)
    add_force_argument(parser)


_MAX_ID = 100_000  # more than any family's IDs (tag52h13: 48 714)


def parse_ids(text: str) -> list[int]:
    """Parse ``'0-3'``, ``'0,2,5-7'`` into a sorted list of unique IDs."""
    from stvision.errors import InputError

    ids: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                if hi >= _MAX_ID:  # before building the set: the family check comes later
                    raise InputError(f"bad --ids {text!r}: IDs above {_MAX_ID - 1}")
                ids.update(range(lo, hi + 1))
            else:
                ids.add(int(part))
        except ValueError:
            raise InputError(f"bad --ids {text!r}: use e.g. '0-3' or '0,2,5-7'") from None
    if not ids or min(ids) < 0:
        raise InputError(f"bad --ids {text!r}: non-negative IDs needed")
    return sorted(ids)


def render_tags(
    ids: list[int],
    size_mm: float,
    dpi: float,
    family: str = "tag36h11",
    columns: int | None = None,
) -> tuple[object, dict[int, tuple[float, float]]]:
    """Render the sheet; returns ``(uint8 image, {id: top-left of its border square in mm})``.

    Each tag is :func:`stvision.tags.tag_cells` of the family (default orientation), the
    pattern the trackers' model fit expects (the orientation does not matter to the tracker,
    which defines axes from the image).

    Raises
    ------
    ConfigError
        For an unknown family or an ID out of the family's range.
    """
    import math

    import cv2
    import numpy as np

    from calib.boards import rasterize, tag_rects
    from stvision.tags import family as tag_family

    fam = tag_family(family)
    n = len(ids)
    cols = columns or max(1, min(n, math.ceil(math.sqrt(n))))
    rows = math.ceil(n / cols)
    bit = size_mm / fam.border_cells
    quiet = max(2 * bit, 5.0)  # white border around each tag
    ext = fam.offset_cells * bit  # pattern beyond the border square (reversed-border families)
    label_h = max(0.12 * size_mm, 6.0)  # room for the text under each tag
    cell_w = size_mm + 2 * (quiet + ext)
    cell_h = size_mm + 2 * (quiet + ext) + label_h
    bar_mm = 100.0 if cols * cell_w >= 110 else 10.0 * math.floor(cols * cell_w / 12.0) or 10.0
    bar_h = 4.0
    bar_area = bar_h + 14.0
    width = cols * cell_w
    height = rows * cell_h + bar_area
    rects = []
    pos: dict[int, tuple[float, float]] = {}
    for k, tid in enumerate(ids):
        r, c = divmod(k, cols)
        x0 = c * cell_w + (quiet + ext)
        y0 = r * cell_h + (quiet + ext)
        pos[tid] = (x0, y0)
        rects += tag_rects(family, tid, x0, y0, size_mm)
    # scale bar: alternating 10 mm black/white blocks, outlined
    bx, by = (width - bar_mm) / 2.0, rows * cell_h + 4.0
    line = 0.3
    rects.append((bx - line, by - line, bx + bar_mm + line, by + bar_h + line, 0.0))
    rects.append((bx, by, bx + bar_mm, by + bar_h, 255.0))
    for i in range(int(round(bar_mm / 10.0))):
        if i % 2 == 0:
            rects.append((bx + 10.0 * i, by, bx + 10.0 * (i + 1), by + bar_h, 0.0))
    s = dpi / 25.4
    img = rasterize(rects, width, height, s)
    np.rint(img, out=img)  # in place: the sheet can be large (memory checked by rasterize)
    np.clip(img, 0, 255, out=img)
    img = img.astype(np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    text_h_px = 0.55 * label_h * s
    scale = text_h_px / 22.0
    thick = max(1, int(round(scale * 2)))
    for tid, (x0, y0) in pos.items():
        txt = f"{family} id {tid}   {size_mm:g} mm"
        (tw, th), _ = cv2.getTextSize(txt, font, scale, thick)
        org = (
            int(round((x0 + size_mm / 2) * s - tw / 2)),
            int(round((y0 + size_mm + ext + quiet * 0.5) * s + th)),
        )
        cv2.putText(img, txt, org, font, scale, 0, thick, cv2.LINE_AA)
    txt = f"{bar_mm:g} mm (10 mm blocks) - print at 100 percent, {dpi:g} dpi"
    bscale = min(scale, 2.5 * s / 22.0 * 2.0)
    (tw, th), _ = cv2.getTextSize(txt, font, bscale, thick)
    org = (int(round(width * s / 2 - tw / 2)), int(round((by + bar_h + 3.0) * s + th)))
    cv2.putText(img, txt, org, font, bscale, 0, thick, cv2.LINE_AA)
    return img, pos


def run(args: argparse.Namespace) -> int:
    from stvision.commands.board import check_image_output, paper_warning, write_png_dpi

    check_image_output(args.output, inputs=[], force=args.force)
    ids = parse_ids(args.ids)
    img, _ = render_tags(ids, args.size_mm, args.dpi, args.family, args.columns)  # ConfigError
    write_png_dpi(args.output, img, args.dpi)
    print(
        f"wrote {args.output}: {len(ids)} {args.family} tag(s) of {args.size_mm:g} mm, "
        f"{img.shape[1]}x{img.shape[0]} px at {args.dpi:g} dpi "
        f"({img.shape[1] * 25.4 / args.dpi:.1f} x {img.shape[0] * 25.4 / args.dpi:.1f} mm)"
    )
    warn = paper_warning(img.shape[1] * 25.4 / args.dpi, img.shape[0] * 25.4 / args.dpi, args.paper)
    if warn:
        print(f"stvision tags: warning: {warn} (or fewer --columns)", file=sys.stderr)
    return 0
