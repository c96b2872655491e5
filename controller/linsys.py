"""Continuous linear systems as ``(a, b, c, d)`` tuples of 2-D arrays: building blocks of the
MRAC's filter bank and specimen model (construction, series/parallel connection, frequency
response)."""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.signal

__all__ = ["fanout", "freq", "parallel", "series", "ss", "tf"]


def ss(a, b, c, d=0.0):
    """The system ``(a, b, c, d)`` with every matrix 2-D (``d`` broadcast to outputs x inputs)."""
    a = np.atleast_2d(np.asarray(a, float))
    b = np.asarray(b, float).reshape(a.shape[0], -1)
    c = np.asarray(c, float).reshape(-1, a.shape[0])
    d = np.asarray(d, float).reshape(c.shape[0], b.shape[1])
    return a, b, c, d


def tf(num, den):
    """The state-space realisation of the transfer function ``num / den``."""
    return ss(*scipy.signal.tf2ss(num, den))


def series(s1, s2):
    """``y = s2(s1(u))`` for single-input single-output blocks."""
    a1, b1, c1, d1 = s1
    a2, b2, c2, d2 = s2
    n1, n2 = a1.shape[0], a2.shape[0]
    a = np.zeros((n1 + n2, n1 + n2))
    a[:n1, :n1] = a1
    a[n1:, :n1] = b2 @ c1
    a[n1:, n1:] = a2
    b = np.vstack([b1, b2 @ d1])
    c = np.hstack([d2 @ c1, c2])
    return a, b, c, d2 @ d1


def fanout(base, filters):
    """Single input through ``base``, then each of ``filters`` in parallel (SIMO)."""
    parts = [series(base, f) for f in filters]
    nb = base[0].shape[0]  # the states of ``base`` come first in each series system: shared
    n = nb + sum(p[0].shape[0] - nb for p in parts)
    a = np.zeros((n, n))
    a[:nb, :nb] = parts[0][0][:nb, :nb]
    b = np.zeros((n, 1))
    b[:nb] = parts[0][1][:nb]
    c = np.zeros((len(parts), n))
    d = np.zeros((len(parts), 1))
    i = nb
    for k, p in enumerate(parts):
        m = p[0].shape[0] - nb
        a[i : i + m, :nb] = p[0][nb:, :nb]
        a[i : i + m, i : i + m] = p[0][nb:, nb:]
        b[i : i + m] = p[1][nb:]
        c[k, :nb] = p[2][0, :nb]
        c[k, i : i + m] = p[2][0, nb:]
        d[k] = p[3][0]
        i += m
    return a, b, c, d


def parallel(s1, s2):
    """Same input into ``s1`` and ``s2``; outputs stacked."""
    a = scipy.linalg.block_diag(s1[0], s2[0])
    b = np.vstack([s1[1], s2[1]])
    c = scipy.linalg.block_diag(s1[2], s2[2])
    d = np.vstack([s1[3], s2[3]])
    return a, b, c, d


def freq(sys, f_hz):
    """Frequency response (first output, first input) at ``f_hz``, complex."""
    a, b, c, d = sys
    out = np.empty(np.size(f_hz), complex)
    eye = np.eye(a.shape[0])
    for i, f in enumerate(np.atleast_1d(f_hz)):
        out[i] = (c @ np.linalg.solve(2j * np.pi * f * eye - a, b) + d)[0, 0]
    return out
