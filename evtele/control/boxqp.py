"""Box-constrained QP of one knot of control-limited DDP (Tassa, Mansard, Todorov 2014).

At a knot where the unconstrained iLQG step leaves the torque box, the step
``du`` solves ::

    min_du  1/2 du^T H du + g^T du    s.t.  lower <= du <= upper

with ``H = Quu + mu I`` (positive definite), ``g = Qu``, ``lower = u_min - u_bar``,
``upper = u_max - u_bar``. :class:`BoxQP` solves it with ProxSuite's dense
solver (``proxsuite.proxqp.dense``, box constraints only), then

1. identifies the clamped controls (at a bound, gradient pushing outwards);
2. polishes: re-solves the free controls exactly, ``H_ff du_f = -(g_f + H_fc du_c)``,
   and keeps the polished point if it is feasible and passes the KKT test
   of step 3, or satisfies the KKT conditions at least as well as
   ProxSuite's (this removes ProxSuite's residual of ~``eps_abs``, and its
   last bits, which vary from process to process:
   :func:`~evtele.control._kernels.box_settle`);
3. checks the KKT conditions (:func:`kkt_residual`, on the scaled QP, see
   :meth:`BoxQP.solve`) and raises
   :class:`~evtele.errors.SolverError` if they do not hold.

ProxSuite is run with its duality-gap check on and tight tolerances: with the
default settings it can report ``SOLVED`` for a small box QP whose point is
not optimal. The feedback gain of the knot is then built on the free controls
only (``K_f = -H_ff^-1 Qux_f``, ``K_c = 0``), which :meth:`BoxQP.free_gain` does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import proxsuite

from evtele.control import _kernels as kern
from evtele.errors import DimensionError, SolverError

__all__ = ["BoxQP", "BoxQPResult", "kkt_residual"]


def kkt_residual(
    H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray, x: np.ndarray
) -> float:
    """Natural KKT residual ``|| x - clip(x - (H x + g), lower, upper) ||_inf``.

    Zero exactly at the minimiser of a convex box QP (stationarity on the free
    controls, the right gradient sign on the clamped ones, feasibility).
    """
    grad = H @ x + g
    return float(np.max(np.abs(x - np.clip(x - grad, lower, upper)), initial=0.0))


@dataclass
class BoxQPResult:
    """``x [n]`` the minimiser, ``clamped [n]`` bool mask, ``kkt`` its residual,
    ``qp_iterations`` ProxSuite's iteration count, ``polished`` whether the
    exact free-set solve replaced ProxSuite's point."""

    x: np.ndarray
    clamped: np.ndarray
    kkt: float
    qp_iterations: int
    polished: bool


class BoxQP:
    """Reusable ProxSuite box QP of size ``n`` (one per solver, no allocation per call).

    The QP is first scaled (unit Hessian diagonal, ``|g| <= 1``). ``eps_abs``
    is then ProxSuite's absolute tolerance (relative tolerance 0) and also
    bounds the duality gap; ``kkt_tol`` is the accepted KKT residual of the
    scaled QP.
    """

    def __init__(
        self, n: int, *, eps_abs: float = 1e-12, max_iter: int = 1000, kkt_tol: float = 1e-9
    ) -> None:
        if n <= 0:
            raise DimensionError(f"n={n} must be a positive number of controls")
        self.n = n
        self.kkt_tol = float(kkt_tol)
        qp = proxsuite.proxqp.dense.QP(n, 0, 0, True)
        s = qp.settings
        s.eps_abs = float(eps_abs)
        s.eps_rel = 0.0
        s.check_duality_gap = True
        s.eps_duality_gap_abs = float(eps_abs)
        s.eps_duality_gap_rel = 0.0
        s.max_iter = int(max_iter)
        s.verbose = False
        # Knots of one backward pass are solved one after the other and their
        # QPs differ little: start from the previous knot's primal-dual point
        # (about 10x fewer ProxSuite iterations). If that does not reach the
        # KKT test, the knot is solved again from ProxSuite's cold start.
        self._warm = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self._cold = proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
        self.warm_retries = 0  # knots where the warm start failed and the cold one was used
        self._qp = qp
        self._initialised = False
        self._x = np.zeros(n)
        self._y = np.zeros(n)
        self._Hs = np.zeros((n, n))
        self._gs = np.zeros(n)
        self._lo_s = np.zeros(n)
        self._hi_s = np.zeros(n)
        self._D = np.zeros(n)
        self._clamped_buf = np.zeros(n, dtype=np.bool_)
        self._yp = np.zeros(n)
        self._Hf = np.zeros((n, n))
        self._Lf = np.zeros((n, n))
        self._col = np.zeros(n)
        self._col2 = np.zeros(2 * n)
        self._rhs = np.zeros(n)

    def solve(
        self, H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> BoxQPResult:
        """Minimise ``1/2 x^T H x + g^T x`` over ``lower <= x <= upper``.

        ``H [n, n]`` symmetric positive definite, ``g, lower, upper [n]`` with
        ``lower <= upper`` (infinite bounds allowed). Returns copies.
        """
        n = self.n
        H = np.ascontiguousarray(H, dtype=float)
        g = np.ascontiguousarray(g, dtype=float)
        lower = np.ascontiguousarray(lower, dtype=float)
        upper = np.ascontiguousarray(upper, dtype=float)
        if H.shape != (n, n) or g.shape != (n,) or lower.shape != (n,) or upper.shape != (n,):
            raise DimensionError(
                f"box QP of size {n} got H {H.shape}, g {g.shape}, lower {lower.shape}, "
                f"upper {upper.shape}"
            )
        if np.any(lower > upper):
            raise SolverError(f"box QP bounds are empty: lower {lower} > upper {upper}")
        kkt, iters, polished = self._solve_inplace(H, g, lower, upper)
        return BoxQPResult(
            x=self._x.copy(),
            clamped=self._clamped_buf.copy(),
            kkt=kkt,
            qp_iterations=iters,
            polished=polished,
        )

    def _solve_inplace(
        self, H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[float, int, bool]:
        """Solve into ``self._x``, ``self._clamped_buf``; -> ``(kkt, iterations, polished)``."""
        n = self.n
        # Scale to O(1): x = D y with D = diag(H)^-1/2 (unit diagonal), then the
        # objective by max(1, |D g|). The minimiser maps back exactly, and the
        # absolute tolerances (duality gap included) become meaningful; unscaled,
        # ProxSuite often hits max_iter on these QPs (|g| ~ 1e3, |H| ~ 1e-1).
        Hs, gs, lo_s, hi_s, D = self._Hs, self._gs, self._lo_s, self._hi_s, self._D
        if not kern.box_scale(H, g, lower, upper, Hs, gs, lo_s, hi_s, D):
            raise SolverError(
                f"box QP Hessian has a non-positive diagonal {np.diag(H)}; it must be positive "
                f"definite"
            )
        qp = self._qp
        warm = self._initialised
        y = self._y
        clamped = self._clamped_buf
        for _attempt in (0, 1):
            try:
                if self._initialised:
                    qp.settings.initial_guess = self._warm if warm else self._cold
                    qp.update(Hs, gs, None, None, None, None, None, lo_s, hi_s)
                else:
                    qp.settings.initial_guess = self._cold
                    qp.init(Hs, gs, None, None, None, None, None, lo_s, hi_s)
                    self._initialised = True
                qp.solve()
            except Exception as err:  # ProxSuite raises with C++ text
                raise SolverError(f"ProxSuite failed on a box QP of size {n} ({err})") from err
            res = qp.results
            np.clip(res.x, lo_s, hi_s, out=y)
            # the exact solve of the clamped set whenever it passes: not ProxSuite's last bits
            kkt, polished = kern.box_settle(
                Hs,
                gs,
                lo_s,
                hi_s,
                y,
                clamped,
                self._yp,
                self._Hf,
                self._Lf,
                self._col,
                self._rhs,
                self.kkt_tol,
            )
            if kkt <= self.kkt_tol or not warm:
                break
            warm = False
            self.warm_retries += 1
        if kkt > self.kkt_tol:
            raise SolverError(
                f"box QP of size {n}: ProxSuite status {res.info.status.name}, KKT residual "
                f"{kkt:.2e} > {self.kkt_tol:.1e} after polishing; the QP is ill-conditioned"
            )
        kern.box_unscale(y, D, lower, upper, lo_s, clamped, self._x)
        return float(kkt), int(res.info.iter), bool(polished)

    def free_gain(
        self, H: np.ndarray, Qux: np.ndarray, clamped: np.ndarray, out: np.ndarray
    ) -> None:
        """Feedback gain on the free controls only: ``out_f = -H_ff^-1 Qux_f``, ``out_c = 0``.

        ``H [n, n]``, ``Qux [n, nx]``, ``clamped [n]`` bool; writes ``out [n, nx]``.
        """
        if not kern.free_gain(H, Qux, clamped, out, self._Hf, self._Lf, self._col2, self._rhs):
            raise SolverError("the free block of the box QP Hessian is not positive definite")
