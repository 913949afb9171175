"""Small dense linear algebra for the per-step hot paths, compiled with numba.

SciPy's triangular solve costs about a millisecond per call on the small
matrices of a belief (LAPACK call overhead), which made the KL divergence the
most expensive part of an episode. These kernels do the same arithmetic --
Cholesky factorisation and forward substitution -- without the overhead.
Forward substitution with a factor against itself gives the identity
exactly, so ``KL(p, p)`` is exactly 0.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["cholesky_lower", "kl_gaussian_kernel", "mahalanobis_sq_kernel"]


@njit(cache=True)
def cholesky_lower(A: np.ndarray, L: np.ndarray) -> bool:
    """Lower Cholesky factor of ``A`` into ``L``; False if ``A`` is not PD."""
    n = A.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not (s > 0.0):
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        for j in range(i + 1, n):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def _forward(L: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    n = L.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * out[k]
        out[i] = s / L[i, i]


@njit(cache=True)
def kl_gaussian_kernel(mu1, S1, mu2, S2) -> tuple[float, int]:
    """``KL(N(mu1,S1) || N(mu2,S2))`` of eq. (13) and a status.

    status 0: ok; 1: S2 not PD; 2: S1 not PD (then the value is +inf).
    """
    n = mu1.shape[0]
    L1 = np.empty((n, n))
    L2 = np.empty((n, n))
    if not cholesky_lower(S2, L2):
        return math.nan, 1
    if not cholesky_lower(S1, L1):
        return math.inf, 2
    # tr(S2^-1 S1) = ||L2^-1 L1||_F^2, column by column
    col = np.empty(n)
    res = np.empty(n)
    trace = 0.0
    for j in range(n):
        for i in range(n):
            col[i] = L1[i, j]
        _forward(L2, col, res)
        for i in range(n):
            trace += res[i] * res[i]
    for i in range(n):
        col[i] = mu2[i] - mu1[i]
    _forward(L2, col, res)
    maha = 0.0
    logdet = 0.0
    for i in range(n):
        maha += res[i] * res[i]
        logdet += math.log(L1[i, i]) - math.log(L2[i, i])
    kl = 0.5 * (trace + maha - n - 2.0 * logdet)
    return max(kl, 0.0), 0


@njit(cache=True)
def mahalanobis_sq_kernel(d, S) -> tuple[float, int]:
    """``d' S^-1 d`` through the Cholesky factor of ``S``; status 1 if S is not PD."""
    n = d.shape[0]
    L = np.empty((n, n))
    if not cholesky_lower(S, L):
        return math.nan, 1
    res = np.empty(n)
    _forward(L, d, res)
    s = 0.0
    for i in range(n):
        s += res[i] * res[i]
    return s, 0
