"""Standard deviations of calibrated intrinsics that hold on real views.

The Gauss-Newton covariance that ``cv2.calibrateCameraExtended`` reports,
``sigma^2 (J^T J)^-1`` with ``sigma^2`` the residual variance, assumes every residual is an
independent error. On real views it is not: a board that is not flat, uneven lighting or a
view's own blur shift all of that view's corners together, and the formal standard deviations
come out 1.3-3.8x smaller than the spread of leave-one-view-out solutions (OpenCV's 13-view
sample: cx 3.8x, k1 2.2x). Two estimates that treat each view's residuals as one draw,
whatever their correlation, are computed here:

- :func:`linearised_std` returns the formal one and the *linearised leave-one-view-out*
  (one-step jackknife) one: without view ``v`` the solution moves by ``-(S - S_v)^-1 h_v``,
  ``S`` the Schur complement of the views' poses in ``J^T J``, ``S_v`` view ``v``'s part of it
  and ``h_v`` its gradient ``J^T r`` with its pose projected out; the jackknife variance of
  these moves is ``(G - 1) / G sum (d_v - mean d)^2``. (The plain view-clustered sandwich,
  ``S^-1 sum h_v h_v^T S^-1``, is 1.3x too small on 12-view synthetic sets: each view's
  residuals are shrunk by its own fit; the one-step jackknife removes that.) Linearised, it
  costs no extra solve;
- :func:`jackknife_std`, the delete-one-view (or delete-a-group, for many views) jackknife
  with every solution re-solved: ``sqrt((g - 1) / g sum (theta_i - mean)^2)``. Where the
  problem is close to linear the two agree; where they differ by more than 1.5x a parameter is
  poorly determined (the linearisation does not hold) and the calibration report says so.

The calibration states 3-sigma intervals with the larger of the two.

References
----------
Efron, B. and Stein, C. (1981). The jackknife estimate of variance. Annals of Statistics 9(3).
Cameron, A. C. and Miller, D. L. (2015). A practitioner's guide to cluster-robust inference.
Journal of Human Resources 50(2).
Hartley, R. and Zisserman, A. (2004). Multiple View Geometry, 2nd ed., appendix 6 (sparse
Levenberg-Marquardt and the Schur complement).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["linearised_std", "jackknife_std", "MAX_JACKKNIFE_GROUPS"]

#: more views than this are jackknifed in this many groups (delete-a-group)
MAX_JACKKNIFE_GROUPS = 30

Project = Callable[[np.ndarray, int, np.ndarray], np.ndarray]


def _jacobian(
    f: Callable[[np.ndarray], np.ndarray], p0: np.ndarray, r0: np.ndarray, floor: float
) -> np.ndarray:
    J = np.zeros((r0.size, p0.size))
    for k in range(p0.size):
        h = 1e-6 * max(abs(float(p0[k])), floor)
        dp = p0.copy()
        dp[k] += h
        J[:, k] = (f(dp) - r0) / h
    return J


def linearised_std(
    project: Project,
    params: np.ndarray,
    observed: Sequence[np.ndarray],
    poses: Sequence[np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Formal and linearised leave-one-view-out standard deviations of the intrinsics.

    Parameters
    ----------
    project : callable
        ``project(params, view_index, pose) -> (2 N,)`` projected points of a view, ``pose`` the
        view's ``(rvec, tvec)`` as 6 numbers.
    params : ndarray
        ``(P,)`` the free intrinsic parameters at the solution.
    observed : list of ndarray
        ``(N_v, 2)`` detected points of each view.
    poses : list of ndarray
        ``(6,)`` each view's pose at the solution.

    Returns
    -------
    formal, linearised : ndarray
        ``(P,)`` each.
    """
    p0 = np.asarray(params, dtype=np.float64)
    P = p0.size
    S = np.zeros((P, P))
    hs, Ss = [], []
    ssr, nres = 0.0, 0
    for i, pose in enumerate(poses):
        pose = np.asarray(pose, dtype=np.float64)
        r0 = project(p0, i, pose)
        res = np.asarray(observed[i], dtype=np.float64).ravel() - r0
        ssr += float(res @ res)
        nres += res.size
        A = _jacobian(lambda p, i=i, pose=pose: project(p, i, pose), p0, r0, 1.0)
        E = _jacobian(lambda q, i=i: project(p0, i, q), pose, r0, 1e-3)
        W = A.T @ E
        V = E.T @ E
        Sv = A.T @ A - W @ np.linalg.solve(V, W.T)
        S += Sv
        Ss.append(Sv)
        hs.append(A.T @ res - W @ np.linalg.solve(V, E.T @ res))
    G = len(poses)
    Si = np.linalg.pinv(S)
    dof = max(nres - P - 6 * G, 1)
    formal = np.sqrt(np.clip(np.diag(Si) * (ssr / dof), 0, None))
    # one-step (linearised) delete-one-view jackknife: without view v the solution moves by
    # -(S - S_v)^-1 h_v
    d = np.array([-np.linalg.pinv(S - Sv) @ h for Sv, h in zip(Ss, hs, strict=True)])
    linearised = np.sqrt((G - 1) / G * np.sum((d - d.mean(axis=0)) ** 2, axis=0))
    return formal, linearised


def jackknife_std(
    solve: Callable[[list[int]], np.ndarray],
    n_views: int,
    min_views: int,
    max_groups: int = MAX_JACKKNIFE_GROUPS,
) -> np.ndarray | None:
    """Delete-one-view (or delete-a-group) jackknife standard deviation.

    Parameters
    ----------
    solve : callable
        ``solve(view_indices) -> (P,)`` parameters from those views alone.
    n_views : int
    min_views : int
        Fewest views a solve needs: None is returned when leaving a group out goes below it.
    max_groups : int
        More views than this are split into this many groups (round robin), one left out at a
        time.

    Returns
    -------
    ndarray or None
    """
    g = min(n_views, max_groups)
    groups = [list(range(k, n_views, g)) for k in range(g)]
    if g < 3 or n_views - max(len(x) for x in groups) < min_views:
        return None
    thetas = []
    for left in groups:
        keep = [i for i in range(n_views) if i not in set(left)]
        thetas.append(np.asarray(solve(keep), dtype=np.float64))
    T = np.vstack(thetas)
    return np.sqrt((g - 1) / g * np.sum((T - T.mean(axis=0)) ** 2, axis=0))
