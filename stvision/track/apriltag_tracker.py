"""AprilTag targets: full-frame detection to acquire, template alignment to track.

- The first frame, and any frame where a tag is lost, runs one full-frame detection
  (``decimate`` 2 and a light blur by default); tags it misses get a second pass with the
  detector's own defaults at full resolution (decimate 1, no blur: the most sensitive on
  small tags), so acquisition finds at least what the plain detector finds. The first
  detection of a tag is refined by fitting the tag's own blurred bit pattern
  (:mod:`stvision.track.model_fit`, from a full-resolution detection where a small tag's
  first corners are too far off; edge fits of the outer border,
  :mod:`stvision.track.refine`, as fallback) and its image patch becomes the tag's
  reference template (:mod:`stvision.track.align`).
- ``mode="ecc"`` (default): every later frame aligns that template to a small window
  around the constant-velocity prediction (ECC, translation warp by default, pre-filter
  scaled to the tag), without the detector: the corners are the warp applied to the
  reference corners. The correlation is the quality; below ``ecc_min_corr`` (or far worse
  than the tag's usual correlation) a coarse ZNCC search is tried once (on a small tag,
  whose template also matches its neighbours, the detector must confirm the jump), then
  the tag is invalid for that frame and re-acquired by detection. A re-detected tag is
  first aligned to its reference (so a re-acquired tag does not jump); when it no longer
  matches it (it came back turned, scaled, in another perspective or light) the track is
  *re-initialised* at its new appearance (model fit, new reference template): a detected
  tag is never rejected for good. Every ``check_every`` frames the detector runs in the
  tag's window as an identity check (a detection of the tag's ID elsewhere re-initialises
  the warp), and two tags aligned onto nearly the same place must both be confirmed by it.
- ``mode="detect"``: every frame detects each tag in a small window around its prediction
  and refines it by edge fits (slower and noisier).
- ``mode="full"``: every frame detects every tag in the whole frame (both passes) and
  refines it by the model fit; no prediction, no template (footage where tracking cannot
  help: large jumps between frames, sparse frames).
- All but ``full`` keep the per-frame cost independent of the image size.
- Identity and geometry checks: the tag ID must match, a second detection of the same ID
  is disambiguated by distance to the prediction, and a detection whose size differs by
  more than a factor 1.6 from the tag's previous size is rejected (while tracked).

Detection (two passes, windows, small tags) and the boundary with the ``apriltag`` binding:
:mod:`stvision.track.acquire`.

The module is longer than most (~710 lines) on purpose: :class:`AprilTagTracker` is one
state machine (acquire, align, check identity, re-acquire) whose steps share the per-tag
state; splitting it would scatter that state over modules.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from stvision import tags
from stvision.camera import CameraModel
from stvision.imaging import to_grey
from stvision.records import Frame, Observation
from stvision.targets import Target
from stvision.track._common import MotionPredictor, invalid_observation
from stvision.track.acquire import SMALL_TAG_PX, TagDetector, corners_from_detection
from stvision.track.align import (
    ALIGN_FLOOR_PX,
    WARPS,
    TagTemplate,
    align,
    align_affine,
    align_translation,
    apply_warp,
    make_template,
    warp_from_corners,
)
from stvision.track.model_fit import fit_tag_model
from stvision.track.refine import refine_tag

__all__ = ["AprilTagTracker", "corners_from_detection"]

log = logging.getLogger(__name__)

#: Tracking modes: template alignment, detection in a window around the prediction, or
#: full-frame detection in every frame (no tracking: footage where tracking cannot help).
MODES = ("ecc", "detect", "full")
#: Corner standard deviation assumed for unrefined detector corners (px).
DETECTOR_CORNER_SIGMA_PX = 0.05
#: Absolute accuracy floor of an edge-refined reference centre (px; measured ~0.01 per axis
#: on 75 px renders). Displacements do not carry it (it is common to all frames).
REF_FLOOR_PX = 0.01


def _edge_px(corners: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1).mean())


@dataclass
class _TagState:
    target: Target
    predictor: MotionPredictor = field(default_factory=MotionPredictor)
    corners: np.ndarray | None = None  # last valid corners (image order)
    lost: bool = True
    template: TagTemplate | None = None  # frame-0 reference (kept through losses)
    warp: np.ndarray | None = None  # last valid warp, template crop -> image
    wvel: np.ndarray = field(default_factory=lambda: np.zeros(2))  # warp translation / frame
    last_frame: int | None = None
    one_minus_rho: float = float("nan")  # the tag's usual 1 - correlation (running)
    check_phase: int = 0
    ref_fits: list = field(default_factory=list)  # reference tag: per-frame corner fits

    def reset(self) -> None:
        self.ref_fits = []
        self.predictor.reset()
        self.corners = None
        self.lost = True
        self.template = None
        self.warp = None
        self.wvel = np.zeros(2)
        self.last_frame = None
        self.one_minus_rho = float("nan")


class AprilTagTracker:
    """Track the tag targets of a targets file (see module docstring).

    Parameters
    ----------
    targets : sequence of Target
        The tag targets (``kind == "tag"``) to track.
    family : str
        AprilTag family.
    camera : CameraModel, optional
        Used by the refinement to straighten edges.
    refine : bool
        Refine corners by a model fit of the tag (edge fits as fallback; default True).
    decimate, blur : float
        Full-frame detector settings.
    roi_margin : float
        ROI margin around the predicted tag, as a fraction of its edge.
    min_roi_margin_px : float
        Minimum ROI margin in pixels.
    reacquire_every : int
        While a tag stays lost, run the full-frame detection every this many frames (always
        in the frame it is lost); in the frames between, it is searched for by detection
        in a window of ``lost_margin`` tag edges around its last place.
    lost_margin : float
        Margin of that window, in tag edges.
    threads : int
        Detector threads.
    mode : "ecc" or "detect"
        Steady-state tracking: template alignment (default) or ROI detection + refinement.
    warp : "translation", "affine" or "homography"
        ECC warp model.
    ecc_blur : int, optional
        ECC Gaussian pre-filter size (odd; ``gaussFiltSize``), see :mod:`~stvision.track.align`;
        default: per tag, 3 below 18 px, 5 below 26 px, else 9 (measured on rendered tags:
        displacement RMS at 16 px 0.050 px with 9, 0.026 with 3).
    ecc_min_corr : float
        Minimum ECC correlation of a valid observation.
    check_every : int
        Identity check by ROI detection every this many frames per tag (0: never).
    defer_checks : bool
        Live use: the identity checks due in a frame are not run inside :meth:`track`
        but by :meth:`run_deferred`, which the live pipeline calls after the frame's
        datagram is sent (a check moves a wrong track from the next frame on instead of
        this one: it is a periodic safety net, and its ROI detection, ~0.7 ms, would
        otherwise sit in the latency of one frame in ``check_every / n_tags``).
    workers : int
        Threads aligning tags in parallel (OpenCV releases the GIL); 1: none.
    reference_warp : "translation", "affine", "homography" or None
        ECC warp of the reference tags (``role: reference``; None: ``warp``). Default
        ``"affine"``: a reference's corners then follow the camera's roll and distance
        frame by frame, which a translation warp (corners shifted rigidly) cannot show, and
        :mod:`stvision.camera_motion` measures the camera's motion from them.
    ref_refine_frames : int
        ECC mode: the *reference* tag's corners are model-fitted in each of its first this
        many frames (reported as such, so the plane pose averages independent fits), then
        its template corners become their mean. Its tracking warp is a translation, so the
        single first-frame fit's noise would otherwise be frozen into every frame's corners
        (and into the pose's tilt, i.e. a scale error far from the tag). 0: off.
    """

    def __init__(
        self,
        targets: list[Target] | tuple[Target, ...],
        family: str = "tag36h11",
        camera: CameraModel | None = None,
        *,
        refine: bool = True,
        decimate: float = 2.0,
        blur: float = 0.8,
        roi_margin: float = 0.6,
        min_roi_margin_px: float = 12.0,
        reacquire_every: int = 4,
        lost_margin: float = 1.5,
        threads: int = 1,
        mode: str = "ecc",
        warp: str = "translation",
        ecc_blur: int | None = None,
        ecc_min_corr: float = 0.9,
        check_every: int = 30,
        defer_checks: bool = False,
        workers: int = 1,
        ref_refine_frames: int = 30,
        reference_warp: str | None = "affine",
    ) -> None:
        from stvision.errors import ConfigError

        if mode not in MODES:
            raise ConfigError(
                f"tracker option mode must be one of {', '.join(MODES)}, got {mode!r}"
            )
        if warp not in WARPS:
            raise ConfigError(f"tracker option warp must be one of {', '.join(WARPS)}: {warp!r}")
        if ecc_blur is not None and (int(ecc_blur) < 1 or int(ecc_blur) % 2 == 0):
            raise ConfigError(f"tracker option ecc_blur must be an odd integer >= 1: {ecc_blur}")
        if reference_warp is not None and reference_warp not in WARPS:
            raise ConfigError(
                f"tracker option reference_warp must be one of {', '.join(WARPS)}: "
                f"{reference_warp!r}"
            )
        self.mode = mode
        self.warp_model = warp
        self.reference_warp = warp if reference_warp is None else reference_warp
        self.ecc_blur = None if ecc_blur is None else int(ecc_blur)
        self.ecc_min_corr = float(ecc_min_corr)
        self.check_every = max(0, int(check_every))
        self.defer_checks = bool(defer_checks)
        self._pending: list[tuple[_TagState, int]] = []
        self._pending_gray: np.ndarray | None = None
        self.workers = max(1, int(workers))
        self.ref_refine_frames = max(0, int(ref_refine_frames)) if refine else 0
        self._pool = None

        self.family = family
        self.tag_family = tags.family(family)
        self.camera = camera
        self.refine = refine
        self.roi_margin = roi_margin
        self.min_roi_margin_px = min_roi_margin_px
        self.reacquire_every = max(1, int(reacquire_every))
        self.lost_margin = float(lost_margin)
        self.blur = blur
        self.detector = TagDetector(
            family, {t.tag_id for t in targets}, decimate=decimate, blur=blur, threads=threads
        )
        self.states = [_TagState(t) for t in targets]
        for i, st in enumerate(self.states):
            st.check_phase = i
        self._by_id = {t.tag_id: i for i, t in enumerate(targets)}
        self._since_full = 10**9
        self.n_reinit = {t.name: 0 for t in targets}  # re-acquired at a new appearance
        self.n_roi_detect = 0  # ROI detections run (diagnostics)
        self.n_ecc_fail = 0  # steady-state alignments rejected (diagnostics)

    @property
    def n_full(self) -> int:
        """Full-frame detections run (diagnostics)."""
        return self.detector.n_full

    @property
    def n_full2(self) -> int:
        """Second full-frame passes (the detector's defaults) run (diagnostics)."""
        return self.detector.n_full2

    def _roi_detect(
        self, gray: np.ndarray, st: _TagState, frame: int, margin_edges: float | None = None
    ) -> tuple | None:
        """Detect the tag in a window around its predicted place (margin in tag edges:
        ``roi_margin`` unless given)."""
        assert st.corners is not None
        pred = st.corners + st.predictor.step(frame)
        L = _edge_px(st.corners)
        frac = self.roi_margin if margin_edges is None else margin_edges
        m = max(frac * L, self.min_roi_margin_px) + 0.5 * float(np.abs(st.predictor.velocity).max())
        h, w = gray.shape
        x0 = int(max(0, np.floor(pred[:, 0].min() - m)))
        y0 = int(max(0, np.floor(pred[:, 1].min() - m)))
        x1 = int(min(w, np.ceil(pred[:, 0].max() + m) + 1))
        y1 = int(min(h, np.ceil(pred[:, 1].max() + m) + 1))
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        dets = [
            d for d in self.detector.window(gray[y0:y1, x0:x1], L) if d["id"] == st.target.tag_id
        ]
        return self._choose(dets, st, frame, (x0, y0))

    def _choose(self, dets: list[dict], st: _TagState, frame: int, off=(0.0, 0.0)) -> tuple | None:
        best = None
        pred_c = None
        if st.corners is not None:
            pred_c = st.corners.mean(axis=0) + st.predictor.step(frame)
        for d in dets:
            c = corners_from_detection(d, off)
            if st.corners is not None and not st.lost:
                ratio = _edge_px(c) / max(_edge_px(st.corners), 1e-9)
                if not 1 / 1.6 < ratio < 1.6:
                    continue
            dist = 0.0 if pred_c is None else float(np.linalg.norm(c.mean(axis=0) - pred_c))
            if best is None or dist < best[0]:
                best = (dist, c, d)
        return None if best is None else (best[1], best[2])

    def _observe(self, gray, frame: Frame, st: _TagState, corners, det) -> Observation:
        """Observation from detector corners (refined when enabled)."""
        quality = float(det.get("margin", np.nan))
        res = None
        if self.refine:
            # model fit of the whole tag (unbiased on small tags); edge fits as fallback
            res = fit_tag_model(gray, corners, st.target.tag_id, self.family, self.camera)
            if res is None and _edge_px(corners) < SMALL_TAG_PX:
                # a small tag's corners from a decimated or blurred detection can be too far
                # off for the fit: start again from a full-resolution detection
                fine = self.detector.fine_corners(gray, corners, st.target.tag_id)
                if fine is not None:
                    corners = fine
                    res = fit_tag_model(gray, corners, st.target.tag_id, self.family, self.camera)
            if res is None and self.tag_family.outer_border:
                res = refine_tag(gray, corners, self.tag_family.border_cells, self.camera)
        if res is not None:
            corners_out, centre, cov = res.corners_px, res.center_px, res.cov_px2
            # floor: model error of the fits (blur-shape mismatch, interpolation)
            cov = cov + np.eye(2) * (0.002**2)
        else:
            corners_out = corners
            centre = _diag_centre(corners)
            cov = np.eye(2) * (DETECTOR_CORNER_SIGMA_PX**2 / 4)
        st.corners = corners_out
        st.lost = False
        st.predictor.update(frame.index, centre)
        if self.mode == "ecc" and st.template is None:
            fam = self.tag_family
            tpl = make_template(
                gray,
                corners_out,
                centre,
                cells=fam.border_cells,
                margin_cells=fam.offset_cells + 1.0,
                gauss_size=self._gauss(corners_out),
            )
            if tpl is not None:
                # the reference centre's own error is common to every later frame
                tpl.ref_cov = np.asarray(cov, dtype=np.float64) + np.eye(2) * REF_FLOOR_PX**2
                st.template = tpl
                st.warp = _translation(tpl.origin)
                st.ref_fits = [tpl.corners.copy()] if res is not None else []
                st.last_frame = frame.index
        return Observation(
            frame.index,
            frame.t_s,
            st.target.name,
            float(centre[0]),
            float(centre[1]),
            cov,
            corners_out.copy(),
            quality,
            True,
        )

    def _gauss(self, corners: np.ndarray) -> int:
        """ECC pre-filter size: the option, else scaled to the tag (a 9 px filter wipes out
        the cells of a small tag: 3 below 18 px, 5 below 26 px, else 9)."""
        if self.ecc_blur is not None:
            return self.ecc_blur
        e = _edge_px(corners)
        return 3 if e < 18 else 5 if e < 26 else 9

    def _warp_of(self, st: _TagState) -> str:
        """The ECC warp model of a tag (references: ``reference_warp``)."""
        return self.reference_warp if st.target.role == "reference" else self.warp_model

    def _accept(self, st: _TagState, rho: float) -> bool:
        if not rho >= self.ecc_min_corr:
            return False
        typ = st.one_minus_rho
        return not (np.isfinite(typ) and (1.0 - rho) > 4.0 * typ + 0.02)

    def _align(self, gray, st: _TagState, W0: np.ndarray, pad: int) -> tuple | None:
        """(warp, rho, cov) of one alignment, or None when rejected."""
        tpl = st.template
        assert tpl is not None
        model = self._warp_of(st)
        if model == "translation":
            r = align_translation(gray, tpl, W0, pad_px=pad)
        elif model == "affine" and tpl.fast is not None and "pinv_a" in tpl.fast:
            r = align_affine(gray, tpl, W0, pad_px=pad)
        else:
            g = int(tpl.fast["gauss"]) if tpl.fast else self._gauss(tpl.corners)
            r = align(gray, tpl, W0, model=model, pad_px=pad, gauss_size=g)
            if r is not None:
                # Cramer-Rao bound of the translation (noise in frame and template)
                r = (r[0], r[1], 2.0 * tpl.sigma_n**2 * tpl.hessian_inv)
        if r is not None and self._accept(st, r[1]):
            return r
        return None

    def _coarse(self, gray, st: _TagState, W0: np.ndarray, radius: int) -> np.ndarray | None:
        """Integer ZNCC search of the template around the predicted warp."""
        import cv2

        tpl = st.template
        assert tpl is not None
        th, tw = tpl.shape
        o = apply_warp(W0, np.zeros((1, 2)))[0]
        x0, y0 = int(round(o[0])) - radius, int(round(o[1])) - radius
        h, w = gray.shape
        xa, ya = max(0, x0), max(0, y0)
        xb, yb = min(w, x0 + tw + 2 * radius), min(h, y0 + th + 2 * radius)
        if xb - xa < tw + 2 or yb - ya < th + 2:
            return None
        m = cv2.matchTemplate(gray[ya:yb, xa:xb], tpl.image.astype(np.uint8), cv2.TM_CCOEFF_NORMED)
        _, best, _, loc = cv2.minMaxLoc(m)
        if best < 0.5 * self.ecc_min_corr:
            return None
        d = np.array([xa + loc[0] - o[0], ya + loc[1] - o[1]])
        return _translation(d) @ W0

    def _ecc_track(self, gray, st: _TagState, frame: int) -> tuple | None:
        """Steady-state alignment of one tag: (warp, rho) or None (lost)."""
        assert st.warp is not None and st.template is not None
        step = st.predictor.step(frame)
        W0 = _translation(step) @ st.warp
        v = float(np.abs(st.predictor.velocity).max())
        pad = int(6 + 0.5 * v)
        r = self._align(gray, st, W0, pad)
        if r is None:
            radius = int(max(10, 0.5 * st.template.edge_px) + v)
            W1 = self._coarse(gray, st, W0, radius)
            if W1 is not None:
                r = self._align(gray, st, W1, 6)
                if r is not None and st.template.edge_px < SMALL_TAG_PX:
                    # a small tag's template also matches its neighbours: a jump found by
                    # the coarse search must be confirmed by the detector
                    r = self._id_check(gray, st, frame, r, strict=True)
        if r is None:
            self.n_ecc_fail += 1
            return None
        if self.check_every and (frame + st.check_phase) % self.check_every == 0:
            if self.defer_checks:
                self._pending.append((st, frame))
                self._pending_gray = gray
            else:
                r = self._id_check(gray, st, frame, r)
        return r

    def run_deferred(self) -> int:
        """Run the identity checks deferred from the last tracked frame (``defer_checks``).

        A check that finds its tag elsewhere re-initialises the track there, so the next
        frame follows the detected tag. Returns the number of checks run.
        """
        pending, gray = self._pending, self._pending_gray
        self._pending, self._pending_gray = [], None
        n = 0
        for st, frame in pending:
            if st.lost or st.warp is None or st.last_frame != frame or gray is None:
                continue  # lost or re-acquired meanwhile: nothing to check
            n += 1
            r0 = (st.warp, 1.0, None)
            r = self._id_check(gray, st, frame, r0)
            if r is None:  # moved, but the new place did not align: search next frame
                st.lost = True
            elif r is not r0:
                st.warp = r[0]
                st.corners = apply_warp(r[0], st.template.corners)
                st.predictor.reset()
                st.predictor.update(frame, apply_warp(r[0], st.template.center[None])[0])
        return n

    def _id_check(
        self, gray, st: _TagState, frame: int, r: tuple, strict: bool = False
    ) -> tuple | None:
        """Detector in the tag's window: re-initialise if it sees the tag elsewhere.

        ``strict``: a tag the detector does not see is rejected (None) instead of kept.
        """
        assert st.template is not None
        self.n_roi_detect += 1
        st.corners = apply_warp(r[0], st.template.corners)
        found = self._roi_detect(gray, st, frame)
        if found is None:
            # blur or low contrast can defeat the detector: the correlation decides, unless
            # the match itself is in doubt
            return None if strict else r
        c_det = found[0]
        c_ecc = st.corners
        tol = max(1.5, 0.05 * st.template.edge_px)
        if float(np.linalg.norm(c_det.mean(axis=0) - c_ecc.mean(axis=0))) <= tol:
            return r
        log.info("tag %s: identity check moved the track; re-initialising", st.target.name)
        return self._align(gray, st, warp_from_corners(st.template, c_det, self._warp_of(st)), 6)

    def _emit_ecc(
        self,
        frame: Frame,
        st: _TagState,
        W: np.ndarray,
        rho: float,
        cov_fit: np.ndarray,
        gray: np.ndarray | None = None,
    ) -> Observation:
        tpl = st.template
        assert tpl is not None
        corners = apply_warp(W, tpl.corners)
        if (
            gray is not None
            and st.target.role == "reference"
            and len(st.ref_fits) < self.ref_refine_frames
        ):
            corners = self._reference_fit(gray, st, W, corners)
        centre = apply_warp(W, tpl.center[None])[0]
        omr = max(1.0 - rho, 1e-6)
        typ = st.one_minus_rho
        infl = 1.0 if not np.isfinite(typ) else max(1.0, omr / max(typ, 1e-6))
        st.one_minus_rho = omr if not np.isfinite(typ) else 0.9 * typ + 0.1 * min(omr, 3 * typ)
        # frame-to-frame uncertainty only: the reference template's own error (ref_cov) is
        # the same in every frame of the track, cancels in displacement, and would make a
        # white-noise filter distrust the measurements several-fold
        cov = infl * cov_fit + np.eye(2) * ALIGN_FLOOR_PX**2
        st.warp = W
        st.corners = corners
        st.lost = False
        st.last_frame = frame.index
        st.predictor.update(frame.index, centre)
        return Observation(
            frame.index,
            frame.t_s,
            st.target.name,
            float(centre[0]),
            float(centre[1]),
            cov,
            corners,
            float(rho),
            True,
        )

    def _reference_fit(
        self, gray: np.ndarray, st: _TagState, W: np.ndarray, corners: np.ndarray
    ) -> np.ndarray:
        """Model-fit the reference tag in this frame; the template corners become the mean."""
        tpl = st.template
        assert tpl is not None
        res = fit_tag_model(gray, corners, st.target.tag_id, self.family, self.camera)
        if res is None:
            return corners
        # back to template coordinates (the warp maps template crop -> image)
        st.ref_fits.append(apply_warp(np.linalg.inv(W), res.corners_px))
        if len(st.ref_fits) >= self.ref_refine_frames:
            tpl.corners = np.mean(st.ref_fits, axis=0)
        return res.corners_px

    def _reacquired(self, gray, st: _TagState, r: tuple) -> tuple:
        """Result entry of a re-detected tag ``r = (corners, detection)``.

        Aligned to its reference template when it still looks the same; otherwise (turned,
        scaled, seen in another perspective or light) the track is re-initialised at its
        new appearance: model fit of the detected tag, new reference template. A detected
        tag is never rejected for not matching its old look.
        """
        if self.mode == "ecc" and st.template is not None:
            a = self._reacquire(gray, st, r[0])
            if a is not None:
                return ("ecc", a[0], a[1], a[2])
            self.n_reinit[st.target.name] += 1
            log.info("tag %s re-acquired at a new appearance: track re-initialised", st.target.name)
            st.template, st.warp, st.ref_fits = None, None, []
            st.one_minus_rho = float("nan")
        return ("det", r[0], r[1])

    def _reacquire(self, gray, st: _TagState, corners: np.ndarray) -> tuple | None:
        """Warp of a re-detected tag aligned to its original reference (None: rejected)."""
        assert st.template is not None
        return self._align(gray, st, warp_from_corners(st.template, corners, self._warp_of(st)), 6)

    def _map(self, fn, items: list) -> list:
        if self.workers > 1 and len(items) > 1:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="stvision-tag")
            return list(self._pool.map(fn, items))
        return [fn(x) for x in items]

    def _unique(self, gray, frame: int, idx: list[int], results: list) -> bool:
        """Two tags aligned to nearly the same place (a template that matched a neighbour):
        each must be confirmed by the detector, else it is lost. Whether any was lost."""
        cen = {}
        for i in idx:
            r, st = results[i], self.states[i]
            if r is not None and st.template is not None:
                cen[i] = apply_warp(r[1], st.template.center[None])[0]
        doubt: set[int] = set()
        keys = sorted(cen)
        for a, i in enumerate(keys):
            for j in keys[a + 1 :]:
                e = min(self.states[i].template.edge_px, self.states[j].template.edge_px)
                if np.linalg.norm(cen[i] - cen[j]) < 0.5 * e:
                    doubt |= {i, j}
        lost = False
        for i in sorted(doubt):
            st, r = self.states[i], results[i]
            checked = self._id_check(gray, st, frame, (r[1], r[2], r[3]), strict=True)
            if checked is None:
                results[i], st.lost, lost = None, True, True
                log.debug("tag %s: aligned onto another tag's place, dropped", st.target.name)
            else:
                results[i] = ("ecc", checked[0], checked[1], checked[2])
        return lost

    def _track_full(self, gray: np.ndarray, frame: Frame) -> list[Observation]:
        """``mode="full"``: every tag detected in the whole frame, each detection refined by
        the model fit; no prediction, no template."""
        found = self.detector.full_frame(gray)
        out = []
        for st in self.states:
            st.lost = True  # no size check against the previous frame: pure detection
            r = self._choose(found.get(st.target.tag_id, []), st, frame.index)
            if r is None:
                out.append(invalid_observation(frame.index, frame.t_s, st.target.name))
            else:
                out.append(self._observe(gray, frame, st, r[0], r[1]))
        return out

    def track_gray(self, gray: np.ndarray, frame: Frame) -> list[Observation]:
        """Track on an already converted grey image (see :meth:`track`)."""
        if self.mode == "full":
            return self._track_full(gray, frame)
        n = len(self.states)
        results: list[tuple | None] = [None] * n  # ("det", corners, det) or ("ecc", W, rho)
        need_full = False
        fresh_loss = False  # a tag lost in this frame: full-frame detection now
        steady = []
        searching = []
        for i, st in enumerate(self.states):
            if st.corners is None:
                need_full = True
            elif st.lost:
                searching.append(i)
            elif self.mode == "ecc" and st.template is not None and st.warp is not None:
                steady.append(i)
            else:
                r = self._roi_detect(gray, st, frame.index)
                results[i] = None if r is None else ("det", r[0], r[1])
                if r is None:
                    st.lost = True
                    need_full = fresh_loss = True
        if steady:
            outs = self._map(lambda i: self._ecc_track(gray, self.states[i], frame.index), steady)
            for i, r in zip(steady, outs, strict=True):
                if r is None:
                    self.states[i].lost = True
                    need_full = fresh_loss = True
                else:
                    results[i] = ("ecc", r[0], r[1], r[2])
            if self._unique(gray, frame.index, steady, results):
                need_full = fresh_loss = True
        # tags lost in earlier frames: detection in a wide window around their last place
        # (an occluded target reappears near it), the full frame only every few frames
        for i in searching:
            st = self.states[i]
            r = self._roi_detect(gray, st, frame.index, margin_edges=self.lost_margin)
            if r is not None:
                results[i] = self._reacquired(gray, st, r)
            if results[i] is None:
                need_full = True
        self._since_full += 1
        if need_full and (fresh_loss or self._since_full >= self.reacquire_every):
            self._since_full = 0
            want = {
                st.target.tag_id for st, r in zip(self.states, results, strict=True) if r is None
            }
            found = self.detector.full_frame(gray, want)
            for i, st in enumerate(self.states):
                if results[i] is None and st.target.tag_id in found:
                    r = self._choose(found[st.target.tag_id], st, frame.index)
                    if r is not None:
                        results[i] = self._reacquired(gray, st, r)
        out = []
        for st, r in zip(self.states, results, strict=True):
            if r is None:
                st.lost = True
                out.append(invalid_observation(frame.index, frame.t_s, st.target.name))
            elif r[0] == "ecc":
                out.append(self._emit_ecc(frame, st, r[1], r[2], r[3], gray))
            else:
                out.append(self._observe(gray, frame, st, r[1], r[2]))
        return out

    def track(self, frame: Frame) -> list[Observation]:
        """One observation per tag target, in the order given at construction."""
        return self.track_gray(to_grey(frame.image), frame)

    def notes(self) -> list[str]:
        """What the tracking flagged (for the summary): re-initialised tracks."""
        return [
            f"tag {name!r} re-acquired at a new appearance {k} time(s): track re-initialised "
            "(model fit, new reference image)"
            for name, k in self.n_reinit.items()
            if k
        ]

    def reset(self) -> None:
        for st in self.states:
            st.reset()
        self.n_reinit = dict.fromkeys(self.n_reinit, 0)
        self._since_full = 10**9
        self._pending, self._pending_gray = [], None

    def close(self) -> None:
        """Stop the worker threads (if any)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __del__(self) -> None:  # pragma: no cover - best effort
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)


def _translation(d) -> np.ndarray:
    M = np.eye(3)
    M[0, 2], M[1, 2] = float(d[0]), float(d[1])
    return M


def _diag_centre(c: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals of a quadrilateral (image of a square's centre)."""
    p0, p1, p2, p3 = c
    d1, d2 = p2 - p0, p3 - p1
    A = np.array([[d1[0], -d2[0]], [d1[1], -d2[1]]])
    try:
        lam = np.linalg.solve(A, p1 - p0)
    except np.linalg.LinAlgError:
        return c.mean(axis=0)
    return p0 + lam[0] * d1
