"""Small dense linear algebra for the per-step hot paths, compiled with numba.

SciPy's triangular solve costs about a millisecond per call on the small
matrices of a belief (LAPACK call overhead), which made the KL divergence the
most expensive part of an episode. These kernels do the same arithmetic --
Cholesky factorisation and forward substitution -- without the overhead.
Forward substitution with a factor against itself gives the identity
exactly, so ``KL(p, p)`` is exactly 0.

The controller's compiled kernels (:mod:`evtele.control._kernels`) call
:func:`cholesky_lower`, :func:`forward_substitution` and
:func:`euler_step_jacobians` too. Numba's on-disk cache of a kernel does not
notice a change to a function it calls from another file (numba issue
#1833), so after editing one of these three, delete
``evtele/control/__pycache__/_kernels.*.nb[ic]`` (or touch ``_kernels.py``).
"""

from __future__ import annotations

import math

import numpy as np

from evtele._jit import njit

__all__ = [
    "cholesky_lower",
    "euler_step",
    "euler_step_jacobians",
    "euler_step_with_jacobians",
    "ekf_time_update",
    "symmetrize",
    "forward_substitution",
    "joseph_update_kernel",
    "joint_measurement_update",
    "equal_vectors",
    "equal_beliefs",
    "kl_gaussian_kernel",
    "mahalanobis_sq_kernel",
    "propagate_cov",
]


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
def forward_substitution(L: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """``out = L^-1 b`` for a lower triangular ``L``; ``out`` may be ``b`` (in place)."""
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
        forward_substitution(L2, col, res)
        for i in range(n):
            trace += res[i] * res[i]
    for i in range(n):
        col[i] = mu2[i] - mu1[i]
    forward_substitution(L2, col, res)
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
    forward_substitution(L, d, res)
    s = 0.0
    for i in range(n):
        s += res[i] * res[i]
    return s, 0


@njit(cache=True)
def euler_step_jacobians(dt, da_dq, da_dv, minv, Fx, Fu) -> None:
    """``Fx [nx,nx]``, ``Fu [nx,nu]`` of semi-implicit Euler from ABA derivatives.

    ``v+ = v + dt a``, ``q+ = q + dt v+``: velocity rows
    ``[dt da_dq, I + dt da_dv | dt M^-1]``; position rows ``dt`` times those plus ``[I, 0 | 0]``.
    """
    nv = minv.shape[0]
    nq = Fx.shape[1] - nv
    for i in range(nv):
        for j in range(nq):
            Fx[nq + i, j] = dt * da_dq[i, j]
        for j in range(nv):
            Fx[nq + i, nq + j] = dt * da_dv[i, j]
        Fx[nq + i, nq + i] += 1.0
        for j in range(nv):
            Fu[nq + i, j] = dt * minv[i, j]
    for i in range(nq):
        for j in range(nq + nv):
            Fx[i, j] = dt * Fx[nq + i, j]
        Fx[i, i] += 1.0
        for j in range(nv):
            Fu[i, j] = dt * Fu[nq + i, j]


@njit(cache=True)
def propagate_cov(Fx, P, Q, out) -> None:
    """``out = Fx P Fx' + Q``, exactly symmetric."""
    n = P.shape[0]
    T = Fx @ P
    for i in range(n):
        for j in range(i + 1):
            s = Q[i, j]
            for k in range(n):
                s += T[i, k] * Fx[j, k]
            out[i, j] = s
    for i in range(n):
        for j in range(i + 1, n):
            out[i, j] = out[j, i]


@njit(cache=True)
def joseph_update_kernel(mean, P, innov, H, R, mean_out, P_out) -> bool:
    """Kalman measurement update in Joseph form; False if ``H P H' + R`` is not PD.

    ``K = P H' S^-1`` through the Cholesky factor of ``S``;
    ``P+ = (I - K H) P (I - K H)' + K R K'``, exactly symmetric.
    """
    n = P.shape[0]
    m = H.shape[0]
    PHt = P @ H.T
    S = H @ PHt + R
    for i in range(m):
        for j in range(i):
            a = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = a
            S[j, i] = a
    L = np.empty((m, m))
    if not cholesky_lower(S, L):
        return False
    # K' = S^-1 (P H')' : solve L L' K' = PHt' column by column
    Kt = np.empty((m, n))
    y = np.empty(m)
    for c in range(n):
        for i in range(m):
            s = PHt[c, i]
            for k in range(i):
                s -= L[i, k] * y[k]
            y[i] = s / L[i, i]
        for i in range(m - 1, -1, -1):
            s = y[i]
            for k in range(i + 1, m):
                s -= L[k, i] * Kt[k, c]
            Kt[i, c] = s / L[i, i]
    K = Kt.T.copy()
    for i in range(n):
        s = mean[i]
        for j in range(m):
            s += K[i, j] * innov[j]
        mean_out[i] = s
    A = -K @ H
    for i in range(n):
        A[i, i] += 1.0
    M = A @ P @ A.T + K @ R @ K.T
    for i in range(n):
        for j in range(n):
            P_out[i, j] = 0.5 * (M[i, j] + M[j, i])
    return True


@njit(cache=True)
def joint_measurement_update(mean, P, y, H, R, mean_out, P_out, sym_out) -> bool:
    """The EKF's update with joint-position measurements ``y = q + w`` in one call:
    the innovation ``y - mean[:ny]``, :func:`joseph_update_kernel`, then
    :func:`symmetrize` of its covariance into ``sym_out`` (what a belief stores): the
    same operations as numpy's ``y - q``, the kernel, and ``Gaussian``'s
    symmetrisation one after the other. False if ``H P H' + R`` is not PD."""
    ny = y.shape[0]
    innov = np.empty(ny)
    for i in range(ny):
        innov[i] = y[i] - mean[i]
    if not joseph_update_kernel(mean, P, innov, H, R, mean_out, P_out):
        return False
    symmetrize(P_out, sym_out)
    return True


@njit(cache=True)
def equal_vectors(a, b) -> bool:
    """``bool((a == b).all())`` for two vectors of one length (NaN unequal, -0.0 == 0.0),
    stopping at the first difference."""
    for i in range(a.shape[0]):
        if not (a[i] == b[i]):
            return False
    return True


@njit(cache=True)
def equal_beliefs(a, b, A, B) -> bool:
    """:func:`equal_vectors` of two means ``a``, ``b``, then of two covariances ``A``,
    ``B`` of one shape (one call)."""
    if not equal_vectors(a, b):
        return False
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            if not (A[i, j] == B[i, j]):
                return False
    return True


@njit(cache=True)
def symmetrize(S, out) -> None:
    """``out = (S + S') * 0.5`` element by element: exactly symmetric, and the same
    numbers as numpy's ``(S + S.T) * 0.5`` (one addition, one multiplication each)."""
    n = S.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = (S[i, j] + S[j, i]) * 0.5


@njit(cache=True)
def euler_step_with_jacobians(dt, q, v, ddq, da_dq, da_dv, minv, x_next, Fx, Fu) -> None:
    """Semi-implicit Euler ``v+ = v + dt a``, ``q+ = q + dt v+`` into ``x_next [nx]``
    (``nq == nv``), and its Jacobians as :func:`euler_step_jacobians`.

    The same operations in the same order as numpy's ``a * dt + v``, ``v+ * dt + q``.
    """
    nv = v.shape[0]
    for i in range(nv):
        x_next[nv + i] = ddq[i] * dt + v[i]
    for i in range(nv):
        x_next[i] = x_next[nv + i] * dt + q[i]
    euler_step_jacobians(dt, da_dq, da_dv, minv, Fx, Fu)


@njit(cache=True)
def euler_step(dt, q, v, a, x_next) -> None:
    """Semi-implicit Euler into ``x_next [nx]`` (``nq == nv``): ``v + a dt``, then
    ``q + v+ dt``, the same operations as numpy's."""
    nv = v.shape[0]
    for i in range(nv):
        x_next[nv + i] = v[i] + a[i] * dt
    for i in range(nv):
        x_next[i] = q[i] + x_next[nv + i] * dt


@njit(cache=True)
def ekf_time_update(dt, q, v, ddq, da_dq, da_dv, minv, P, Q, x_next, Fx, Fu, P_next) -> None:
    """The EKF's time update in one call: :func:`euler_step_with_jacobians` into
    ``x_next``, ``Fx``, ``Fu``, then :func:`propagate_cov` ``P_next = Fx P Fx' + Q``
    (the same operations as the two called one after the other)."""
    euler_step_with_jacobians(dt, q, v, ddq, da_dq, da_dv, minv, x_next, Fx, Fu)
    propagate_cov(Fx, P, Q, P_next)
