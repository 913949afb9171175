"""Compiled knot choice for the compact policy encodings (numba, ``cache=True``).

:func:`evtele.policy_codec.choose_knots` tries a segment ``[a, b]`` of a
policy's nominal series some 400 times per policy and ``auto`` encodes each
new policy with six tolerances: as numpy calls on segments of a few dozen
rows, that was two thirds of the paper episode's loop. :func:`choose_knots_kernel`
runs the same greedy search (doubling, then bisection) in one compiled call.

The knots must be the ones the numpy reference picks, because they decide the
bytes on the wire and the policy the robot runs. The interpolation error is
computed with the reference's operations in its order (``(s_a + (s_b - s_a) w)
- s_t``, ``w = t / (b - a)``), but a sum of products may round differently
from numpy's reduction. So each comparison against a tolerance is decided only
when it is clear by a margin (``1e-12`` relative, against a rounding
difference of at most ``nx`` ulps); when one is not, the kernel says so and
the caller runs the numpy reference for that policy.
"""

from __future__ import annotations

import math

import numpy as np

from evtele._jit import njit

__all__ = ["choose_knots_kernel", "from_knots_kernel", "FITS", "FAILS", "UNSURE"]

FAILS, FITS, UNSURE = 0, 1, 2
_MARGIN = 1e-12


@njit(cache=True)
def _fits(
    series, a, b, tol, nF, n_rel, nu, nx, floor, u_floor, rmax, w, E, X, thr, d, clear
):  # pragma: no cover - compiled
    """FITS, FAILS or UNSURE for the segment ``[a, b]`` (the reference's ``fits``).

    ``rmax [t, j]``: the largest ``|series[a .. a+t, j]|`` (filled by the caller); ``w``,
    ``E``, ``X``, ``thr``, ``d``, ``clear``: scratch. Each comparison is made with the same
    operations on the same numbers whatever the order; the result does not
    depend on the order either (FAILS if any comparison of a part fails,
    UNSURE if none fails and one is too close to call), so the loops run
    row by row, the middle row first (where a segment that fails mostly does).
    """
    L = b - a + 1
    denom = float(b - a)
    for t in range(L):
        w[t] = t / denom
    unsure = False
    for j in range(n_rel):
        m = rmax[L - 1, j]
        ref = m if m > floor[j] else floor[j]
        thr[j] = tol * ref
        d[j] = series[b, j] - series[a, j]
        # Every |s_a|, |s_t| <= m and |dw| <= |d| <= 2 m: ``near`` below is at most
        # _MARGIN (4 m + thr) times (1 + u)^6, which the factor covers while the
        # numbers stay normal (else no shortcut); a gap below -that fits for certain.
        cm = _MARGIN * (4.0 * m + thr[j]) * (1.0 + 1e-9)
        clear[j] = -cm if cm > 1e-290 else -np.inf
    # the middle row first: a failing segment mostly fails there (any failure decides)
    t = L // 2
    wt = w[t]
    for j in range(n_rel):
        s0 = series[a, j]
        dw = d[j] * wt
        st = series[a + t, j]
        e = abs((s0 + dw) - st)
        if e - thr[j] > _MARGIN * (abs(s0) + abs(dw) + abs(st) + thr[j]):
            return FAILS
    for t in range(L):
        wt = w[t]
        for j in range(n_rel):
            s0 = series[a, j]
            dw = d[j] * wt
            st = series[a + t, j]
            e = abs((s0 + dw) - st)
            gap = e - thr[j]
            if gap < clear[j]:  # below the tolerance by more than any margin: fits
                continue
            near = _MARGIN * (abs(s0) + abs(dw) + abs(st) + thr[j])
            if gap > near:
                return FAILS
            if not gap < -near:
                unsure = True
    if unsure:
        return UNSURE
    for t in range(L):
        wt = w[t]
        for j in range(nx):
            c = n_rel + j
            s0 = series[a, c]
            dw = (series[b, c] - s0) * wt
            st = series[a + t, c]
            e = (s0 + dw) - st
            E[t, j] = e
            X[t, j] = abs(e) + abs(s0) + abs(dw) + abs(st)
    for i in range(nu):
        m = rmax[L - 1, nF + i]
        u_thr = tol * (m if m > u_floor else u_floor)
        for t in range(L):
            du = 0.0
            bound = 0.0
            row = a + t
            base = i * nx
            for j in range(nx):
                g = series[row, base + j]
                du += g * E[t, j]
                bound += abs(g) * X[t, j]
            gap = abs(du) - u_thr
            near = _MARGIN * (bound + u_thr)
            if gap > near:
                return FAILS
            if not gap < -near:
                unsure = True
    return UNSURE if unsure else FITS


@njit(cache=True)
def _running_max(series, a, filled, rows, n_rel, rmax):  # pragma: no cover - compiled
    """``rmax[t, j] = max(|series[a .. a+t, j]|)`` for ``filled <= t < rows``, ``j < n_rel``
    (the reference's largest magnitude on a segment from ``a``, one row at a time: the
    same comparisons, so the same number); returns the rows now filled."""
    for t in range(filled, rows):
        for j in range(n_rel):
            v = abs(series[a + t, j])
            m = rmax[t - 1, j] if t > 0 else 0.0
            rmax[t, j] = v if v > m else m
    return max(filled, rows)


@njit(cache=True)
def choose_knots_kernel(series, tol, nu, nx, floor, u_floor, knots):  # pragma: no cover
    """Greedy knots of ``series [M, S]`` into ``knots [M]``; returns their number, or -1
    if a comparison was too close to call (then use the numpy reference)."""
    M = series.shape[0]
    nF = nu * nx
    n_rel = nF + nu
    cap = min(M, 0x10000)
    rmax = np.empty((cap, n_rel))
    w = np.empty(cap)
    E = np.empty((cap, nx))
    X = np.empty((cap, nx))
    thr = np.empty(n_rel)
    d = np.empty(n_rel)
    clear = np.empty(n_rel)
    knots[0] = 0
    n = 1
    a = 0
    while a < M - 1:
        last = min(M - 1, a + 0xFFFF)
        filled = 0  # rows of rmax (maxima from a) filled, up to the longest segment tried
        good = a + 1
        step = 1
        hi = -1
        while good + step <= last:
            b = good + step
            filled = _running_max(series, a, filled, b - a + 1, n_rel, rmax)
            r = _fits(
                series, a, b, tol, nF, n_rel, nu, nx, floor, u_floor, rmax, w, E, X, thr, d, clear
            )
            if r == UNSURE:
                return -1
            if r == FAILS:
                break
            good += step
            step *= 2
        hi = min(good + step, last)
        while good < hi:
            mid = (good + hi + 1) // 2
            filled = _running_max(series, a, filled, mid - a + 1, n_rel, rmax)
            r = _fits(
                series, a, mid, tol, nF, n_rel, nu, nx, floor, u_floor, rmax, w, E, X, thr, d, clear
            )
            if r == UNSURE:
                return -1
            if r == FITS:
                good = mid
            else:
                hi = mid - 1
        knots[n] = good
        n += 1
        a = good
    return n


def choose_knots_fast(
    series: np.ndarray,
    tol: float,
    nu: int,
    nx: int,
    floor: np.ndarray,
    u_floor: float,
    *,
    finite: bool | None = None,
) -> np.ndarray | None:
    """The reference's knots, or None when the kernel could not decide (see module doc);
    ``finite``: whether ``series`` is all finite, if the caller knows."""
    s = np.ascontiguousarray(series, dtype=np.float64)
    if not (np.isfinite(s).all() if finite is None else finite):
        return None
    knots = np.empty(s.shape[0], dtype=np.int64)
    n = choose_knots_kernel(
        s,
        float(tol),
        int(nu),
        int(nx),
        np.ascontiguousarray(floor, dtype=np.float64),
        float(u_floor),
        knots,
    )
    return None if n < 0 else knots[:n].copy()


@njit(cache=True)
def from_knots_kernel(values, knots, nu, nx, F, r):  # pragma: no cover - compiled
    """:func:`evtele.policy_codec._from_knots_reference` into ``F [M, nu, nx]``, ``r [M, nu]``
    from ``values [S, N]`` at strictly increasing ``knots [N]`` (0 first, M-1 last); False
    if a number is not finite.

    Step by step, the reference's operations on each element in its order:
    ``w = (t - a) / (b - a)`` of integers, ``v = v_a`` at a knot and ``v_a + w (v_b - v_a)``
    between, then ``r_t[i] = u_bar_t[i] - F_t[i][0] x_bar_t[0] - ...`` one product at a time.
    """
    S, N = values.shape
    M = F.shape[0]
    nF = nu * nx
    row = np.empty(S)
    seg = 0
    finite = True
    for t in range(M):
        while seg + 1 < N and knots[seg + 1] <= t:
            seg += 1
        a = knots[seg]
        nxt = seg + 1 if seg + 1 < N else N - 1
        b = knots[nxt]
        w = (t - a) / (b - a) if b > a else 0.0
        for c in range(S):
            va = values[c, seg]
            row[c] = va if t == a else va + w * (values[c, nxt] - va)
        for i in range(nu):
            acc = row[nF + i]
            for j in range(nx):
                g = row[i * nx + j]
                F[t, i, j] = g
                acc = acc - g * row[nF + nu + j]
                finite = finite and math.isfinite(g)
            r[t, i] = acc
            finite = finite and math.isfinite(acc)
    return finite


@njit(cache=True)
def pack_blocks_kernel(values, bits, block, offsets, steps, delta):  # pragma: no cover
    """The integer layouts' numbers of :func:`evtele.policy_codec._pack_knots_reference`:
    per series ``c`` and block ``kb`` of ``block`` knots its float32 ``offsets [S, nb]`` and
    ``steps [S, nb]``, and the wrapped differences ``delta [S, N]`` of the levels, from
    ``values [N, S]``; the reference's operations on each element.

    Returns 1; 0 if an offset or step is not finite in float32 (the caller refuses the
    policy, as the reference does); -1 if a value is not finite or a block holds both
    zeros (the minimum of ``0.0`` and ``-0.0`` is the one numpy's loop picks: the caller
    runs the reference).
    """
    N, S = values.shape
    levels = (1 << bits) - 1
    nb = offsets.shape[1]
    finite = True
    for c in range(S):
        q_prev = 0
        for kb in range(nb):
            r0 = kb * block
            r1 = min(N, r0 + block)
            lo = values[r0, c]
            hi = lo
            pos_zero = False
            neg_zero = False
            for r in range(r0, r1):
                v = values[r, c]
                if not math.isfinite(v):
                    return -1
                if v == 0.0:
                    if math.copysign(1.0, v) < 0.0:
                        neg_zero = True
                    else:
                        pos_zero = True
                if v < lo:
                    lo = v
                if v > hi:
                    hi = v
            if pos_zero and neg_zero:
                return -1
            o = np.float32(lo)
            if np.float64(o) > lo:
                o = np.nextafter(o, np.float32(-np.inf))
            s = np.float32((hi - np.float64(o)) / levels)
            if np.float64(s) * levels + np.float64(o) < hi:
                s = np.nextafter(s, np.float32(np.inf))
            offsets[c, kb] = o
            steps[c, kb] = s
            if not (math.isfinite(o) and math.isfinite(s)):
                finite = False
            of = np.float64(o)
            sd = np.float64(s)
            for r in range(r0, r1):
                qf = np.rint((values[r, c] - of) / sd) if sd > 0 else 0.0
                if qf < 0.0:
                    qf = 0.0
                elif qf > levels:
                    qf = float(levels)
                q = int(qf)
                delta[c, r] = (q - q_prev) & levels
                q_prev = q
    return 1 if finite else 0


@njit(cache=True)
def knot_values_kernel(scales, delta, bits, block, values):  # pragma: no cover - compiled
    """``values [S, N]`` of an integer layout (:func:`evtele.policy_codec.decode_body`):
    ``offset + step * q`` with ``q`` the running sum of ``delta [S N]`` (uint16/uint8)
    wrapped to ``bits``, per block of ``block`` knots its float32 ``scales [S nb 2]``
    (offset, step); the numpy reference's operations on each element. False if a value
    is not finite."""
    S, N = values.shape
    nb = -(-N // block)
    mask = (1 << bits) - 1
    finite = True
    for c in range(S):
        acc = 0
        for k in range(N):
            acc += np.int64(delta[c * N + k])
            q = acc & mask
            i = 2 * (c * nb + k // block)
            v = np.float64(scales[i]) + np.float64(scales[i + 1]) * np.float64(q)
            values[c, k] = v
            finite = finite and math.isfinite(v)
    return finite
