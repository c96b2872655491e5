"""Template (ZNCC + ECC) and dark-dot targets, with a group search for large jumps.

Per target (``kind: template`` or ``kind: dot``):

- Frame 0: a dot is first re-centred by a dot fit near ``center_px``; the template is the
  ``size_px`` patch around the (refined) centre, kept for the whole video (no drift).
- Each frame, a *local* search: ZNCC (``cv2.matchTemplate``) in a window around the
  constant-velocity prediction, then sub-pixel refinement: parabolic peak plus a
  translation ECC (templates) or the dot's darkness centroid (dots).
- Validity: ZNCC >= ``min_corr``; dots must keep their area (0.3-4x), contrast (>= 0.35x)
  and a sane elongation (motion blur stretches them) relative to frame 0.
- Group search: targets sharing a name prefix (``floor1_d1``, ``floor1_d2``... : the part
  before the last ``_``) move together. When the local search of any member fails or the
  members disagree, every member's ZNCC peaks in a wide window (``group_search_px``, at
  half resolution) vote for a common displacement of the group; the displacement that
  matches the most members (then the highest total correlation) wins, and each member is
  refined at its matched peak. A member far (> ``rigid_tol_px``) from the group's
  displacement is reported invalid instead of at a wrong place.
- Set-up check (:mod:`stvision.track.aperture`): a patch that constrains one direction only
  (an edge, a band) is refused unless the target declares ``axes: [y]`` (or ``[x]``); such a
  target is tracked along that axis alone, its other coordinate held at its set-up value (and
  left empty in the outputs).
- During tracking, a match whose correlation surface (or matched patch) is flat in one
  direction slides along an edge: reported invalid and counted (:meth:`PatchTracker.notes`).
- At the image border a target is tracked with the part of its template inside the image
  (at least half of it, 8 px each way; a dot cut by the border by its template's correlation
  instead of its centroid); with less, it is reported invalid and counted.

The module is a little over 600 lines: one tracker whose steps (set-up, local search, group
search, border and edge checks) share the per-target state.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from stvision.camera import CameraModel
from stvision.errors import ConfigError
from stvision.imaging import to_grey
from stvision.records import Frame, Observation
from stvision.targets import Target
from stvision.track._common import MotionPredictor, invalid_observation
from stvision.track.aperture import (
    MIN_INSIDE,
    Aperture,
    aperture,
    check_axes,
    peak_flatness,
    track_axis,
)
from stvision.track.dot import fit_dot

__all__ = ["PatchTracker", "zncc_subpixel", "blurred_template", "blurred_rect"]

log = logging.getLogger(__name__)


def _parabola(m: np.ndarray, y: int, x: int) -> tuple[float, float]:
    def p(a: float, b: float, c: float) -> float:
        den = a - 2 * b + c
        return 0.0 if abs(den) < 1e-12 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    dx = p(m[y, x - 1], m[y, x], m[y, x + 1]) if 0 < x < m.shape[1] - 1 else 0.0
    dy = p(m[y - 1, x], m[y, x], m[y + 1, x]) if 0 < y < m.shape[0] - 1 else 0.0
    return dx, dy


#: Gaussian pre-filter size of the template ECC (see :func:`zncc_subpixel`).
ECC_BLUR = 5
#: a match whose correlation surface is flatter than this in one direction slides along an
#: edge (:func:`~stvision.track.aperture.peak_flatness`; the set-up test's threshold)
MIN_RATIO_SLIDE = 0.05
#: the part of a template used at the image border keeps this far (px) from it (the ECC
#: refinement's window is 4 px larger each side)
_BORDER_MARGIN_PX = 6


def blurred_template(gray: np.ndarray, x0: int, y0: int, size: int) -> np.ndarray:
    """``float32`` template ``gray[y0:y0+size, x0:x0+size]`` pre-filtered like the ECC windows.

    Blurred from a padded crop, so the border band is not distorted by a reflected border.
    """
    return blurred_rect(gray, x0, y0, size, size)


def blurred_rect(gray: np.ndarray, x0: int, y0: int, w0: int, h0: int) -> np.ndarray:
    """:func:`blurred_template` of a ``w0 x h0`` rectangle (inside the image)."""
    import cv2

    h, w = gray.shape
    b = ECC_BLUR // 2 + 1
    xa, ya = max(0, x0 - b), max(0, y0 - b)
    xb, yb = min(w, x0 + w0 + b), min(h, y0 + h0 + b)
    big = cv2.GaussianBlur(gray[ya:yb, xa:xb].astype(np.float32), (ECC_BLUR, ECC_BLUR), 0)
    return np.ascontiguousarray(big[y0 - ya : y0 - ya + h0, x0 - xa : x0 - xa + w0])


def zncc_subpixel(
    gray: np.ndarray,
    template: np.ndarray,
    guess_xy: np.ndarray,
    radius: int,
    *,
    ecc: bool = True,
    template_blur: np.ndarray | None = None,
) -> tuple[np.ndarray, float, float] | None:
    """Locate ``template``'s centre near ``guess_xy`` (within ``radius`` px), sub-pixel.

    Returns ``(centre_xy, zncc, flatness)`` or None when the window leaves the image;
    ``flatness`` is :func:`~stvision.track.aperture.peak_flatness` of the correlation surface
    at its peak (near 0: the match can slide along an edge).
    The template centre is at ``((tw - 1) / 2, (th - 1) / 2)`` of the template.
    ``template_blur`` (from :func:`blurred_template`) enables the pre-filtered ECC.
    """
    import cv2

    th, tw = template.shape
    h, w = gray.shape
    gx, gy = int(round(float(guess_xy[0]))), int(round(float(guess_xy[1])))
    hx, hy = (tw - 1) / 2, (th - 1) / 2
    x0 = int(np.floor(gx - hx)) - radius
    y0 = int(np.floor(gy - hy)) - radius
    x1, y1 = x0 + tw + 2 * radius, y0 + th + 2 * radius
    x0c, y0c, x1c, y1c = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if x1c - x0c < tw + 2 or y1c - y0c < th + 2:
        return None
    win = gray[y0c:y1c, x0c:x1c]
    m = cv2.matchTemplate(win, template, cv2.TM_CCOEFF_NORMED)
    _, best, _, loc = cv2.minMaxLoc(m)
    bx, by = loc
    flat = peak_flatness(m, bx, by)
    dx, dy = _parabola(m, by, bx)
    pos = np.array([x0c + bx + dx + hx, y0c + by + dy + hy])
    if ecc and 0 < bx < m.shape[1] - 1 and 0 < by < m.shape[0] - 1:
        # ECC (translation) of the float32 template against a window 4 px larger on each
        # side, both pre-filtered by a Gaussian (size 5) that band-limits them: it cuts the
        # bilinear-interpolation bias of the warp (~A sin(2 pi frac), A ~0.01 px
        # unfiltered) several-fold. The template is blurred from a padded crop (ECC's own
        # pre-filter would reflect the template's border and bias the result by ~0.03 px).
        # The warp maps template (x, y) to window (x + ex, y + ey).
        pad = 4
        px0, py0 = x0c + bx - pad, y0c + by - pad
        if px0 >= 0 and py0 >= 0 and px0 + tw + 2 * pad <= w and py0 + th + 2 * pad <= h:
            img = gray[py0 : py0 + th + 2 * pad, px0 : px0 + tw + 2 * pad].astype(np.float32)
            if template_blur is not None:
                tplf = template_blur
                img = cv2.GaussianBlur(img, (ECC_BLUR, ECC_BLUR), 0)
            else:
                tplf = template.astype(np.float32)
            warp = np.array([[1, 0, pad + dx], [0, 1, pad + dy]], np.float32)
            try:
                _, warp = cv2.findTransformECC(
                    tplf,
                    img,
                    warp,
                    cv2.MOTION_TRANSLATION,
                    (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-6),
                    None,
                    1,
                )
                ex, ey = float(warp[0, 2]) - pad, float(warp[1, 2]) - pad
                if abs(ex - dx) < 1.0 and abs(ey - dy) < 1.0:
                    pos = np.array([px0 + pad + ex + hx, py0 + pad + ey + hy])
            except cv2.error:
                pass
    return pos, float(best), flat


def _patch_ratio(gray: np.ndarray, centre_xy: np.ndarray, shape: tuple[int, int]) -> float:
    """Structure-tensor ratio (:func:`~stvision.track.aperture.aperture`) of the image patch of
    ``shape`` centred at ``centre_xy`` (1.0 when it leaves the image)."""
    th, tw = shape
    x0 = int(round(float(centre_xy[0]) - (tw - 1) / 2))
    y0 = int(round(float(centre_xy[1]) - (th - 1) / 2))
    h, w = gray.shape
    if x0 < 0 or y0 < 0 or x0 + tw > w or y0 + th > h:
        return 1.0
    return aperture(gray[y0 : y0 + th, x0 : x0 + tw]).ratio


def _peaks(
    gray: np.ndarray,
    template_half: np.ndarray,
    centre_xy: np.ndarray,
    half_w: int,
    thr: float,
    max_peaks: int = 40,
) -> list[tuple[float, float, float]]:
    """ZNCC peaks (x, y, score) of a half-resolution template in a wide window (full-res px)."""
    import cv2

    h, w = gray.shape
    cx, cy = int(round(float(centre_xy[0]))), int(round(float(centre_xy[1])))
    x0, y0 = max(0, (cx - half_w) & ~1), max(0, (cy - half_w) & ~1)
    x1, y1 = min(w, cx + half_w), min(h, cy + half_w)
    th, tw = template_half.shape
    if (x1 - x0) // 2 < tw + 2 or (y1 - y0) // 2 < th + 2:
        return []
    win = cv2.resize(gray[y0:y1, x0:x1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    m = cv2.matchTemplate(win, template_half, cv2.TM_CCOEFF_NORMED)
    mx = cv2.dilate(m, np.ones((5, 5), np.uint8))
    ys, xs = np.nonzero((m >= mx) & (m >= thr))
    sc = m[ys, xs]
    if sc.size > max_peaks:
        keep = np.argsort(-sc)[:max_peaks]
        ys, xs, sc = ys[keep], xs[keep], sc[keep]
    return [
        (x0 + 2 * (x + (tw - 1) / 2) + 0.5, y0 + 2 * (y + (th - 1) / 2) + 0.5, float(v))
        for y, x, v in zip(ys, xs, sc, strict=True)
    ]


@dataclass
class _PatchState:
    target: Target
    template: np.ndarray | None = None
    template_half: np.ndarray | None = None
    p0: np.ndarray | None = None  # frame-0 position
    last: np.ndarray | None = None  # last valid position
    last_group_d: np.ndarray | None = None  # group displacement at the last valid frame
    predictor: MotionPredictor = field(default_factory=MotionPredictor)
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))  # target - crop centre
    template_blur: np.ndarray | None = None
    dot_area: float = float("nan")
    dot_contrast: float = float("nan")
    valid_last: bool = False
    aperture: Aperture | None = None  # what the set-up patch constrains
    n_slide: int = 0  # matches flagged as sliding along an edge
    n_border: int = 0  # frames with too little of the template inside the image
    n_partial: int = 0  # frames measured with part of the template (at the border)

    def reset(self) -> None:
        self.template = self.template_half = self.p0 = self.last = self.last_group_d = None
        self.offset = np.zeros(2)
        self.template_blur = None
        self.predictor.reset()
        self.valid_last = False
        self.aperture = None
        self.n_slide = self.n_border = self.n_partial = 0


class PatchTracker:
    """Track template and dot targets (see module docstring).

    Parameters
    ----------
    targets : sequence of Target
        ``kind`` ``template`` or ``dot``.
    camera : CameraModel, optional
        Unused (image-space tracking); accepted for a uniform interface.
    search_px : int, optional
        Local search radius (default: half the patch, plus the predicted step).
    min_corr : float
        Minimum ZNCC for a valid template observation (dots: for the coarse search).
    groups : "prefix", None or list of list of str
        Rigid groups (see module docstring).
    group_search_px : int
        Half-width of the wide group search window around each member's prediction.
    subpixel : "ecc" or "parabola"
        Template sub-pixel refinement.
    rigid_tol_px : float
        Maximum deviation of a member from its group's displacement.
    source : str
        The targets file, named in the set-up errors.
    """

    def __init__(
        self,
        targets: list[Target] | tuple[Target, ...],
        camera: CameraModel | None = None,
        *,
        search_px: int | None = None,
        min_corr: float = 0.6,
        groups: str | list[list[str]] | None = "prefix",
        group_search_px: int = 200,
        subpixel: str = "ecc",
        rigid_tol_px: float = 12.0,
        source: str = "",
    ) -> None:
        self.source = source
        self.states = [_PatchState(t) for t in targets]
        self.search_px = search_px
        self.min_corr = min_corr
        self.group_search_px = int(group_search_px)
        self.ecc = subpixel == "ecc"
        self.rigid_tol_px = rigid_tol_px
        names = [t.name for t in targets]
        if groups == "prefix":
            by: dict[str, list[int]] = {}
            for i, n in enumerate(names):
                if "_" in n:
                    by.setdefault(n.rsplit("_", 1)[0], []).append(i)
            self.groups = [g for g in by.values() if len(g) >= 2]
        elif groups:
            idx = {n: i for i, n in enumerate(names)}
            self.groups = [[idx[n] for n in g if n in idx] for g in groups]
            self.groups = [g for g in self.groups if len(g) >= 2]
        else:
            self.groups = []
        grouped = {i for g in self.groups for i in g}
        self.singles = [[i] for i in range(len(names)) if i not in grouped]
        self.group_d: list[MotionPredictor] = [MotionPredictor() for _ in self.groups]
        self.n_group_search = 0  # diagnostics
        self._started = False

    def _init(self, gray: np.ndarray) -> None:
        """Cut every target's template (the part of its square inside the image), and check
        what it constrains (:mod:`~stvision.track.aperture`): a one-direction patch is refused
        unless the targets file says which axis alone to track."""
        import cv2

        H, W = gray.shape
        for st in self.states:
            t = st.target
            c = np.asarray(t.center_px, dtype=np.float64)
            size = int(t.size_px or 48)
            if t.kind == "dot":
                fit = fit_dot(gray, c, size // 2)
                if fit is not None and np.linalg.norm(fit.center_px - c) <= size / 2:
                    c = fit.center_px
                    st.dot_area, st.dot_contrast = fit.area_px, fit.contrast
            half = (size - 1) / 2
            # integer crop (resampling at a sub-pixel origin would smooth the template unlike
            # the frames, and biases ECC), clipped to the image; the target's offset from the
            # crop centre is kept
            x0, y0 = int(np.round(c[0] - half)), int(np.round(c[1] - half))
            xa, ya = max(0, x0), max(0, y0)
            xb, yb = min(W, x0 + size), min(H, y0 + size)
            if (xb - xa) * (yb - ya) < MIN_INSIDE * size * size or min(xb - xa, yb - ya) < 8:
                raise ConfigError(
                    f"target {t.name!r}: too little of its {size} px window is inside the "
                    f"{W}x{H} image at {c[0]:.1f}, {c[1]:.1f} (at least {MIN_INSIDE:.0%} and "
                    "8 px each way are needed)"
                )
            crop = gray[ya:yb, xa:xb]
            st.template = crop.astype(np.uint8)
            st.template_blur = blurred_rect(gray, xa, ya, xb - xa, yb - ya)
            st.offset = c - np.array([xa + (xb - xa - 1) / 2, ya + (yb - ya - 1) / 2])
            st.template_half = cv2.resize(
                st.template, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA
            )
            st.p0 = c.copy()
            st.aperture = aperture(crop)
            check_axes(t.name, t.axes, st.aperture, self.source)
        self._started = True

    def _sub(self, st: _PatchState, guess: np.ndarray, shape: tuple[int, int]):
        """The part of the template inside the image (with a margin for the refinement)
        when its centre is at ``guess``: ``(xa, xb, ya, yb)`` template columns/rows, or None
        when less than :data:`~stvision.track.aperture.MIN_INSIDE` of it remains."""
        assert st.template is not None
        th, tw = st.template.shape
        H, W = shape
        tl = np.asarray(guess) - st.offset - np.array([(tw - 1) / 2, (th - 1) / 2])
        m = _BORDER_MARGIN_PX
        xa, ya = max(0, int(np.ceil(m - tl[0]))), max(0, int(np.ceil(m - tl[1])))
        xb = min(tw, int(np.floor(W - m - tl[0])))
        yb = min(th, int(np.floor(H - m - tl[1])))
        if xb - xa < 8 or yb - ya < 8 or (xb - xa) * (yb - ya) < MIN_INSIDE * tw * th:
            return None
        return xa, xb, ya, yb

    def _measure(self, gray, st: _PatchState, guess: np.ndarray, radius: int):
        """Refine one target near ``guess``: (pos, cov, quality) or None when invalid."""
        assert st.template is not None and st.template_blur is not None
        if len(st.target.axes) == 1:
            return self._measure_axis(gray, st, guess, radius)
        sub = self._sub(st, guess, gray.shape)
        if sub is None:
            st.n_border += 1
            return None
        xa, xb, ya, yb = sub
        th, tw = st.template.shape
        partial = (xa, xb, ya, yb) != (0, tw, 0, th)
        st.n_partial += int(partial)
        # centre of the part used, relative to the whole template's centre
        delta = np.array([(xa + xb - 1) / 2 - (tw - 1) / 2, (ya + yb - 1) / 2 - (th - 1) / 2])
        tpl = np.ascontiguousarray(st.template[ya:yb, xa:xb])
        tpl_b = np.ascontiguousarray(st.template_blur[ya:yb, xa:xb])
        is_dot = st.target.kind == "dot"
        r = zncc_subpixel(
            gray,
            tpl,
            np.asarray(guess) - st.offset + delta,
            radius,
            ecc=self.ecc and (not is_dot or partial),
            template_blur=tpl_b,
        )
        if r is None:
            return None
        pos_sub, corr, flat = r
        pos = pos_sub - delta + st.offset
        if not flat >= MIN_RATIO_SLIDE:
            # the surface's curvature at the peak is unknown at the search's end: judge the
            # matched patch itself
            flat = min(flat if flat == flat else 1.0, _patch_ratio(gray, pos_sub, tpl.shape))
        if flat < MIN_RATIO_SLIDE:
            # the correlation surface is flat in one direction: the match slides along an
            # edge and its position along it belongs to no particular point
            st.n_slide += 1
            log.debug("target %s: match slides along an edge (flatness %.4f)", st.target.name, flat)
            return None
        if is_dot and not partial:
            return self._dot_fit(gray, st, pos, corr)
        if corr < (0.5 * self.min_corr if is_dot else self.min_corr):
            return None
        # ZNCC/ECC scatter grows as correlation drops (noise-to-signal ~ sqrt(1 - rho))
        sig = 0.005 + 0.05 * np.sqrt(max(1.0 - corr, 0.0))
        return pos, np.eye(2) * sig**2, float(corr)

    def _dot_fit(self, gray, st: _PatchState, pos: np.ndarray, corr: float):
        size = int(st.target.size_px or 48)
        fit = fit_dot(gray, pos, size // 2)
        if fit is None or np.linalg.norm(fit.center_px - pos) > size / 4:
            return None
        if np.isfinite(st.dot_area):
            if not (0.3 * st.dot_area <= fit.area_px <= 4.0 * st.dot_area):
                return None
            if fit.contrast < 0.35 * st.dot_contrast or fit.elongation > 4.0:
                return None
        if corr < 0.5 * self.min_corr:
            return None
        cov = fit.cov_px2 + np.eye(2) * 0.01**2
        return fit.center_px, cov, float(corr)

    def _measure_axis(self, gray, st: _PatchState, guess: np.ndarray, radius: int):
        """A one-axis target: tracked along its axis only; the other coordinate stays at its
        set-up value (not measured: left empty in the outputs)."""
        assert st.template_blur is not None and st.p0 is not None
        (axis,) = st.target.axes
        k = 1 if axis == "y" else 0
        th, tw = st.template_blur.shape
        centre = st.p0.copy()
        centre[k] = float(np.asarray(guess)[k])
        tl = centre - st.offset - np.array([(tw - 1) / 2, (th - 1) / 2])
        tl_i = np.round(tl).astype(int)
        r = track_axis(gray, st.template_blur, (int(tl_i[0]), int(tl_i[1])), axis, radius)
        if r is None:
            st.n_border += 1
            return None
        shift, corr, var = r
        if corr < self.min_corr:
            return None
        pos = st.p0.copy()
        pos[k] = tl_i[k] + shift + (th - 1 if axis == "y" else tw - 1) / 2 + st.offset[k]
        sig2 = max(var, 0.005**2) + 0.002**2
        # the untracked coordinate is given the same variance: it is the set-up position,
        # held fixed (a plane map then treats it as known), and blanked in the outputs
        return pos, np.eye(2) * sig2, float(corr)

    def _predict(self, st: _PatchState, gi: int | None, frame: int) -> np.ndarray | None:
        if st.last is None:
            return None
        if gi is not None and st.last_group_d is not None:
            d_pred = self.group_d[gi].predict(frame)
            if d_pred is not None:
                return st.last + (d_pred - st.last_group_d)
        p = st.predictor.predict(frame)
        return p if p is not None else st.last.copy()

    def _local_radius(self, st: _PatchState, gi: int | None) -> int:
        size = int(st.target.size_px or 48)
        base = self.search_px if self.search_px is not None else max(6, size // 2)
        v = st.predictor.velocity if gi is None else self.group_d[gi].velocity
        return int(base + 0.5 * float(np.abs(v).max()))

    def _track_group(self, gray, members: list[int], gi: int | None, frame: int) -> dict:
        sts = [self.states[i] for i in members]
        preds = [self._predict(st, gi, frame) for st in sts]
        res: dict[int, tuple | None] = {}
        # local search first
        ok_all = True
        for i, st, p in zip(members, sts, preds, strict=True):
            if p is None:
                res[i] = None
                ok_all = False
                continue
            res[i] = self._measure(gray, st, p, self._local_radius(st, gi))
            if res[i] is None:
                ok_all = False
        if len(members) >= 2:
            disp = np.array(
                [res[i][0] - p for i, p in zip(members, preds, strict=True) if res[i] is not None]
            )
            if disp.shape[0] >= 2:
                dev = np.linalg.norm(disp - np.median(disp, axis=0), axis=1)
                if np.any(dev > 0.5 * self.rigid_tol_px):
                    ok_all = False
            if not ok_all and any(p is not None for p in preds):
                res = self._group_search(gray, members, preds, gi, frame)
        return res

    def _group_search(self, gray, members, preds, gi, frame) -> dict:
        self.n_group_search += 1
        sts = [self.states[i] for i in members]
        thr = 0.5 * self.min_corr
        cand: list[list[tuple[float, float, float]]] = []
        for st, p in zip(sts, preds, strict=True):
            if p is None:
                cand.append([])
                continue
            # the window covers both the last position and the prediction
            last = st.last if st.last is not None else p
            centre = 0.5 * (p + last)
            half_w = self.group_search_px + int(0.5 * float(np.abs(p - last).max()))
            cand.append(_peaks(gray, st.template_half, centre, half_w, thr))
        tol = self.rigid_tol_px
        # hypotheses: every peak of every member, as a displacement of the whole group
        arrs = [np.array(cs, dtype=np.float64).reshape(-1, 3) for cs in cand]
        hyp = [a[:, :2] - p for a, p in zip(arrs, preds, strict=True) if p is not None and len(a)]
        best = None
        if hyp:
            T = np.concatenate(hyp, axis=0)  # (H, 2)
            n = np.zeros(len(T), dtype=np.int64)
            score = np.zeros(len(T))
            for a, p in zip(arrs, preds, strict=True):
                if p is None or not len(a):
                    continue
                q = p + T  # (H, 2) where this member should be under each hypothesis
                dd = np.hypot(q[:, None, 0] - a[None, :, 0], q[:, None, 1] - a[None, :, 1])
                j = np.argmin(dd, axis=1)
                hit = dd[np.arange(len(T)), j] <= tol
                n += hit
                score += np.where(hit, a[j, 2], 0.0)
            # most members matched, then highest total correlation, then smallest motion
            order = np.lexsort((np.hypot(T[:, 0], T[:, 1]), -score, -n))
            h0 = int(order[0])
            best = ((int(n[h0]), float(score[h0])), T[h0])
        res: dict[int, tuple | None] = {}
        if best is None or best[0][0] < max(1, min(2, len(members))):
            return {i: None for i in members}
        T = best[1]
        for i, st, p in zip(members, sts, preds, strict=True):
            if p is None:
                res[i] = None
                continue
            res[i] = self._measure(gray, st, p + T, int(np.ceil(tol)))
        # rigid check against the group's consensus displacement
        disp = {i: res[i][0] - p for i, p in zip(members, preds, strict=True) if res[i] is not None}
        if len(disp) >= 2:
            med = np.median(np.array(list(disp.values())), axis=0)
            for i, d in disp.items():
                if np.linalg.norm(d - med) > self.rigid_tol_px:
                    res[i] = None
        return res

    def track_gray(self, gray: np.ndarray, frame: Frame) -> list[Observation]:
        """Track on an already converted grey image (see :meth:`track`)."""
        if not self._started:
            self._init(gray)
            out = []
            for st in self.states:
                assert st.p0 is not None
                res = self._measure(gray, st, st.p0, 2)
                out.append(self._emit(frame, st, res))
            self._update_groups(frame)
            return out
        results: dict[int, tuple | None] = {}
        for gi, g in enumerate(self.groups):
            results.update(self._track_group(gray, g, gi, frame.index))
        for g in self.singles:
            results.update(self._track_group(gray, g, None, frame.index))
        out = [self._emit(frame, st, results[i]) for i, st in enumerate(self.states)]
        self._update_groups(frame)
        return out

    def _emit(self, frame: Frame, st: _PatchState, res) -> Observation:
        if res is None:
            st.valid_last = False
            return invalid_observation(frame.index, frame.t_s, st.target.name)
        pos, cov, q = res
        st.last = np.asarray(pos, dtype=np.float64)
        st.valid_last = True
        st.predictor.update(frame.index, st.last)
        return Observation(
            frame.index, frame.t_s, st.target.name, float(pos[0]), float(pos[1]), cov, None, q, True
        )

    def _update_groups(self, frame: Frame) -> None:
        for gi, g in enumerate(self.groups):
            ds = [
                self.states[i].last - self.states[i].p0
                for i in g
                if self.states[i].valid_last and self.states[i].p0 is not None
            ]
            if ds:
                d = np.median(np.array(ds), axis=0)
                self.group_d[gi].update(frame.index, d)
                for i in g:
                    if self.states[i].valid_last:
                        self.states[i].last_group_d = d

    def track(self, frame: Frame) -> list[Observation]:
        """One observation per target, in the order given at construction."""
        return self.track_gray(to_grey(frame.image), frame)

    def notes(self) -> list[str]:
        """What the tracking flagged, one line per target and kind (for the summary)."""
        out = []
        for st in self.states:
            n = st.target.name
            if len(st.target.axes) == 1:
                other = "x" if st.target.axes == ("y",) else "y"
                out.append(f"target {n!r}: tracked along {st.target.axes[0]} only ({other} empty)")
            if st.n_slide:
                out.append(
                    f"target {n!r}: the match slid along an edge in {st.n_slide} frames "
                    "(correlation flat in one direction): reported invalid there"
                )
            if st.n_border:
                out.append(
                    f"target {n!r}: less than {MIN_INSIDE:.0%} of its window inside the image in "
                    f"{st.n_border} frames: reported invalid there"
                )
            if st.n_partial:
                out.append(
                    f"target {n!r}: measured with the part of its window inside the image in "
                    f"{st.n_partial} frames (at the border)"
                )
        return out

    def reset(self) -> None:
        for st in self.states:
            st.reset()
        for p in self.group_d:
            p.reset()
        self._started = False
