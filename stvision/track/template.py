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
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from stvision.camera import CameraModel
from stvision.imaging import to_grey
from stvision.records import Frame, Observation
from stvision.targets import Target
from stvision.track._common import MotionPredictor, invalid_observation
from stvision.track.dot import fit_dot

__all__ = ["PatchTracker", "zncc_subpixel", "blurred_template"]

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


def blurred_template(gray: np.ndarray, x0: int, y0: int, size: int) -> np.ndarray:
    """``float32`` template ``gray[y0:y0+size, x0:x0+size]`` pre-filtered like the ECC windows.

    Blurred from a padded crop, so the border band is not distorted by a reflected border.
    """
    import cv2

    h, w = gray.shape
    b = ECC_BLUR // 2 + 1
    xa, ya = max(0, x0 - b), max(0, y0 - b)
    xb, yb = min(w, x0 + size + b), min(h, y0 + size + b)
    big = cv2.GaussianBlur(gray[ya:yb, xa:xb].astype(np.float32), (ECC_BLUR, ECC_BLUR), 0)
    return np.ascontiguousarray(big[y0 - ya : y0 - ya + size, x0 - xa : x0 - xa + size])


def zncc_subpixel(
    gray: np.ndarray,
    template: np.ndarray,
    guess_xy: np.ndarray,
    radius: int,
    *,
    ecc: bool = True,
    template_blur: np.ndarray | None = None,
) -> tuple[np.ndarray, float] | None:
    """Locate ``template``'s centre near ``guess_xy`` (within ``radius`` px), sub-pixel.

    Returns ``(centre_xy, zncc)`` or None when the window leaves the image.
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
    return pos, float(best)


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

    def reset(self) -> None:
        self.template = self.template_half = self.p0 = self.last = self.last_group_d = None
        self.offset = np.zeros(2)
        self.template_blur = None
        self.predictor.reset()
        self.valid_last = False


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
    ) -> None:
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
        import cv2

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
            # the frames, and biases ECC); the target's offset from the crop centre is kept
            x0 = int(np.clip(np.round(c[0] - half), 0, gray.shape[1] - size))
            y0 = int(np.clip(np.round(c[1] - half), 0, gray.shape[0] - size))
            crop = gray[y0 : y0 + size, x0 : x0 + size]
            st.template = crop.astype(np.uint8)
            st.template_blur = blurred_template(gray, x0, y0, size)
            st.offset = c - np.array([x0 + half, y0 + half])
            st.template_half = cv2.resize(
                st.template, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA
            )
            st.p0 = c.copy()
        self._started = True

    def _measure(self, gray, st: _PatchState, guess: np.ndarray, radius: int):
        """Refine one target near ``guess``: (pos, cov, quality) or None when invalid."""
        assert st.template is not None
        r = zncc_subpixel(
            gray,
            st.template,
            np.asarray(guess) - st.offset,
            radius,
            ecc=self.ecc and st.target.kind != "dot",
            template_blur=st.template_blur,
        )
        if r is None:
            return None
        pos, corr = r
        pos = pos + st.offset
        if st.target.kind == "dot":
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
        if corr < self.min_corr:
            return None
        # ZNCC/ECC scatter grows as correlation drops (noise-to-signal ~ sqrt(1 - rho))
        sig = 0.005 + 0.05 * np.sqrt(max(1.0 - corr, 0.0))
        return pos, np.eye(2) * sig**2, float(corr)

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

    def reset(self) -> None:
        for st in self.states:
            st.reset()
        for p in self.group_d:
            p.reset()
        self._started = False
