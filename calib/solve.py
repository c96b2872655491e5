"""Intrinsic calibration with iterative rejection of outlier views and points.

Procedure (:func:`calibrate`)
-----------------------------
1. Solve with every detected point (``cv2.calibrateCamera``, or ``cv2.fisheye.calibrate``).
2. Reprojection residuals of every point; a robust noise scale ``sigma`` (1.4826 x median
   absolute residual component, at least 0.01 px).
3. Reject, in this order, the single worst *view* if its RMS over its inlier points exceeds
   ``view_factor`` x the median view RMS (and 0.1 px) or if more than 30 % of its points are
   outliers; else every *point* whose residual exceeds ``point_k`` x sigma (a Gaussian point
   goes past 5 sigma with probability ~4e-6). Residuals of a view with outliers come from a
   pose refitted without them. Views left with too few points are dropped.
4. Re-solve from the previous solution and repeat until nothing is rejected.
5. Final solve; standard deviations of the intrinsics three ways (:mod:`calib.uncertainty`):
   formal (Gauss-Newton covariance scaled by the residual variance, what
   ``cv2.calibrateCameraExtended`` reports), linearised leave-one-view-out (each view's
   residuals one draw, whatever their correlation) and the leave-one-view-out jackknife
   re-solved. :attr:`Calibration.std` is the larger of the last two: the formal one is
   1.3-3.8x too small on real views.

Models: ``pinhole`` (OpenCV's 5 coefficients ``k1 k2 p1 p2 k3``), ``pinhole4`` (k3 fixed at 0),
``rational`` (8: ``k1 k2 p1 p2 k3 k4 k5 k6``), ``fisheye`` (equidistant ``k1..k4``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from calib.detect import Detection
from calib.uncertainty import jackknife_std, linearised_std
from stvision.camera import CameraModel
from stvision.errors import InputError, UserError

__all__ = ["MODELS", "Calibration", "ViewFit", "calibrate", "min_views_for"]

log = logging.getLogger(__name__)

#: model -> (camera model, distortion parameter names)
MODELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "pinhole": ("pinhole", ("k1", "k2", "p1", "p2", "k3")),
    "pinhole4": ("pinhole", ("k1", "k2", "p1", "p2")),
    "rational": ("pinhole", ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    "fisheye": ("fisheye", ("k1", "k2", "k3", "k4")),
}

_CRITERIA = (3, 200, 1e-12)  # COUNT | EPS


def min_views_for(model: str) -> int:
    """Fewest views a model can be solved from (planar boards)."""
    return {"pinhole": 3, "pinhole4": 3, "rational": 4, "fisheye": 3}[model]


@dataclass
class ViewFit:
    """One view in the final solution.

    Attributes
    ----------
    name : str
    ids, image_px, object_mm : ndarray
        Points kept in the solution.
    residual_px : ndarray
        ``(N, 2)`` reprojection residuals (detected minus projected).
    rvec, tvec : ndarray
        Board-to-camera pose (tvec in mm).
    rejected_ids : list of int
        Points of this view rejected as outliers.
    """

    name: str
    ids: np.ndarray
    image_px: np.ndarray
    object_mm: np.ndarray
    residual_px: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    rejected_ids: list[int] = field(default_factory=list)

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.residual_px**2, axis=1))))


@dataclass
class Calibration:
    """Result of :func:`calibrate`.

    Attributes
    ----------
    camera : CameraModel
        The calibrated camera (``rms_px`` and ``std_intrinsics`` filled in).
    model : str
        Model name (key of :data:`MODELS`).
    views : list of ViewFit
        Views used in the final solution.
    rejected_views : list of (name, reason)
        Views removed as outliers.
    std : dict
        Standard deviation of each intrinsic parameter: the larger of :attr:`std_linearised`
        and :attr:`std_jackknife` (the one the 3-sigma statements use).
    iterations : int
        Solves performed during outlier rejection.
    sigma_px : float
        Robust per-coordinate noise scale of the final residuals.
    std_formal : dict
        Gauss-Newton standard deviations (independent residuals assumed).
    std_linearised : dict
        Linearised leave-one-view-out (one-step jackknife) standard deviations.
    std_jackknife : dict or None
        Leave-one-view-out jackknife standard deviations (None: too few views to leave one
        out).
    """

    camera: CameraModel
    model: str
    views: list[ViewFit]
    rejected_views: list[tuple[str, str]]
    std: dict[str, float]
    iterations: int
    sigma_px: float
    std_formal: dict[str, float] = field(default_factory=dict)
    std_linearised: dict[str, float] = field(default_factory=dict)
    std_jackknife: dict[str, float] | None = None

    def std_ratio(self) -> dict[str, float]:
        """Linearised over re-solved leave-one-view-out standard deviation of each parameter
        (empty without a jackknife)."""
        if not self.std_jackknife:
            return {}
        return {
            k: self.std_linearised[k] / self.std_jackknife[k]
            for k in self.std_linearised
            if self.std_jackknife.get(k, 0) > 0
        }

    @property
    def rms_px(self) -> float:
        r = np.vstack([v.residual_px for v in self.views])
        return float(np.sqrt(np.mean(np.sum(r**2, axis=1))))

    @property
    def n_points(self) -> int:
        return int(sum(v.ids.size for v in self.views))

    @property
    def n_rejected_points(self) -> int:
        return int(sum(len(v.rejected_ids) for v in self.views))

    @property
    def params(self) -> dict[str, float]:
        """Values of the intrinsic parameters, same keys as :attr:`std`."""
        cam = self.camera
        out = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}
        for name, value in zip(MODELS[self.model][1], cam.dist, strict=False):
            out[name] = float(value)
        return out


def _flags(model: str) -> int:
    import cv2

    if model == "rational":
        return cv2.CALIB_RATIONAL_MODEL
    if model == "pinhole4":
        return cv2.CALIB_FIX_K3
    return 0


def _solve(
    model: str,
    obj: list[np.ndarray],
    img: list[np.ndarray],
    size: tuple[int, int],
    guess: tuple[np.ndarray, np.ndarray] | None,
    extended: bool = False,
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray], np.ndarray | None]:
    """One solve; returns ``K, dist, rvecs, tvecs, std_intrinsics (extended only)``."""
    import cv2

    try:
        if model == "fisheye":
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            K = np.eye(3)
            D = np.zeros((4, 1))
            if guess is not None:
                K, D = guess[0].copy(), guess[1].reshape(4, 1).copy()
                flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
            else:
                K = _init_K(obj, img, size)
                flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
            _, K, D, rv, tv = cv2.fisheye.calibrate(
                [o.reshape(-1, 1, 3) for o in obj],
                [i.reshape(-1, 1, 2) for i in img],
                size,
                K,
                D,
                flags=flags,
                criteria=_CRITERIA,
            )
            return K, D.ravel(), list(rv), list(tv), None
        flags = _flags(model)
        ndist = 8 if model == "rational" else 5
        K = np.eye(3)
        D = np.zeros(ndist)
        if guess is not None:
            K = guess[0].copy()
            g = np.ravel(guess[1])[:ndist]
            D = np.concatenate([g, np.zeros(ndist - g.size)]).astype(np.float64)
            flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        o32 = [o.astype(np.float32).reshape(-1, 1, 3) for o in obj]
        i32 = [i.astype(np.float32).reshape(-1, 1, 2) for i in img]
        if extended:
            out = cv2.calibrateCameraExtended(o32, i32, size, K, D, flags=flags, criteria=_CRITERIA)
            _, K, D, rv, tv, std_i, _, _ = out
            return K, D.ravel()[:ndist], list(rv), list(tv), np.asarray(std_i).ravel()
        _, K, D, rv, tv = cv2.calibrateCamera(o32, i32, size, K, D, flags=flags, criteria=_CRITERIA)
        return K, D.ravel()[:ndist], list(rv), list(tv), None
    except cv2.error as exc:
        raise UserError(
            f"the {model} calibration did not converge ({exc.err}); "
            "try more varied views or a simpler --model"
        ) from None


def _init_K(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    """Pinhole initial guess (for the fisheye solver, which has no initialisation of its own)."""
    import cv2

    o32 = [o.astype(np.float32).reshape(-1, 1, 3) for o in obj]
    i32 = [i.astype(np.float32).reshape(-1, 1, 2) for i in img]
    try:
        K = cv2.initCameraMatrix2D(o32, i32, size)
    except cv2.error:
        K = np.array([[size[0], 0, size[0] / 2], [0, size[0], size[1] / 2], [0, 0, 1.0]])
    return np.asarray(K, dtype=np.float64)


def _project(
    model: str, K: np.ndarray, D: np.ndarray, obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray
) -> np.ndarray:
    import cv2

    if model == "fisheye":
        p, _ = cv2.fisheye.projectPoints(
            obj.reshape(-1, 1, 3).astype(np.float64),
            np.asarray(rvec, np.float64).reshape(3, 1),
            np.asarray(tvec, np.float64).reshape(3, 1),
            K,
            np.asarray(D, np.float64).reshape(4, 1),
        )
    else:
        p, _ = cv2.projectPoints(
            obj.astype(np.float64), np.asarray(rvec, np.float64), np.asarray(tvec, np.float64), K, D
        )
    return p.reshape(-1, 2)


def _robust_residuals(
    model: str,
    K: np.ndarray,
    D: np.ndarray,
    obj: np.ndarray,
    img: np.ndarray,
    rvec: np.ndarray,
    tvec: np.ndarray,
    thr: float,
) -> np.ndarray:
    """Residuals of a view; if some exceed ``thr``, from a pose refitted without its worst
    points (so that one gross outlier, which drags the least-squares pose, does not make its
    neighbours look bad)."""
    import cv2

    r = img - _project(model, K, D, obj, rvec, tvec)
    if np.max(np.linalg.norm(r, axis=1)) <= thr or obj.shape[0] < 6:
        return r
    if model == "fisheye":
        und = cv2.fisheye.undistortPoints(
            img.reshape(-1, 1, 2).astype(np.float64),
            K,
            np.asarray(D, np.float64).reshape(4, 1),
            P=K,
        )
        pts, dist = und.reshape(-1, 2), np.zeros(5)
    else:
        pts, dist = img, np.asarray(D, np.float64)
    # drop the worst point and refit the pose, until the rest fit (at most 30 % dropped)
    keep = np.ones(obj.shape[0], dtype=bool)
    rv = np.asarray(rvec, np.float64).reshape(3, 1).copy()
    tv = np.asarray(tvec, np.float64).reshape(3, 1).copy()
    o64, p64 = obj.astype(np.float64), pts.astype(np.float64)
    rk = np.linalg.norm(r, axis=1)
    try:
        while keep.sum() > max(6, int(0.7 * obj.shape[0])):
            cand = np.where(keep, rk, -1.0)
            worst = int(np.argmax(cand))
            if cand[worst] <= thr:
                break
            keep[worst] = False
            rv, tv = cv2.solvePnPRefineLM(o64[keep], p64[keep], K, dist, rv, tv)
            pr = _project(model, K, D, obj, rv, tv)
            rk = np.linalg.norm(img - pr, axis=1)
    except cv2.error:
        return r
    r2 = img - _project(model, K, D, obj, rv, tv)
    # keep the robust pose only if it explains the majority better
    if np.median(np.linalg.norm(r2, axis=1)) <= np.median(np.linalg.norm(r, axis=1)):
        return r2
    return r


def calibrate(
    detections: list[Detection],
    image_size: tuple[int, int],
    model: str = "pinhole",
    min_views: int | None = None,
    point_k: float = 5.0,
    view_factor: float = 3.0,
    max_iterations: int = 20,
    min_points: int = 6,
) -> Calibration:
    """Calibrate intrinsics from usable detections, rejecting outlier views and points.

    Parameters
    ----------
    detections : list of Detection
        Usable views (``det.ok``); others are ignored.
    image_size : (width, height)
    model : str
        Key of :data:`MODELS`.
    min_views : int, optional
        Fewest views accepted (default :func:`min_views_for`).
    point_k : float
        Point rejection threshold in robust sigmas.
    view_factor : float
        View rejection threshold as a multiple of the median view RMS.
    max_iterations : int
        Most rejection rounds.
    min_points : int
        Views left with fewer points are dropped.

    Returns
    -------
    Calibration

    Raises
    ------
    InputError
        Too few views for the model (before or after rejection).
    UserError
        The solver did not converge.
    """
    if model not in MODELS:
        raise InputError(f"unknown model {model!r} ({', '.join(MODELS)})")
    need = int(min_views if min_views is not None else min_views_for(model))
    dets = [d for d in detections if d.ok and d.n >= 4]
    if len(dets) < need:
        raise InputError(
            f"only {len(dets)} usable view(s); the {model} model needs at least {need}"
        )
    views = _Views(
        [d.name for d in dets],
        [d.object_mm.astype(np.float64) for d in dets],
        [d.image_px.astype(np.float64) for d in dets],
        [d.ids.copy() for d in dets],
    )
    guess = None
    iterations = 0
    sigma = float("nan")
    while True:
        K, D, rv, tv, _ = _solve(model, views.obj, views.img, image_size, guess)
        iterations += 1
        guess = (K, D)
        sigma, thr, norms, view_rms, out_frac = _residual_stats(model, views, K, D, rv, tv, point_k)
        if iterations > max_iterations:
            log.warning("outlier rejection stopped after %d rounds", max_iterations)
            break
        med = float(np.median(view_rms))
        score = np.maximum(view_rms / max(view_factor * med, 0.1), out_frac / 0.3)
        worst = int(np.argmax(score))
        if score[worst] > 1.0 and len(views.obj) > need:
            why = (
                f"view RMS {view_rms[worst]:.3f} px vs median {med:.3f} px"
                if view_rms[worst] > max(view_factor * med, 0.1)
                else f"{out_frac[worst]:.0%} of its points are outliers"
            )
            log.info("rejected view %s: %s", views.names[worst], why)
            views.drop(worst, why)
            continue
        changed = views.drop_points(norms, thr, min_points)
        if len(views.obj) < need:
            raise InputError(
                f"only {len(views.obj)} view(s) left after outlier rejection; the {model} model "
                f"needs at least {need}"
            )
        if not changed:
            break
    return _final_fit(model, views, image_size, guess, iterations, sigma, need)


@dataclass
class _Views:
    """The views still in the calibration (parallel lists) and what was rejected."""

    names: list[str]
    obj: list[np.ndarray]
    img: list[np.ndarray]
    ids: list[np.ndarray]
    rejected_ids: dict[str, list[int]] = field(init=False)
    rejected_views: list[tuple[str, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.rejected_ids = {n: [] for n in self.names}

    def drop(self, i: int, why: str) -> None:
        """Reject view ``i``."""
        self.rejected_views.append((self.names[i], why))
        for lst in (self.names, self.obj, self.img, self.ids):
            del lst[i]

    def drop_points(self, norms: list[np.ndarray], thr: float, min_points: int) -> bool:
        """Reject the points whose residual norm exceeds ``thr``, and the views left with
        fewer than ``min_points``; whether anything was rejected."""
        changed = False
        for i in range(len(self.obj) - 1, -1, -1):
            keep = norms[i] <= thr
            if np.all(keep):
                continue
            changed = True
            self.rejected_ids[self.names[i]] += self.ids[i][~keep].tolist()
            self.obj[i], self.img[i], self.ids[i] = (
                self.obj[i][keep],
                self.img[i][keep],
                self.ids[i][keep],
            )
            if keep.sum() < min_points:
                self.rejected_views.append((self.names[i], f"only {int(keep.sum())} points left"))
                for lst in (self.names, self.obj, self.img, self.ids):
                    del lst[i]
        return changed


def _residual_stats(
    model: str, views: _Views, K, D, rv, tv, point_k: float
) -> tuple[float, float, list[np.ndarray], np.ndarray, np.ndarray]:
    """Robust residual scale ``sigma`` (px), the point threshold ``point_k * sigma``, each
    view's residual norms, inlier RMS and outlier fraction."""
    obj, img = views.obj, views.img
    res = [img[i] - _project(model, K, D, obj[i], rv[i], tv[i]) for i in range(len(obj))]
    comp = np.concatenate([r.ravel() for r in res])
    sigma = max(1.4826 * float(np.median(np.abs(comp))), 0.01)
    thr = point_k * sigma
    res = [
        _robust_residuals(model, K, D, obj[i], img[i], rv[i], tv[i], thr) for i in range(len(obj))
    ]
    norms = [np.linalg.norm(r, axis=1) for r in res]
    # a view's RMS over its inlier points: gross single-point outliers are handled point by
    # point, without discarding the whole view
    view_rms = np.array(
        [np.sqrt(np.mean(n[n <= thr] ** 2)) if np.any(n <= thr) else np.inf for n in norms]
    )
    out_frac = np.array([np.mean(n > thr) for n in norms])
    return sigma, thr, norms, view_rms, out_frac


def _final_fit(
    model: str,
    views: _Views,
    image_size: tuple[int, int],
    guess: tuple[np.ndarray, np.ndarray] | None,
    iterations: int,
    sigma: float,
    min_views: int = 3,
) -> Calibration:
    """The final solve on the kept views, with the parameters' standard deviations."""
    names, obj, img, ids = views.names, views.obj, views.img, views.ids
    K, D, rv, tv, _ = _solve(model, obj, img, image_size, guess)
    cam_model, dnames = MODELS[model]
    dist = np.asarray(D, dtype=np.float64).ravel()[: len(dnames)]
    keys = ("fx", "fy", "cx", "cy") + dnames
    formal, linearised, jack = _stds(model, K, dist, views, rv, tv, image_size, min_views)
    std = {
        k: float(max(linearised[i], jack[i] if jack is not None else 0.0))
        for i, k in enumerate(keys)
    }
    fits: list[ViewFit] = []
    for i in range(len(obj)):
        r = img[i] - _project(model, K, _full_dist(model, dist), obj[i], rv[i], tv[i])
        fits.append(
            ViewFit(
                names[i],
                ids[i],
                img[i],
                obj[i],
                r,
                np.ravel(rv[i]),
                np.ravel(tv[i]),
                views.rejected_ids[names[i]],
            )
        )
    all_r = np.vstack([v.residual_px for v in fits])
    rms = float(np.sqrt(np.mean(np.sum(all_r**2, axis=1))))
    camera = CameraModel(int(image_size[0]), int(image_size[1]), K, dist, cam_model, rms, std)
    return Calibration(
        camera,
        model,
        fits,
        views.rejected_views,
        std,
        iterations,
        sigma,
        dict(zip(keys, map(float, formal), strict=True)),
        dict(zip(keys, map(float, linearised), strict=True)),
        None if jack is None else dict(zip(keys, map(float, jack), strict=True)),
    )


def _full_dist(model: str, dist: np.ndarray) -> np.ndarray:
    """The coefficients the projection takes (``pinhole4``: k3 = 0 appended)."""
    return np.append(dist, 0.0) if model == "pinhole4" else dist


def _param_vector(K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *np.ravel(dist)], dtype=np.float64)


def _stds(
    model: str,
    K: np.ndarray,
    dist: np.ndarray,
    views: _Views,
    rv: list[np.ndarray],
    tv: list[np.ndarray],
    image_size: tuple[int, int],
    min_views: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Formal, linearised and re-solved leave-one-view-out std of ``fx fy cx cy dist...``."""
    obj, img = views.obj, views.img

    def project(p: np.ndarray, i: int, pose: np.ndarray) -> np.ndarray:
        Kp = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
        return _project(model, Kp, _full_dist(model, p[4:]), obj[i], pose[:3], pose[3:]).ravel()

    poses = [np.concatenate([np.ravel(r), np.ravel(t)]) for r, t in zip(rv, tv, strict=True)]
    formal, linearised = linearised_std(project, _param_vector(K, dist), img, poses)
    nd = dist.size

    def solve(keep: list[int]) -> np.ndarray:
        Kj, Dj, _, _, _ = _solve(
            model,
            [obj[i] for i in keep],
            [img[i] for i in keep],
            image_size,
            (K, _full_dist(model, dist)),
        )
        return _param_vector(Kj, np.ravel(Dj)[:nd])

    try:
        jack = jackknife_std(solve, len(obj), min_views)
    except UserError:  # a subset did not converge: no jackknife
        log.warning("a leave-one-view-out solve did not converge: no jackknife uncertainty")
        jack = None
    return formal, linearised, jack
