"""Vectorised linear Kalman filter and Rauch-Tung-Striebel smoother (array in, array out).

The filter runs ``B`` independent problems at once that share their time axis and their
measurement rows (and usually their transition matrices) but have their own
measurements, measurement variances and process-noise scale: the ``B`` axis holds axes,
targets and candidate process-noise levels of a maximum-likelihood search, so that a
search costs about one pass of Python-level loop. Transitions and process noise may
also be given per problem (``(N, B, n, n)``): candidate models scored in one pass.
Measurements are scalar (one row ``h_k`` per step).

Conventions: step ``k`` first predicts from step ``k-1`` with ``F[k]`` and
``qscale * Qa[k] + Qc[k]`` (not at ``k = 0``, where the prior ``x0, P0`` applies), then
updates with ``z[k]`` where ``valid[k]``. This is filterpy's convention for
``KalmanFilter.rts_smoother`` (``Fs[k]`` moves step ``k-1`` to ``k``).

Memory. Everything per step is handled a block of :data:`BLOCK_STEPS` steps at a time:
process noise, measurements and likelihood terms of the filter, and the smoother's gains.
Per-step matrices may be given as a :class:`StepTable` (one matrix per distinct step and
an index), and per-problem inputs as a :class:`Columns` view of shared columns, so that
the inputs of an hour-long record stay a few numbers per sample. :func:`kalman_smooth`
does not keep the forward pass: it stores the filter's state at the start of each block
(a checkpoint) and, going backwards, re-runs each block from its checkpoint before its
RTS recursion, so that its memory beyond its outputs is a few blocks of moments
(:func:`kalman_checkpoints` and :class:`Checkpoints` split the two halves: candidates
scored in one pass, the chosen ones then smoothed without filtering them again). All of
this gives bit-identical results for any block size (the same operations on the same
numbers; the likelihood sums are accumulated in the order ``numpy.sum`` takes).

One module of about 630 lines: the filter, its likelihood sums and the checkpointed
smoother share the block bookkeeping, and give the same numbers only together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Columns",
    "ForwardPass",
    "KalmanProblem",
    "StepTable",
    "Checkpoints",
    "kalman_checkpoints",
    "kalman_forward",
    "kalman_smooth",
    "rts_backward",
]

LOG2PI = float(np.log(2.0 * np.pi))
#: The smallest concentrated scale (a variance factor: the fitted noise at least a
#: thousandth of the nominal one). The data cannot say more: where the innovations vanish
#: (an exactly constant axis) the ML scale goes to 0, and at a scale of 1e-300 the
#: innovation variances come out of the cancellation of the prior's (about -1e-15 mm^2:
#: negative, the log-likelihood and the checks NaN).
SCALE_MIN = 1e-6


@dataclass
class ForwardPass:
    """Output of :func:`kalman_forward`.

    ``xp, Pp`` predicted and ``xf, Pf`` filtered means ``(N, B, n)`` and covariances
    ``(N, B, n, n)`` (None when not stored). Likelihood sums run over the measurements
    after the first ``n_diffuse`` of each problem: ``sum_logS``, ``sum_nis`` (sum of
    nu^2 / S), ``m`` (their count).
    """

    xp: np.ndarray | None
    Pp: np.ndarray | None
    xf: np.ndarray | None
    Pf: np.ndarray | None
    sum_logS: np.ndarray
    sum_nis: np.ndarray
    m: np.ndarray
    nu: np.ndarray | None = None
    S: np.ndarray | None = None
    alt: ForwardPass | None = None
    """The likelihood sums after another number of first measurements (``n_diffuse_alt``)."""

    def loglik(self) -> np.ndarray:
        """Gaussian log-likelihood of the innovations, per problem ``(B,)``."""
        return -0.5 * (self.sum_logS + self.sum_nis + self.m * LOG2PI)

    def concentrated(self) -> tuple[np.ndarray, np.ndarray]:
        """Profile log-likelihood and ML scale ``c`` when all of R, Q, P0 scale with ``c``
        (at least :data:`SCALE_MIN`).

        Returns ``(loglik, c)``, each ``(B,)``.
        """
        m = np.maximum(self.m, 1)
        c = np.maximum(self.sum_nis / m, SCALE_MIN)  # see SCALE_MIN
        ll = -0.5 * (self.sum_logS + m * np.log(c) + self.sum_nis / c + m * LOG2PI)
        return ll, c


BLOCK_STEPS = 4096  # steps handled at once (process noise, inputs, smoother blocks)
BLOCK_DOUBLES = 1 << 19  # and at most this many numbers per (step x problem x n x n) array


class StepTable:
    """Per-step arrays held once per distinct step: step ``k``'s is ``table[index[k]]``.

    A regularly sampled record has a handful of distinct steps, so its transitions take a
    few matrices and an index instead of one matrix per sample. Indexing with an int or a
    slice gives what the dense ``(N, ...)`` array would (a slice as a new array).
    """

    __slots__ = ("table", "index")

    def __init__(self, table: np.ndarray, index: np.ndarray):
        self.table = np.asarray(table)
        self.index = np.asarray(index, dtype=np.intp).reshape(-1)

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.index.size, *self.table.shape[1:])

    @property
    def ndim(self) -> int:
        return self.table.ndim

    def __len__(self) -> int:
        return self.index.size

    def __getitem__(self, key):
        return self.table[self.index[key]]

    def dense(self) -> np.ndarray:
        """The ``(N, ...)`` array."""
        return self.table[self.index]

    def with_table(self, table: np.ndarray) -> StepTable:
        """The same steps with another table (e.g. an elementwise function of this one)."""
        return StepTable(table, self.index)


class Columns:
    """Columns ``src[:, cols]`` (times ``scale`` per column) without copying ``src``.

    Slicing rows (``view[k0:k1]``) gives that block as an array, ``(k1 - k0, B)``.
    """

    __slots__ = ("src", "cols", "scale")

    def __init__(self, src: np.ndarray, cols: np.ndarray, scale: np.ndarray | None = None):
        self.src = np.asarray(src)
        self.cols = np.asarray(cols, dtype=np.intp).reshape(-1)
        self.scale = None if scale is None else np.asarray(scale, dtype=float).reshape(-1)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.src.shape[0], self.cols.size)

    def __getitem__(self, key):
        if not isinstance(key, slice):
            raise TypeError("Columns supports row slices only")
        out = self.src[key][:, self.cols]
        return out if self.scale is None else out * self.scale[None, :]


@dataclass(frozen=True)
class KalmanProblem:
    """``B`` scalar-measurement filtering problems over ``N`` steps (one time axis).

    Attributes
    ----------
    F, Qa : ndarray or StepTable, shape (N, n, n) or (N, B, n, n)
        Transitions and unit process noise (``F[0]``, ``Qa[0]`` unused); shared by all
        problems, or one per problem (a batch of different models on one time grid, so
        that scoring ``B`` candidate models costs one pass).
    qscale : ndarray, shape (B,)
        Process-noise scale per problem.
    H : ndarray, shape (N, n) or (n,)
        Measurement row per step.
    z, R : ndarray or Columns, shape (N, B)
        Measurements and their variances.
    valid : ndarray of bool or Columns, shape (N, B)
        Whether ``z[k, b]`` is used.
    x0, P0 : ndarray, shapes (B, n), (B, n, n)
        Prior at step 0.
    Qc : ndarray or StepTable, shape (N, n, n), optional
        Additional process noise not scaled by ``qscale``.
    qscale_t : ndarray, shape (N, B), optional
        Per-step factor on ``qscale`` (a time-varying process-noise level: step ``k``
        predicts with ``qscale * qscale_t[k] * Qa[k]``).
    """

    F: np.ndarray | StepTable
    Qa: np.ndarray | StepTable
    qscale: np.ndarray
    H: np.ndarray
    z: np.ndarray | Columns
    R: np.ndarray | Columns
    valid: np.ndarray | Columns
    x0: np.ndarray
    P0: np.ndarray
    Qc: np.ndarray | StepTable | None = None
    qscale_t: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """``(N, B)``: steps and problems."""
        return self.z.shape

    @property
    def n_states(self) -> int:
        return self.x0.shape[1]

    def prior(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of ``x0, P0`` (as float arrays) to run the filter from."""
        return np.array(self.x0, dtype=float), np.array(self.P0, dtype=float)


def _rows(a, k0: int, k1: int) -> np.ndarray:
    return a[k0:k1]


class _Filter:
    """The forward filter of :func:`kalman_forward`, runnable over any range of steps."""

    def __init__(self, problem: KalmanProblem):
        F, Qa, qscale, H = problem.F, problem.Qa, problem.qscale, problem.H
        z, R, valid = problem.z, problem.R, problem.valid
        Qc, qscale_t = problem.Qc, problem.qscale_t
        N, B = z.shape
        self.N, self.B = N, B
        n = F.shape[-1]
        self.n = n
        H = np.asarray(H, dtype=float)
        # a constant unit measurement row (the usual h = e_j): P h and x h are slices
        unit = -1
        if H.ndim == 1 and np.count_nonzero(H) == 1 and H[np.flatnonzero(H)[0]] == 1.0:
            unit = int(np.flatnonzero(H)[0])
        self.unit = unit
        self.H = np.broadcast_to(H, (N, n)) if H.ndim == 1 else H
        self.qs = np.asarray(qscale, dtype=float).reshape(B, 1, 1)
        self.batched = F.ndim == 4
        self.qst = (
            None if qscale_t is None else np.broadcast_to(np.asarray(qscale_t, dtype=float), (N, B))
        )
        self.F, self.Qa, self.Qc = F, Qa, Qc
        self.z, self.R, self.valid = z, R, valid
        self.any_from = valid  # a step with no measurement in any of these is not updated

    def subset(self, cols: np.ndarray) -> _Filter:
        """The same filter on the problems ``cols`` only: the same numbers as those
        problems get in this one's batch (steps where none of this batch's problems has a
        measurement skip the update, which would otherwise re-symmetrise the covariances).
        """

        def steps(a):  # (N, n, n) shared, or (N, B, n, n) per problem
            if a is None or a.ndim != 4:
                return a
            return a.with_table(a.table[:, cols]) if isinstance(a, StepTable) else a[:, cols]

        def columns(a):  # (N, B)
            if isinstance(a, Columns):
                return Columns(a.src, a.cols[cols], None if a.scale is None else a.scale[cols])
            return a[:, cols]

        out = object.__new__(_Filter)
        out.__dict__.update(self.__dict__)
        out.B = cols.size
        out.F, out.Qa, out.Qc = steps(self.F), steps(self.Qa), steps(self.Qc)
        out.qs = self.qs[cols]
        out.qst = None if self.qst is None else self.qst[:, cols]
        out.z, out.R, out.valid = columns(self.z), columns(self.R), columns(self.valid)
        return out

    def process_noise(self, k0: int, k1: int) -> np.ndarray:
        """Process noise of steps ``k0 .. k1 - 1``, ``(k1 - k0, B, n, n)``."""
        Qa, Qc = self.Qa, self.Qc
        Qb = _rows(Qa, k0, k1)
        if Qa.ndim != 4:
            Qb = Qb[:, None]
        if self.qst is not None:
            Qb = (self.qst[k0:k1, :, None, None] * self.qs) * Qb
        else:
            Qb = self.qs[None] * Qb
        if Qc is not None:
            Qcb = _rows(Qc, k0, k1)
            Qb = Qb + (Qcb if Qc.ndim == 4 else Qcb[:, None])
        return Qb

    def valid_rows(self, k0: int, k1: int) -> np.ndarray:
        return np.asarray(self.valid[k0:k1], dtype=bool)

    def run(self, k0, k1, x, P, *, sink=None, off=0, lik=None, ckpt=None):
        """Run steps ``k0 .. k1 - 1`` from ``(x, P)``, the state before step ``k0`` (the
        prior for ``k0 = 0``, else the filtered state of step ``k0 - 1``).

        ``sink = (xp, Pp, xf, Pf, Pfd)`` (entries may be None) receives the moments of
        step ``k`` at row ``k - off`` (``Pfd``: the filtered covariances' diagonals);
        ``lik`` (:class:`_Likelihood`) the innovations; ``ckpt`` (dict) the state before
        each step of its keys. Returns the filtered state of step ``k1 - 1``.
        """
        unit, batched = self.unit, self.batched
        xp_o = Pp_o = xf_o = Pf_o = Pd_o = None
        if sink is not None:
            xp_o, Pp_o, xf_o, Pf_o, Pd_o = sink
        nxf = self.n if xf_o is None else xf_o.shape[-1]
        npd = self.n if Pd_o is None else Pd_o.shape[-1]
        marks = sorted(k for k in (ckpt or {}) if k0 <= k < k1)
        step = max(1, min(BLOCK_STEPS, BLOCK_DOUBLES // (self.B * self.n * self.n)))
        for c0 in range(k0, k1, step):
            c1 = min(k1, c0 + step)
            Fb = _rows(self.F, c0, c1)
            FTb = np.swapaxes(Fb, -1, -2)
            q0 = max(c0, 1)
            Qb = self.process_noise(q0, c1) if c1 > q0 else None
            vb = self.valid_rows(c0, c1)
            zz = np.where(vb, self.z[c0:c1], 0.0)
            Rv = np.where(vb, self.R[c0:c1], np.inf)  # infinite variance: no update
            if self.any_from is self.valid:
                any_valid = vb.any(axis=1)
            else:
                any_valid = np.asarray(self.any_from[c0:c1], dtype=bool).any(axis=1)
            Hb = self.H[c0:c1]
            if lik is not None:
                nu_b = np.zeros((c1 - c0, self.B))
                S_b = np.ones((c1 - c0, self.B))
            for k in range(c0, c1):
                i = k - c0
                if marks and k == marks[0]:
                    ckpt[marks.pop(0)] = (x.copy(), P.copy())
                if k > 0:
                    if batched:
                        x = (x[:, None, :] @ FTb[i])[:, 0]
                    else:
                        x = x @ FTb[i]
                    P = Fb[i] @ P @ FTb[i]
                    P += Qb[k - q0]
                if xp_o is not None:
                    xp_o[k - off] = x
                if Pp_o is not None:
                    Pp_o[k - off] = P
                if any_valid[i]:
                    if unit >= 0:
                        Ph = P[:, :, unit]
                        S = Ph[:, unit] + Rv[i]
                        nu = zz[i] - x[:, unit]
                    else:
                        h = Hb[i]
                        Ph = P @ h
                        S = Ph @ h + Rv[i]
                        nu = zz[i] - x @ h
                    K = Ph / S[:, None]
                    x = x + K * nu[:, None]
                    P = P - K[:, :, None] * Ph[:, None, :]
                    P += P.transpose(0, 2, 1)
                    P *= 0.5
                    if lik is not None:
                        nu_b[i] = nu
                        S_b[i] = S
                if xf_o is not None:
                    xf_o[k - off] = x if nxf == self.n else x[:, :nxf]
                if Pf_o is not None:
                    Pf_o[k - off] = P
                if Pd_o is not None:
                    Pd_o[k - off] = np.diagonal(P, axis1=-2, axis2=-1)[:, :npd]
            if lik is not None:
                lik.add(c0, c1, nu_b, S_b, vb)
        return x, P


class _Likelihood:
    """Likelihood sums of the innovations, accumulated block by block.

    ``numpy.sum(a, axis=0)`` of an ``(N, B)`` array adds the rows in order for ``B > 1``
    (and pairwise for ``B = 1``): the sums here are the same numbers as those of the
    whole record's terms, for any blocks. One problem (or ``keep``): the terms are kept.
    """

    def __init__(self, N: int, B: int, n_diffuse: int, keep: bool, alt: int | None = None):
        self.N, self.B, self.n_diffuse = N, B, n_diffuse
        self.alt = None if alt is None else _Likelihood(N, B, alt, False)
        self.cnt = np.zeros(B, dtype=np.int64)
        self.m = np.zeros(B, dtype=np.int64)
        self.sum_logS = self.sum_nis = None
        self.keep = keep
        self.full = keep or B == 1
        if self.full:
            self.logS = np.zeros((N, B))
            self.nis = np.zeros((N, B))
        if keep:
            self.nu = np.zeros((N, B))
            self.S = np.ones((N, B))
            self.valid = np.zeros((N, B), dtype=bool)

    def add(self, c0, c1, nu, S, valid):
        if self.alt is not None:
            self.alt.add(c0, c1, nu, S, valid)
        count = self.cnt + np.cumsum(valid, axis=0) - 1
        if c1 > c0:
            self.cnt = count[-1] + 1
        use = valid & (count >= self.n_diffuse)
        S_use = np.where(use, S, 1.0)
        with np.errstate(invalid="ignore"):  # S <= 0: a numerically broken problem (NaN)
            lt = np.log(S_use)
        nt = np.where(use, nu * nu / S_use, 0.0)
        self.m += np.sum(use, axis=0)
        if self.keep:
            self.nu[c0:c1], self.S[c0:c1], self.valid[c0:c1] = nu, S, valid
        if self.full:
            self.logS[c0:c1], self.nis[c0:c1] = lt, nt
        elif self.sum_logS is None:
            self.sum_logS, self.sum_nis = np.sum(lt, axis=0), np.sum(nt, axis=0)
        else:
            self.sum_logS = np.sum(np.concatenate([self.sum_logS[None], lt]), axis=0)
            self.sum_nis = np.sum(np.concatenate([self.sum_nis[None], nt]), axis=0)

    def result(self, moments=(None, None, None, None)) -> ForwardPass:
        if self.full:
            sum_logS, sum_nis = np.sum(self.logS, axis=0), np.sum(self.nis, axis=0)
        elif self.sum_logS is None:
            sum_logS = sum_nis = np.zeros(self.B)
        else:
            sum_logS, sum_nis = self.sum_logS, self.sum_nis
        nu = S = None
        if self.keep:
            nu = np.where(self.valid, self.nu, np.nan)
            S = np.where(self.valid, self.S, np.nan)
        alt = None if self.alt is None else self.alt.result()
        return ForwardPass(*moments, sum_logS, sum_nis, self.m.astype(float), nu, S, alt)


def kalman_forward(
    problem: KalmanProblem,
    *,
    store: bool = True,
    n_diffuse: int = 0,
    store_innovations: bool = False,
    n_diffuse_alt: int | None = None,
) -> ForwardPass:
    """Run the ``B`` scalar-measurement Kalman filters of ``problem`` over its ``N`` steps.

    Parameters
    ----------
    problem : KalmanProblem
        Models, measurements and priors.
    store : bool
        Keep predicted and filtered moments (needed by :func:`rts_backward`; memory
        grows with ``N``: :func:`kalman_smooth` does without).
    n_diffuse : int
        Number of first measurements per problem excluded from the likelihood.
    store_innovations : bool
        Keep innovations ``nu`` and their variances ``S`` ``(N, B)`` (NaN when unused).
    n_diffuse_alt : int, optional
        Also the likelihood sums after that many first measurements (:attr:`ForwardPass.alt`).
    """
    N, B = problem.shape
    n = problem.n_states
    flt = _Filter(problem)
    lik = _Likelihood(N, B, n_diffuse, store_innovations, n_diffuse_alt)
    x, P = problem.prior()
    if store:
        xp = np.empty((N, B, n))
        Pp = np.empty((N, B, n, n))
        xf = np.empty((N, B, n))
        Pf = np.empty((N, B, n, n))
        flt.run(0, N, x, P, sink=(xp, Pp, xf, Pf, None), lik=lik)
        return lik.result((xp, Pp, xf, Pf))
    flt.run(0, N, x, P, lik=lik)
    return lik.result()


def _gains(F, Pf: np.ndarray, Pp_next: np.ndarray, b0: int, b1: int):
    """Smoother gains ``C_k = Pf_k F_{k+1}^T Pp_{k+1}^{-1}`` of steps ``b0 .. b1 - 1``:
    ``(C, C^T)``, from ``Pf`` of those steps and ``Pp_next`` of the steps after them."""
    Fb = _rows(F, b0 + 1, b1 + 1)
    A = (Fb if F.ndim == 4 else Fb[:, None]) @ Pf
    try:
        Ct = np.linalg.solve(Pp_next, A)
    except np.linalg.LinAlgError:
        Ct = np.linalg.pinv(Pp_next, hermitian=True) @ A
    return np.swapaxes(Ct, -1, -2), Ct


def _gain_blocks(N: int) -> list[tuple[int, int]]:
    """The smoother's blocks ``(b0, b1)``, last first: gains of steps ``b0 .. b1 - 1``."""
    return [(max(0, b1 - BLOCK_STEPS), b1) for b1 in range(N - 1, 0, -BLOCK_STEPS)]


def rts_backward(F: np.ndarray | StepTable, fp: ForwardPass) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother over a stored :class:`ForwardPass`.

    Returns smoothed means ``(N, B, n)`` and covariances ``(N, B, n, n)``.
    """
    xp, Pp, xf, Pf = fp.xp, fp.Pp, fp.xf, fp.Pf
    if xp is None:
        raise ValueError("the forward pass was run with store=False")
    N = xf.shape[0]
    xs = xf.copy()
    Ps = Pf.copy()
    # gains a block of steps at once (they depend only on the forward pass)
    for b0, b1 in _gain_blocks(N):
        C, Ct = _gains(F, Pf[b0:b1], Pp[b0 + 1 : b1 + 1], b0, b1)
        for k in range(b1 - 1, b0 - 1, -1):
            Ck = C[k - b0]
            dx = xs[k + 1] - xp[k + 1]
            xs[k] = xf[k] + (Ck @ dx[..., None])[..., 0]
            dP = Ps[k + 1] - Pp[k + 1]
            Pk = Pf[k] + Ck @ dP @ Ct[k - b0]
            Ps[k] = 0.5 * (Pk + np.swapaxes(Pk, -1, -2))
    return xs, Ps


def kalman_smooth(
    problem: KalmanProblem,
    *,
    n_diffuse: int = 0,
    smoothed: bool = True,
    states: int | None = None,
    store_innovations: bool = False,
) -> tuple[ForwardPass, np.ndarray, np.ndarray]:
    """Forward filter and RTS smoother in memory that does not grow with ``N`` (but for
    the outputs): the same numbers as :func:`rts_backward` of :func:`kalman_forward`.

    ``n_diffuse`` as in :func:`kalman_forward`; ``smoothed=False`` gives the filter's
    moments, ``states`` keeps the first that many states (default: all);
    ``store_innovations`` keeps the innovations and their variances in ``fp`` (``nu``,
    ``S``, as :func:`kalman_forward`).

    The forward pass keeps only its state at the start of each smoother block
    (:data:`BLOCK_STEPS` steps); the backward pass re-runs each block from there (the
    last block is kept from the forward pass), then runs the RTS recursion over it.

    Returns
    -------
    fp : ForwardPass
        Likelihood sums (no moments).
    xs : ndarray, shape (N, B, states)
        Smoothed (or filtered) means.
    Ps : ndarray, shape (N, B, states)
        The diagonals of their covariances.
    """
    if not smoothed:
        N, B = problem.shape
        ns = problem.n_states if states is None else int(states)
        lik = _Likelihood(N, B, n_diffuse, store_innovations)
        xs = np.empty((N, B, ns))
        Pd = np.empty((N, B, ns))
        _Filter(problem).run(0, N, *problem.prior(), sink=(None, None, xs, None, Pd), lik=lik)
        return lik.result(), xs, Pd
    ck = kalman_checkpoints(problem, n_diffuse=n_diffuse, store_innovations=store_innovations)
    return (ck.fp, *ck.smooth(states=states))


KEEP_LAST_BYTES = 64 << 20  # checkpointed pass: keep its last block's moments up to this


def kalman_checkpoints(
    problem: KalmanProblem, *, n_diffuse: int = 0, store_innovations: bool = False
) -> Checkpoints:
    """The forward pass of :func:`kalman_smooth`: likelihood sums and checkpoints, from
    which :meth:`Checkpoints.smooth` smooths all problems or some of them (candidates
    scored in one pass, the chosen ones smoothed without filtering them again).
    ``store_innovations`` as in :func:`kalman_forward`."""
    N, B = problem.shape
    n = problem.n_states
    flt = _Filter(problem)
    lik = _Likelihood(N, B, n_diffuse, store_innovations)
    x, P = problem.prior()
    blocks = _gain_blocks(N)
    b_last = blocks[0][0] if blocks else 0
    L = min(N, BLOCK_STEPS + 1)
    ckpt: dict[int, tuple[np.ndarray, np.ndarray] | None] = {b0: None for b0, _ in blocks}
    ckpt[b_last] = None
    x, P = flt.run(0, b_last, x, P, lik=lik, ckpt=ckpt)
    buf = None
    if L * B * (2 * n + 2 * n * n) * 8 <= KEEP_LAST_BYTES:
        buf = _buffers(L, B, n)
        flt.run(b_last, N, x, P, sink=(*buf, None), off=b_last, lik=lik)
    else:  # the last block is re-run as the others
        ckpt[b_last] = (x.copy(), P.copy())
        flt.run(b_last, N, x, P, lik=lik)
    return Checkpoints(lik.result(), flt, blocks, ckpt, buf)


def _buffers(L: int, B: int, n: int):
    return (
        np.empty((L, B, n)),
        np.empty((L, B, n, n)),
        np.empty((L, B, n)),
        np.empty((L, B, n, n)),
    )


class Checkpoints:
    """A forward pass's likelihood (:attr:`fp`) and what :meth:`smooth` needs."""

    def __init__(self, fp, flt, blocks, ckpt, buf):
        self.fp = fp
        self._flt, self._blocks, self._ckpt, self._buf = flt, blocks, ckpt, buf

    def smooth(
        self, cols: np.ndarray | None = None, states: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Smoothed means ``(N, B', states)`` and their variances of the problems ``cols``
        (default: all), the same numbers as they get in the whole pass's smoother (see
        :meth:`_Filter.subset`). Once only (it re-uses the stored moments' memory)."""
        if self._ckpt is None:
            raise RuntimeError("Checkpoints.smooth runs once")
        flt, blocks, buf = self._flt, self._blocks, self._buf
        ckpt = self._ckpt
        self._ckpt = self._buf = None
        if cols is not None:
            cols = np.asarray(cols, dtype=np.intp)
            flt = flt.subset(cols)
            ckpt = {k: (v[0][cols], v[1][cols]) for k, v in ckpt.items() if v is not None}
            if buf is not None:
                buf = tuple(a[:, cols] for a in buf)
        N, B, n = flt.N, flt.B, flt.n
        ns = n if states is None else int(states)
        b_last = blocks[0][0] if blocks else 0
        L = min(N, BLOCK_STEPS + 1)
        if buf is None:
            buf = _buffers(L, B, n)
            xc, Pc = ckpt[b_last]
            flt.run(b_last, N, xc, Pc, sink=(*buf, None), off=b_last)
        xs = np.empty((N, B, ns))
        Pd = np.empty((N, B, ns))
        xp_b, Pp_b, xf_b, Pf_b = buf
        j = N - 1 - b_last
        x_next, P_next = xf_b[j].copy(), Pf_b[j].copy()
        xs[N - 1] = x_next[..., :ns]
        Pd[N - 1] = np.diagonal(P_next, axis1=-2, axis2=-1)[..., :ns]
        for i_blk, (b0, b1) in enumerate(blocks):
            if i_blk > 0:
                xc, Pc = ckpt[b0]
                flt.run(b0, b1 + 1, xc, Pc, sink=(*buf, None), off=b0)
            m = b1 - b0
            C, Ct = _gains(flt.F, Pf_b[:m], Pp_b[1 : m + 1], b0, b1)
            for k in range(b1 - 1, b0 - 1, -1):
                i = k - b0
                Ck = C[i]
                dx = x_next - xp_b[i + 1]
                x_next = xf_b[i] + (Ck @ dx[..., None])[..., 0]
                dP = P_next - Pp_b[i + 1]
                Pk = Pf_b[i] + Ck @ dP @ Ct[i]
                P_next = 0.5 * (Pk + np.swapaxes(Pk, -1, -2))
                xs[k] = x_next[..., :ns]
                Pd[k] = np.diagonal(P_next, axis1=-2, axis2=-1)[..., :ns]
        return xs, Pd
