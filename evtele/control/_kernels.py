"""Compiled inner loops of the controller (numba, ``cache=True``).

Why numba: the matrices of one knot are tiny (``nx <= ~14``). A numpy call on
a 4x4 array costs about a microsecond of dispatch, and a Riccati step needs
a few dozen of them, so a per-knot numpy loop spends nearly all its time in
overhead. These kernels do the same arithmetic in plain loops, on
preallocated buffers, without allocating.

Everything here is private; :mod:`evtele.control.dynamics` and
:mod:`evtele.control.ilqg` are the callers. Kernels are compiled on first
use and cached on disk (``__pycache__``), so only the first process pays the
compile time. The Cholesky factor, forward substitution and Euler Jacobians
come from :mod:`evtele._linalg` (shared with the estimators and the
divergence); numba's cache here does not see a change there (see that
module's docstring).
"""

from __future__ import annotations

import numpy as np
from numba import carray, types
from numba.extending import intrinsic

from evtele._jit import njit
from evtele._linalg import cholesky_lower, euler_step_jacobians, forward_substitution

# Return codes of backward_sweep.
SWEEP_DONE = 0
SWEEP_NEEDS_QP = 1
SWEEP_NOT_PD = 2
#: Only from the C++ sweep (evtele.native): where this kernel raises ZeroDivisionError.
SWEEP_ZERO_DIVISION = 3


@njit(cache=True)
def affine_input(t, xs, us, F, r, lohi, clip):  # pragma: no cover - compiled
    """``us[t] = clip(F[t] @ xs[t] + r[t])`` (the policy of eq. (10))."""
    nu, nx = F.shape[1], F.shape[2]
    for j in range(nu):
        s = r[t, j]
        for i in range(nx):
            s += F[t, j, i] * xs[t, i]
        if clip:
            if s < lohi[0, j]:
                s = lohi[0, j]
            elif s > lohi[1, j]:
                s = lohi[1, j]
        us[t, j] = s


@njit(cache=True)
def euler_post(t, xs, us, F, r, lohi, dt, clip, ddq):  # pragma: no cover - compiled
    """Semi-implicit Euler ``x_{t+1}`` from ``xs[t]`` and ``a = ddq``, then ``us[t+1]``."""
    nx = xs.shape[1]
    nv = ddq.shape[0]
    nq = nx - nv
    for i in range(nv):
        xs[t + 1, nq + i] = xs[t, nq + i] + dt * ddq[i]
    for i in range(nq):
        xs[t + 1, i] = xs[t, i] + dt * xs[t + 1, nq + i]
    if t + 1 < us.shape[0]:
        affine_input(t + 1, xs, us, F, r, lohi, clip)


@njit(cache=True)
def euler_post_gap(t, xs, us, F, r, lohi, dt, clip, ddq, gaps, c):  # pragma: no cover
    """:func:`euler_post` with a gap kept open: ``x_{t+1} = f(x_t, u_t) - c gaps[t+1]``.

    The forward pass of the multiple-shooting (feasibility-driven) variant:
    with step size ``alpha`` the gaps shrink to ``c = 1 - alpha`` times theirs.
    """
    nx = xs.shape[1]
    nv = ddq.shape[0]
    nq = nx - nv
    for i in range(nv):
        xs[t + 1, nq + i] = xs[t, nq + i] + dt * ddq[i]
    for i in range(nq):
        xs[t + 1, i] = xs[t, i] + dt * xs[t + 1, nq + i]
    for i in range(nx):
        xs[t + 1, i] -= c * gaps[t + 1, i]
    if t + 1 < us.shape[0]:
        affine_input(t + 1, xs, us, F, r, lohi, clip)


@njit(cache=True)
def euler_jacobians(t, dt, da_dq, da_dv, minv, Fx, Fu):  # pragma: no cover - compiled
    """``Fx[t]``, ``Fu[t]`` of semi-implicit Euler from the ABA derivatives.

    See :func:`evtele._linalg.euler_step_jacobians` (the same step, one knot).
    """
    euler_step_jacobians(dt, da_dq, da_dv, minv, Fx[t], Fu[t])


@njit(cache=True)
def euler_post_jac(
    t, xs, us, F, r, lohi, dt, clip, ddq, da_dq, da_dv, minv, Fx, Fu
):  # pragma: no cover - compiled
    """:func:`euler_jacobians` at knot ``t`` then :func:`euler_post` (one call per knot)."""
    euler_jacobians(t, dt, da_dq, da_dv, minv, Fx, Fu)
    euler_post(t, xs, us, F, r, lohi, dt, clip, ddq)


@njit(cache=True)
def euler_post_jac_gap(
    t, xs, us, F, r, lohi, dt, clip, ddq, da_dq, da_dv, minv, Fx, Fu, gaps, c
):  # pragma: no cover - compiled
    """:func:`euler_jacobians` at knot ``t`` then :func:`euler_post_gap`."""
    euler_jacobians(t, dt, da_dq, da_dv, minv, Fx, Fu)
    euler_post_gap(t, xs, us, F, r, lohi, dt, clip, ddq, gaps, c)


# The per-knot table of :func:`euler_knot`: addresses of the arrays, then sizes.
(
    TAB_XS,
    TAB_US,
    TAB_F,
    TAB_R,
    TAB_LOHI,
    TAB_DDQ,
    TAB_DQ,
    TAB_DV,
    TAB_MINV,
    TAB_FX,
    TAB_FU,
    TAB_GAPS,
    TAB_SCALARS,
    TAB_T,
    TAB_NX,
    TAB_NU,
    TAB_NV,
    TAB_CLIP,
) = range(18)
TAB_SIZE = 18


@intrinsic
def _f64_ptr(typingctx, addr):  # pragma: no cover - compiled
    """The integer ``addr`` as a ``float64*`` (for ``numba.carray``)."""
    if not isinstance(addr, types.Integer):
        return None
    ptr = types.CPointer(types.float64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(ptr))

    return ptr(addr), codegen


@njit(cache=True)
def euler_knot(t, tab):  # pragma: no cover - compiled
    """One knot of a rollout: :func:`euler_post_jac` (or its variants) from a table.

    ``tab [TAB_SIZE] int64`` holds the addresses of C-contiguous float64 arrays
    (``xs [T+1, nx]``, ``us [T, nu]``, ``F [T, nu, nx]``, ``r [T, nu]``,
    ``lohi [2, nu]``, Pinocchio's ``ddq [nv]``, ``ddq_dq``, ``ddq_dv``,
    ``Minv [nv, nv]``, ``Fx [T, nx, nx]``, ``Fu [T, nx, nu]`` and ``gaps
    [T+1, nx]``, the last three 0 when absent, ``[dt, c]``) and the sizes. Two
    arguments instead of fifteen: the per-knot call is dominated by numba
    unboxing its arguments (about 60 ns per array), and a rollout makes one
    call per knot. The arithmetic is that of the kernels it calls.
    """
    T, nx, nu, nv = tab[TAB_T], tab[TAB_NX], tab[TAB_NU], tab[TAB_NV]
    clip = tab[TAB_CLIP] != 0
    sc = carray(_f64_ptr(tab[TAB_SCALARS]), 2)
    dt, c = sc[0], sc[1]
    xs = carray(_f64_ptr(tab[TAB_XS]), (T + 1, nx))
    us = carray(_f64_ptr(tab[TAB_US]), (T, nu))
    F = carray(_f64_ptr(tab[TAB_F]), (T, nu, nx))
    r = carray(_f64_ptr(tab[TAB_R]), (T, nu))
    lohi = carray(_f64_ptr(tab[TAB_LOHI]), (2, nu))
    ddq = carray(_f64_ptr(tab[TAB_DDQ]), nv)
    if tab[TAB_FX] != 0:
        euler_knot_jac(t, tab)
    if tab[TAB_GAPS] != 0:
        gaps = carray(_f64_ptr(tab[TAB_GAPS]), (T + 1, nx))
        euler_post_gap(t, xs, us, F, r, lohi, dt, clip, ddq, gaps, c)
    else:
        euler_post(t, xs, us, F, r, lohi, dt, clip, ddq)


@njit(cache=True)
def euler_knot_jac(t, tab):  # pragma: no cover - compiled
    """:func:`euler_jacobians` at knot ``t`` from the table of :func:`euler_knot`."""
    T, nx, nu, nv = tab[TAB_T], tab[TAB_NX], tab[TAB_NU], tab[TAB_NV]
    dt = carray(_f64_ptr(tab[TAB_SCALARS]), 2)[0]
    da_dq = carray(_f64_ptr(tab[TAB_DQ]), (nv, nx - nv))
    da_dv = carray(_f64_ptr(tab[TAB_DV]), (nv, nv))
    minv = carray(_f64_ptr(tab[TAB_MINV]), (nv, nv))
    Fx = carray(_f64_ptr(tab[TAB_FX]), (T, nx, nx))
    Fu = carray(_f64_ptr(tab[TAB_FU]), (T, nx, nu))
    euler_jacobians(t, dt, da_dq, da_dv, minv, Fx, Fu)


@njit(cache=True)
def rows_inside(xs, n_rows, lo, hi):  # pragma: no cover - compiled
    """``(xs[:n_rows, :nq] >= lo).all() and (xs[:n_rows, :nq] <= hi).all()``, ``nq = len(lo)``
    (False at a NaN, as numpy's comparisons): numpy's four calls on a horizon of positions
    cost 20-40 us, this loop a few."""
    nq = lo.shape[0]
    for t in range(n_rows):
        for j in range(nq):
            q = xs[t, j]
            if not (q >= lo[j] and q <= hi[j]):
                return False
    return True


@njit(cache=True)
def vector_inside(x, lo, hi):  # pragma: no cover - compiled
    """:func:`rows_inside` of one state ``x [nx]``:
    ``(x[:nq] >= lo).all() and (x[:nq] <= hi).all()``."""
    for j in range(lo.shape[0]):
        q = x[j]
        if not (q >= lo[j] and q <= hi[j]):
            return False
    return True


@njit(cache=True)
def add_gap_term(t, Vx, Vxx, gaps):  # pragma: no cover - compiled
    """``Vx[t] += Vxx[t] gaps[t]``: the value gradient at the far side of a gap (FDDP)."""
    nx = Vx.shape[1]
    for a in range(nx):
        s = 0.0
        for b in range(nx):
            s += Vxx[t, a, b] * gaps[t, b]
        Vx[t, a] += s


@njit(cache=True)
def _chol_solve_neg(L, b, out):  # pragma: no cover - compiled
    """``out = -(L L^T)^-1 b`` for a vector ``b``."""
    n = L.shape[0]
    forward_substitution(L, b, out)
    for i in range(n - 1, -1, -1):
        s = out[i]
        for p in range(i + 1, n):
            s -= L[p, i] * out[p]
        out[i] = s / L[i, i]
    for i in range(n):
        out[i] = -out[i]


@njit(cache=True)
def _chol_solve_neg_mat(L, B, out, col):  # pragma: no cover - compiled
    """``out = -(L L^T)^-1 B`` for a matrix ``B [n, m]``, using ``col [n]`` as scratch."""
    n, m = B.shape
    for c in range(m):
        for i in range(n):
            col[i] = B[i, c]
        _chol_solve_neg(L, col, col)  # in place: entry i is read before it is written
        for i in range(n):
            out[i, c] = col[i]


@njit(cache=True)
def _q_grad_hess(lg, lh, M, vx, VM, g, H):  # pragma: no cover - compiled
    """``g = lg + M^T vx`` and ``H = lh + M^T VM`` (``VM = V' M``), ``H`` symmetric.

    ``M`` is ``A`` (giving ``Qx``, ``Qxx``) or ``B`` (giving ``Qu``, ``Quu``).
    """
    n = g.shape[0]
    nx = M.shape[0]
    for i in range(n):
        s = lg[i]
        for p in range(nx):
            s += M[p, i] * vx[p]
        g[i] = s
        for j in range(i, n):
            s = lh[i, j]
            for p in range(nx):
                s += M[p, i] * VM[p, j]
            H[i, j] = s
            H[j, i] = s


@njit(cache=True)
def knot_q(
    t, Fx, Fu, lx, lu, lxx, luu, lux, Vx, Vxx, Qx, Qu, Qxx, Quu, Qux, VA, VB
):  # pragma: no cover
    """Quadratic model of ``Q = g + V'(f)`` at knot ``t`` (Tassa et al.'s ``Q`` terms).

    ``Qx = lx + A^T Vx'``, ``Qu = lu + B^T Vx'``, ``Qxx = lxx + A^T Vxx' A``,
    ``Quu = luu + B^T Vxx' B``, ``Qux = lux + B^T Vxx' A`` with ``A = Fx[t]``,
    ``B = Fu[t]`` and ``V' = V[t+1]``.
    """
    nx = Fx.shape[1]
    nu = Fu.shape[2]
    A = Fx[t]
    B = Fu[t]
    vx = Vx[t + 1]
    vxx = Vxx[t + 1]
    for i in range(nx):
        for j in range(nx):
            s = 0.0
            for p in range(nx):
                s += vxx[i, p] * A[p, j]
            VA[i, j] = s
        for j in range(nu):
            s = 0.0
            for p in range(nx):
                s += vxx[i, p] * B[p, j]
            VB[i, j] = s
    _q_grad_hess(lx[t], lxx[t], A, vx, VA, Qx, Qxx)
    _q_grad_hess(lu[t], luu[t], B, vx, VB, Qu, Quu)
    for i in range(nu):
        for j in range(nx):
            s = lux[t, i, j]
            for p in range(nx):
                s += B[p, i] * VA[p, j]
            Qux[i, j] = s


@njit(cache=True)
def finish_knot(t, k, K, Qx, Qu, Qxx, Quu, Qux, Vx, Vxx, dV, xreg):  # pragma: no cover - compiled
    """Value function at knot ``t`` given the step ``k[t]`` and gain ``K[t]``.

    ``Vx = Qx + K^T Quu k + K^T Qu + Qux^T k`` and
    ``Vxx = Qxx + K^T Quu K + K^T Qux + Qux^T K`` (unregularised ``Quu``,
    Tassa, Erez, Todorov 2012), symmetric by construction. Accumulates the
    expected cost change terms ``dV[0] += k^T Qu``, ``dV[1] += 1/2 k^T Quu k``.
    ``xreg`` is added to the diagonal of ``Vxx[t]`` (state regularisation).
    """
    nx = Qx.shape[0]
    nu = Qu.shape[0]
    kt = k[t]
    Kt = K[t]
    # w = Quu k + Qu  (so Vx = Qx + K^T w + Qux^T k)
    d1 = 0.0
    d2 = 0.0
    for i in range(nu):
        s = 0.0
        for j in range(nu):
            s += Quu[i, j] * kt[j]
        d2 += 0.5 * kt[i] * s
        d1 += kt[i] * Qu[i]
    dV[0] += d1
    dV[1] += d2
    for a in range(nx):
        s = Qx[a]
        for i in range(nu):
            w = Qu[i]
            for j in range(nu):
                w += Quu[i, j] * kt[j]
            s += Kt[i, a] * w + Qux[i, a] * kt[i]
        Vx[t, a] = s
    for a in range(nx):
        for b in range(a, nx):
            s = Qxx[a, b]
            for i in range(nu):
                # (Quu K)[i, b]
                w = 0.0
                for j in range(nu):
                    w += Quu[i, j] * Kt[j, b]
                s += Kt[i, a] * (w + Qux[i, b]) + Qux[i, a] * Kt[i, b]
            Vxx[t, a, b] = s
            Vxx[t, b, a] = s
        Vxx[t, a, a] += xreg


@njit(cache=True)
def backward_sweep(
    t_start,
    mu,
    xreg,
    Fx,
    Fu,
    lx,
    lu,
    lxx,
    luu,
    lux,
    Vx,
    Vxx,
    k,
    K,
    us,
    lohi,
    has_limits,
    Qx,
    Qu,
    Qxx,
    Quu,
    Qux,
    Hreg,
    L,
    VA,
    VB,
    col,
    dV,
    gaps,
    has_gaps,
    box,
    clamped,
    kkt_tol,
    nbox,
    side,
):  # pragma: no cover - compiled
    """Riccati recursion of iLQG from knot ``t_start`` down to 0 (eq. (10)'s ``F_k``).

    ``Vx[T]``, ``Vxx[T]`` (terminal) and ``Vx[t_start+1]``... must be set. At
    each knot the unconstrained step ``k = -(Quu + mu I)^-1 Qu``,
    ``K = -(Quu + mu I)^-1 Qux`` is taken unless ``us[t] + k`` leaves the
    torque box (``mu``: control regularisation, ``xreg``: added to each
    ``Vxx[t]``); then the sweep stops and returns ``(SWEEP_NEEDS_QP, t)`` with
    that knot's ``Q`` terms in the scratch buffers, for the caller to solve
    the box QP. ``(SWEEP_NOT_PD, t)``: ``Quu + mu I`` is not positive
    definite at ``t``. ``(SWEEP_DONE, -1)``: all knots done.

    Where the step leaves the box, the knot's box QP is first tried here
    without ProxSuite (:func:`box_clamped_step`: clamp, fix the clamped
    controls on their bounds, solve the free ones exactly); when that point
    satisfies the KKT conditions of the scaled QP to ``kkt_tol`` (the test
    :class:`~evtele.control.boxqp.BoxQP` applies to ProxSuite's answer) it is
    the QP's minimiser and the sweep goes on. Only otherwise does it stop for
    ProxSuite. ``box [3 nu + 10, nu]``, ``clamped [nu]``: scratch; ``nbox[0]``
    counts the knots solved that way; ``side [T, nu]``: each knot's active set
    (see :func:`box_clamped_step`).

    ``has_gaps``: the nominal is a multiple-shooting one with
    ``gaps[t] = f(x_{t-1}, u_{t-1}) - x_t``; each ``Vx[t]`` then gets
    ``Vxx[t] gaps[t]`` (FDDP's backward pass). ``Vx[T]`` is the caller's.
    """
    nu = Qu.shape[0]
    for t in range(t_start, -1, -1):
        knot_q(t, Fx, Fu, lx, lu, lxx, luu, lux, Vx, Vxx, Qx, Qu, Qxx, Quu, Qux, VA, VB)
        for i in range(nu):
            for j in range(nu):
                Hreg[i, j] = Quu[i, j]
            Hreg[i, i] += mu
        if not cholesky_lower(Hreg, L):
            return SWEEP_NOT_PD, t
        _chol_solve_neg(L, Qu, k[t])
        _chol_solve_neg_mat(L, Qux, K[t], col)
        if has_limits:
            out = False
            for i in range(nu):
                ui = us[t, i] + k[t, i]
                if ui < lohi[0, i] or ui > lohi[1, i]:
                    out = True
            if out:
                if not box_clamped_step(
                    t, Hreg, Qu, Qux, us, lohi, k, K, box, clamped, kkt_tol, side
                ):
                    return SWEEP_NEEDS_QP, t
                nbox[0] += 1
        finish_knot(t, k, K, Qx, Qu, Qxx, Quu, Qux, Vx, Vxx, dV, xreg)
        if has_gaps:
            add_gap_term(t, Vx, Vxx, gaps)
    return SWEEP_DONE, -1


@njit(cache=True)
def box_clamped_step(
    t, H, Qu, Qux, us, lohi, k, K, box, clamped, kkt_tol, side
):  # pragma: no cover - compiled
    """The box QP of knot ``t`` from its clamped unconstrained step, if that is optimal.

    ``k[t]`` holds the unconstrained step. Scales the QP as
    :func:`box_scale` does, clips the step into the box, then
    :func:`box_polish` (clamped set, exact free solve). If the KKT residual of
    the result is at most ``kkt_tol`` it writes ``k[t]`` and the free-control
    gain ``K[t]`` (:func:`free_gain`) and returns True; else False (``k[t]``
    and ``K[t]`` are then garbage: the caller solves the QP). Before giving
    up it tries the knot's active set of the last pass, ``side [T, nu]``
    (int8: -1 at the lower bound, +1 at the upper, 0 free), which it updates.
    """
    nu = Qu.shape[0]
    nx = Qux.shape[1]
    Hs = box[0:nu]
    Hf = box[nu : 2 * nu]
    Lf = box[2 * nu : 3 * nu]
    V = box[3 * nu :]
    gs, lo_s, hi_s, D, y, yp, lo, hi = V[0], V[1], V[2], V[3], V[4], V[5], V[6], V[7]
    colb, rhs = V[8], V[9]
    for i in range(nu):
        lo[i] = lohi[0, i] - us[t, i]
        hi[i] = lohi[1, i] - us[t, i]
    if not box_scale(H, Qu, lo, hi, Hs, gs, lo_s, hi_s, D):
        return False
    for i in range(nu):
        v = k[t, i] / D[i]
        if v < lo_s[i]:
            v = lo_s[i]
        elif v > hi_s[i]:
            v = hi_s[i]
        y[i] = v
    kkt, _ = box_polish(Hs, gs, lo_s, hi_s, y, clamped, yp, Hf, Lf, colb, rhs)
    if not (kkt <= kkt_tol):
        # Warm start of the active set: this knot's clamped set in the last
        # backward pass (side[t]: -1 lower, +1 upper, 0 free), solved exactly,
        # clipped and polished once more.
        any_side = False
        for i in range(nu):
            clamped[i] = side[t, i] != 0
            any_side = any_side or clamped[i]
        if not any_side:
            return False
        for i in range(nu):
            yp[i] = lo_s[i] if side[t, i] < 0 else (hi_s[i] if side[t, i] > 0 else 0.0)
        for i in range(nu):
            acc = -gs[i]
            for j in range(nu):
                if clamped[j]:
                    acc -= Hs[i, j] * yp[j]
            rhs[i] = acc
        if not _free_solve(Hs, clamped, rhs, yp, Hf, Lf, colb):
            return False
        for i in range(nu):
            v = yp[i]
            y[i] = lo_s[i] if v < lo_s[i] else (hi_s[i] if v > hi_s[i] else v)
        kkt, _ = box_polish(Hs, gs, lo_s, hi_s, y, clamped, yp, Hf, Lf, colb, rhs)
        if not (kkt <= kkt_tol):
            return False
    box_unscale(y, D, lo, hi, lo_s, clamped, k[t])
    for i in range(nu):
        side[t, i] = 0 if not clamped[i] else (-1 if y[i] <= lo_s[i] else 1)
    for c in range(nx):
        for i in range(nu):
            rhs[i] = Qux[i, c]
            yp[i] = 0.0
        if not _free_solve(H, clamped, rhs, yp, Hf, Lf, colb):
            return False
        for i in range(nu):
            K[t, i, c] = 0.0 if clamped[i] else -yp[i]
    return True


@njit(cache=True)
def affine_offsets(us, xs, K, k, alpha, r):  # pragma: no cover - compiled
    """``r[t] = us[t] + alpha k[t] - K[t] xs[t]``: the policy ``u = K x + r`` of a trial step."""
    T, nu, nx = K.shape
    for t in range(T):
        for j in range(nu):
            s = us[t, j] + alpha * k[t, j]
            for i in range(nx):
                s -= K[t, j, i] * xs[t, i]
            r[t, j] = s


# ----------------------------------------------------------------- box QP
@njit(cache=True)
def _kkt(H, g, lo, hi, y):  # pragma: no cover - compiled
    n = y.shape[0]
    worst = 0.0
    for i in range(n):
        s = g[i]
        for j in range(n):
            s += H[i, j] * y[j]
        p = y[i] - s
        if p < lo[i]:
            p = lo[i]
        elif p > hi[i]:
            p = hi[i]
        e = abs(y[i] - p)
        if e > worst:
            worst = e
    return worst


@njit(cache=True)
def _mark_clamped(H, g, lo, hi, y, clamped):  # pragma: no cover - compiled
    n = y.shape[0]
    for i in range(n):
        s = g[i]
        for j in range(n):
            s += H[i, j] * y[j]
        tol = 1e-9 * (1.0 + abs(y[i]))
        clamped[i] = (y[i] - lo[i] <= tol and s > 0.0) or (hi[i] - y[i] <= tol and s < 0.0)


@njit(cache=True)
def _free_solve(H, clamped, rhs, out, Hf, Lf, col):  # pragma: no cover - compiled
    """``out_f = H_ff^-1 rhs_f`` (Cholesky of the free block); False if not positive definite."""
    n = H.shape[0]
    m = 0
    for i in range(n):
        if not clamped[i]:
            m2 = 0
            for j in range(n):
                if not clamped[j]:
                    Hf[m, m2] = H[i, j]
                    m2 += 1
            col[m] = rhs[i]
            m += 1
    if m == 0:
        return True
    if not cholesky_lower(Hf[:m, :m], Lf[:m, :m]):
        return False
    tmp = col[:m]
    _chol_solve_neg(Lf[:m, :m], tmp, tmp)
    m = 0
    for i in range(n):
        if not clamped[i]:
            out[i] = -tmp[m]
            m += 1
    return True


@njit(cache=True)
def _polish(H, g, lo, hi, y, clamped, yp, Hf, Lf, col, rhs, kkt_tol):  # pragma: no cover
    """The refinement of :func:`box_polish` and :func:`box_settle`: the exact solve
    of ``y``'s clamped set is kept if it is feasible and its KKT residual is within
    ``kkt_tol`` or not worse than ``y``'s."""
    n = y.shape[0]
    _mark_clamped(H, g, lo, hi, y, clamped)
    k0 = _kkt(H, g, lo, hi, y)
    for i in range(n):
        if clamped[i]:
            yp[i] = lo[i] if y[i] - lo[i] < hi[i] - y[i] else hi[i]
        else:
            yp[i] = 0.0
    for i in range(n):
        s = -g[i]
        for j in range(n):
            if clamped[j]:
                s -= H[i, j] * yp[j]
        rhs[i] = s
    if not _free_solve(H, clamped, rhs, yp, Hf, Lf, col):
        return k0, False
    for i in range(n):
        if yp[i] < lo[i] or yp[i] > hi[i]:
            return k0, False
    k1 = _kkt(H, g, lo, hi, yp)
    if k1 <= kkt_tol or k1 <= k0:
        for i in range(n):
            y[i] = yp[i]
        _mark_clamped(H, g, lo, hi, y, clamped)
        return k1, True
    return k0, False


@njit(cache=True)
def box_polish(H, g, lo, hi, y, clamped, yp, Hf, Lf, col, rhs):  # pragma: no cover - compiled
    """Active-set refinement of a box-QP point ``y``; returns ``(kkt, polished)``.

    Marks the clamped set of ``y``, puts those entries exactly on their bound,
    solves the free block exactly and keeps the result if it is feasible and
    its KKT residual is not worse. ``y`` and ``clamped`` are updated in place.
    """
    return _polish(H, g, lo, hi, y, clamped, yp, Hf, Lf, col, rhs, -np.inf)


@njit(cache=True)
def free_gain(H, Qux, clamped, K, Hf, Lf, col, rhs):  # pragma: no cover - compiled
    """``K_f = -H_ff^-1 Qux_f`` on the free controls, ``K_c = 0`` (Tassa 2014)."""
    n, nx = Qux.shape
    out = col[n:]
    for c in range(nx):
        for i in range(n):
            rhs[i] = Qux[i, c]
            out[i] = 0.0
        if not _free_solve(H, clamped, rhs, out, Hf, Lf, col[:n]):
            return False
        for i in range(n):
            K[i, c] = 0.0 if clamped[i] else -out[i]
    return True


@njit(cache=True)
def box_scale(H, g, lower, upper, Hs, gs, lo_s, hi_s, D):  # pragma: no cover - compiled
    """Scale a box QP to ``x = D y``, ``D = diag(H)^-1/2``, objective by ``max(1, |D g|)``.

    Infinite bounds become ``+-1e20 / D`` (ProxSuite wants finite numbers).
    Returns False if ``diag(H)`` is not positive.
    """
    n = g.shape[0]
    for i in range(n):
        if not (H[i, i] > 0.0):
            return False
        D[i] = 1.0 / np.sqrt(H[i, i])
    s = 1.0
    for i in range(n):
        a = abs(g[i] * D[i])
        if a > s:
            s = a
    for i in range(n):
        gs[i] = g[i] * D[i] / s
        for j in range(n):
            Hs[i, j] = H[i, j] * D[i] * D[j] / s
        lo = lower[i] if lower[i] > -1e20 else -1e20
        hi = upper[i] if upper[i] < 1e20 else 1e20
        lo_s[i] = lo / D[i]
        hi_s[i] = hi / D[i]
    return True


@njit(cache=True)
def box_unscale(y, D, lower, upper, lo_s, clamped, x):  # pragma: no cover - compiled
    """``x = D y`` clipped to the box; clamped entries exactly on their (nearer) bound.

    The nearer bound, not "at or below ``lo_s``": an unpolished ProxSuite
    point sits a hair inside its bound, and mapping it to the other one gave
    a step on the wrong side of the box.
    """
    for i in range(y.shape[0]):
        if clamped[i]:
            hi_s = upper[i] / D[i]
            x[i] = lower[i] if y[i] - lo_s[i] <= hi_s - y[i] else upper[i]
        else:
            v = D[i] * y[i]
            if v < lower[i]:
                v = lower[i]
            elif v > upper[i]:
                v = upper[i]
            x[i] = v


@njit(cache=True)
def box_settle(H, g, lo, hi, y, clamped, yp, Hf, Lf, col, rhs, kkt_tol):  # pragma: no cover
    """:func:`box_polish` of a ProxSuite point, with a rule that leaves its last bits out.

    ProxSuite's point differs in its last bits from one process to another
    (its vectorised reductions start where its own buffers happen to be
    aligned), and so does its KKT residual. :func:`box_polish` keeps
    whichever of that point and the exact solve of its clamped set has the
    smaller residual, a choice between two numbers of order 1e-16 that the
    process decided. Here the exact solve is kept whenever it is feasible
    and within ``kkt_tol``: the result is then a function of the clamped set
    alone (marked with a margin of 1e-9, against differences of a few ulps).
    Otherwise as :func:`box_polish`. Returns ``(kkt, polished)``.
    """
    return _polish(H, g, lo, hi, y, clamped, yp, Hf, Lf, col, rhs, kkt_tol)
