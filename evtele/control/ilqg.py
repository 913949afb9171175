"""iLQG / DDP with torque limits: the paper's control design C (eqs. (4), (6), (9), (10)).

Algorithm (Tassa, Erez, Todorov 2012; control limits as in Tassa, Mansard,
Todorov 2014), on the deterministic nominal model ``x_{t+1} = f(x_t, u_t)``:

1. **Rollout** of an initial policy (cold: ``u = 0`` or given inputs; warm: a
   previous :class:`AffinePolicy`, shifted to the new start step, run in
   closed loop from the new start state). If that rollout diverges, the
   solve starts instead from a trajectory with gaps (multiple shooting, as
   Crocoddyl's FDDP, Mastalli et al. 2020): the gaps enter the backward pass
   (``Vx += Vxx gap``) and the expected improvement, and each accepted step
   of size ``alpha`` leaves ``1 - alpha`` of them open, so the guess cannot
   make the solve diverge (see :meth:`ILQGSolver.solve`). A feasible start,
   the default case, runs exactly the single-shooting algorithm below.
2. **Derivatives**: cost gradients/Hessians vectorised over the horizon;
   dynamics Jacobians ``Fx, Fu`` from Pinocchio's analytic ABA derivatives.
   By default (``fuse_jacobians=True``) these are computed inside the rollout
   that produced the trajectory, which saves a second pass over Pinocchio;
   their time is then counted in the *forward* phase.
3. **Backward pass** (compiled, :mod:`evtele.control._kernels`): the Riccati
   recursion on ``Q`` with Levenberg-Marquardt regularisation
   ``Quu + mu I``. At a knot where ``u_bar + k`` leaves the torque box, the
   box QP of that knot is solved, and the gain is built on the free controls
   only: first inside the compiled sweep, from the clamped unconstrained
   step and then from the knot's active set of the last pass, each accepted
   only if it passes the KKT test of :class:`~evtele.control.boxqp.BoxQP`;
   otherwise by ProxSuite (:class:`~evtele.control.boxqp.BoxQP`, warm-started
   from the previous knot). A knot QP that ProxSuite cannot solve counts as a
   ``Quu`` that is not positive definite (``mu`` is raised).
4. **Line search** over ``alpha in settings.alphas`` (1, 1/2, ..., 2^-10):
   ``u = clip(u_bar + alpha k + K (x - x_bar))``; a step is accepted when the
   actual cost reduction is at least ``accept_ratio`` times the expected one,
   ``-(alpha dV1 + alpha^2 dV2)``. A trial whose rollout diverges or whose
   cost is not finite (it may overflow) is rejected like any other. With
   torque limits, the Jacobians are fused only into the trial of the step
   size accepted last time (the others are plain rollouts).

Regularisation schedule (documented in :class:`ILQGSettings`): ``mu`` starts
at ``reg_init``; it is multiplied by ``reg_increase`` (and raised to at least
``reg_min``) when ``Quu + mu I`` is not positive definite, when no step size
is accepted, or when the accepted step is small (``alpha <= alpha_small``);
it is divided by ``reg_decrease`` after a step with ``alpha >= alpha_large``
and set to 0 once it falls below ``reg_min`` (pure Newton near the optimum).
Above ``reg_max`` the solver stops with ``converged=False``.

Stopping: ``reason="gradient"`` when ``max_t max_i |k_ti| / (1 + |u_bar_ti|)``
is below ``tol_grad`` at a backward pass; ``"cost_change"`` when an accepted
step changes the cost by less than ``tol_cost_rel`` relative; otherwise
``"max_iterations"`` (the paper: 20). ``iterations`` counts backward pass +
line search rounds. The returned policy's gains always come from one more,
unregularised backward pass at the returned nominal trajectory.

Costs are the paper's (no 1/2, no ``ts_s`` scaling): see :mod:`evtele.control.costs`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evtele.control import _kernels as kern
from evtele.control.boxqp import BoxQP
from evtele.control.costs import Cost, StageDerivatives
from evtele.control.dynamics import DynamicsModel, TrajectoryDynamics
from evtele.control.policies import AffinePolicy, Policy
from evtele.errors import ConfigError, DimensionError, SolverError

__all__ = ["ILQGSettings", "ILQGTimings", "ILQGResult", "ILQGSolver", "RecoveryStep"]

_DEFAULT_ALPHAS = tuple(2.0 ** -np.arange(11))


@dataclass(frozen=True)
class ILQGSettings:
    """Settings of :class:`ILQGSolver` (defaults in brackets).

    - ``max_iterations`` [20, the paper's]: backward + line-search rounds.
    - ``tol_grad`` [1e-8]: stop when ``max |k| / (1 + |u_bar|)`` is below it.
    - ``tol_cost_rel`` [1e-9]: stop when an accepted step changes the cost by
      less than this fraction of it.
    - ``reg_init`` [0], ``reg_min`` [1e-8], ``reg_max`` [1e10],
      ``reg_increase`` [10], ``reg_decrease`` [10]: the Levenberg-Marquardt
      schedule of ``mu`` in ``Quu + mu I`` (see the module docstring).
    - ``reg_state`` [1e-9]: constant added to the diagonal of every ``Vxx[t]``
      during the iterations (state regularisation). With cheap control the
      value function is nearly flat in some state directions, and the
      Gauss-Newton model (no second derivatives of the dynamics) then
      over-steps there; this damping takes the paper's arm from 27 to 13
      iterations. It does not move the solution (``Qu``, hence the stopping
      test, does not depend on ``Vxx``) and is not used for the returned gains.
    - ``alpha_large`` [0.5], ``alpha_small`` [0.01]: accepted step sizes at or
      above / at or below which ``mu`` is decreased / increased.
    - ``alphas``: line-search step sizes, tried in order [1, 1/2, ..., 2^-10].
    - ``accept_ratio`` [0.1]: minimum ratio of actual to expected reduction.
    - ``fuse_jacobians`` [True]: compute the dynamics Jacobians during the
      rollouts (counted as forward time) instead of in a separate pass.
    - ``qp_eps_abs`` [1e-12], ``qp_max_iter`` [1000]: ProxSuite tolerances.
    """

    max_iterations: int = 20
    tol_grad: float = 1e-8
    tol_cost_rel: float = 1e-9
    reg_init: float = 0.0
    reg_min: float = 1e-8
    reg_max: float = 1e10
    reg_increase: float = 10.0
    reg_decrease: float = 10.0
    reg_state: float = 1e-9
    alpha_large: float = 0.5
    alpha_small: float = 0.01
    alphas: tuple[float, ...] = _DEFAULT_ALPHAS
    accept_ratio: float = 0.1
    fuse_jacobians: bool = True
    qp_eps_abs: float = 1e-12
    qp_max_iter: int = 1000

    def __post_init__(self) -> None:
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 0:
            raise ConfigError(f"max_iterations={self.max_iterations!r} must be an integer >= 0")
        for name in (
            "tol_grad",
            "tol_cost_rel",
            "reg_init",
            "reg_min",
            "reg_state",
            "accept_ratio",
            "qp_eps_abs",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}={v!r} must be a finite number >= 0")
        if not (self.reg_max > 0):
            raise ConfigError(f"reg_max={self.reg_max!r} must be > 0")
        for name in ("reg_increase", "reg_decrease"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 1):
                raise ConfigError(f"{name}={v!r} must be a finite factor > 1")
        a = np.asarray(self.alphas, dtype=float)
        if a.ndim != 1 or a.size == 0 or np.any(a <= 0) or np.any(a > 1):
            raise ConfigError(f"alphas={self.alphas!r} must be a non-empty sequence in (0, 1]")


@dataclass(frozen=True)
class ILQGTimings:
    """Wall time per phase of one solve, seconds (``time.perf_counter``).

    ``forward_s`` includes the dynamics Jacobians when they are fused into the
    rollouts (the default); ``derivatives_s`` then holds the cost derivatives
    only. ``qp_s`` is the time in box QPs (a part of ``backward_s``).
    """

    derivatives_s: float
    backward_s: float
    forward_s: float
    qp_s: float
    total_s: float


@dataclass(frozen=True)
class RecoveryStep:
    """One step of the recovery chain after a failed replan.

    ``step``: ``"first_solve"``, ``"shorter_line_search"``,
    ``"more_regularisation"``, ``"gravity_restart"`` or ``"keep_previous"``;
    ``ok``: it produced the policy; ``reason``: the solver's stopping reason
    or the error that ended it; ``iterations`` it ran.
    """

    step: str
    ok: bool
    reason: str
    iterations: int = 0


@dataclass(frozen=True)
class ILQGResult:
    """Outcome of :meth:`ILQGSolver.solve`.

    ``policy``: the affine policy (10), ``F = K``, ``r = u_bar - K x_bar``,
    starting at ``k0`` with horizon ``M = T``; ``xs [T+1, nx]``, ``us [T, nu]``:
    the nominal trajectory it reproduces; ``cost``: ``J`` (9) of that
    trajectory (equal to ``policy_cost(policy, ...)`` at ``xs[0]``);
    ``cost_history [iterations+1]``: the cost before the first and after each
    iteration; ``converged`` and ``reason`` (``"gradient"``, ``"cost_change"``,
    ``"max_iterations"``, ``"regularisation_limit"``); ``regularisation``: the
    final ``mu``; ``qp_solves``: box QPs solved (knots where the torque box
    was active), ``qp_proxsuite`` of them by ProxSuite (at the others the
    clamped unconstrained step was already optimal); ``timings``.

    ``initial_guess``: ``"rollout"`` (the closed-loop rollout of the warm
    start, the given inputs or zero torque) or ``"shooting"`` (that rollout
    diverged, so the solver started from the warm start's nominal trajectory
    with gaps, the multiple-shooting variant; ``initial_max_gap`` is the
    largest gap it had to close). ``recovery``: the steps a
    :class:`~evtele.control.controller.ILQGController` tried when a replan
    failed, in order (empty when the first solve succeeded);
    ``replan_failed``: every step failed and the policy is the previous one
    (or, with none, the gravity-holding one): ``xs``, ``us``, ``cost`` are then
    that policy's rollout.
    """

    policy: AffinePolicy
    xs: np.ndarray
    us: np.ndarray
    cost: float
    cost_history: np.ndarray
    iterations: int
    converged: bool
    reason: str
    regularisation: float
    qp_solves: int
    timings: ILQGTimings
    k0: int = 0
    qp_proxsuite: int = 0
    initial_guess: str = "rollout"
    initial_max_gap: float = 0.0
    recovery: tuple[RecoveryStep, ...] = ()
    replan_failed: bool = False

    @property
    def horizon(self) -> int:
        return int(self.us.shape[0])


@dataclass
class _Workspace:
    """Preallocated buffers for horizons up to ``capacity`` (Crocoddyl-style data)."""

    capacity: int
    nx: int
    nu: int
    xs: list[np.ndarray] = field(default_factory=list)  # [2] x [cap+1, nx]: nominal, trial
    us: list[np.ndarray] = field(default_factory=list)
    Fx: list[np.ndarray] = field(default_factory=list)
    Fu: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        c, nx, nu = self.capacity, self.nx, self.nu
        self.xs = [np.zeros((c + 1, nx)), np.zeros((c + 1, nx))]
        self.us = [np.zeros((c, nu)), np.zeros((c, nu))]
        self.Fx = [np.zeros((c, nx, nx)), np.zeros((c, nx, nx))]
        self.Fu = [np.zeros((c, nx, nu)), np.zeros((c, nx, nu))]
        self.F0 = np.zeros((c, nu, nx))
        self.r = np.zeros((c, nu))
        self.k = np.zeros((c, nu))
        self.K = np.zeros((c, nu, nx))
        self.Vx = np.zeros((c + 1, nx))
        self.Vxx = np.zeros((c + 1, nx, nx))
        self.derivs = StageDerivatives.zeros(c, nx, nu)
        self.Qx = np.zeros(nx)
        self.Qu = np.zeros(nu)
        self.Qxx = np.zeros((nx, nx))
        self.Quu = np.zeros((nu, nu))
        self.Qux = np.zeros((nu, nx))
        self.Hreg = np.zeros((nu, nu))
        self.L = np.zeros((nu, nu))
        self.VA = np.zeros((nx, nx))
        self.VB = np.zeros((nx, nu))
        self.col = np.zeros(nu)
        self.dV = np.zeros(2)
        self.gaps = np.zeros((c + 1, nx))  # multiple shooting: f(x_{t-1}, u_{t-1}) - x_t
        self.box = np.zeros((3 * nu + 10, nu))  # scratch of the compiled box step
        self.clamped = np.zeros(nu, dtype=np.bool_)
        self.nbox = np.zeros(1, dtype=np.int64)
        self.side = np.zeros((c, nu), dtype=np.int8)  # active set per knot: -1 / 0 / +1


class ILQGSolver:
    """iLQG for a robot (``step``/``step_derivatives`` model) and a :class:`Cost`.

    The solver keeps a workspace sized to the longest horizon seen so far;
    shorter horizons reuse its first rows, so replanning over a shrinking
    horizon allocates nothing. One solver per thread (its workspace and
    Pinocchio data are not shared safely).
    """

    def __init__(
        self, robot: DynamicsModel, cost: Cost, settings: ILQGSettings | None = None
    ) -> None:
        if getattr(cost, "nx", robot.nx) != robot.nx or getattr(cost, "nu", robot.nu) != robot.nu:
            raise DimensionError(
                f"cost is for nx={cost.nx}, nu={cost.nu} but the robot has nx={robot.nx}, "
                f"nu={robot.nu}"
            )
        self.robot = robot
        self.cost = cost
        self.settings = settings or ILQGSettings()
        self.dynamics = TrajectoryDynamics(robot)
        self.nx, self.nu = int(robot.nx), int(robot.nu)
        self._ws: _Workspace | None = None
        self._qp: BoxQP | None = None
        # the KKT tolerance of BoxQP, also applied to the compiled clamped step
        self._qp_kkt_tol = 1e-9
        self._n_proxsuite = 0
        self._adaptive_fuse = self.dynamics.has_limits
        self._native_sweep: Any = None  # the C++ sweep, False: none, None: not looked up yet

    def _workspace(self, T: int) -> _Workspace:
        if self._ws is None or self._ws.capacity < T:
            self._ws = _Workspace(T, self.nx, self.nu)
        return self._ws

    # ---------------------------------------------------------------- solve
    def solve(
        self,
        x0: np.ndarray,
        horizon: int,
        k0: int = 0,
        *,
        warm_start: Policy | None = None,
        us_init: np.ndarray | None = None,
        warm_trajectory: tuple[np.ndarray, np.ndarray, int] | None = None,
    ) -> ILQGResult:
        """Minimise (9) from ``x0 [nx]`` at step ``k0`` over ``horizon`` input steps.

        Initial guess: ``warm_start`` (a policy computed at ``k0' <= k0``, run in
        closed loop from ``x0``; beyond its horizon its last gain is held), else
        ``us_init [horizon, nu]`` open loop, else zero torques.

        If that rollout diverges (or its cost is not finite), the solver starts
        instead from a trajectory with gaps, the feasibility-driven multiple
        shooting of FDDP (Mastalli et al. 2020): the states and inputs of
        ``warm_trajectory = (xs [M+1, nx], us [M, nu], k0')`` (the warm start's
        nominal, computed at ``k0' <= k0``; its rows from ``k0`` on, the last
        held) with ``xs[0] = x0``, or without it the initial inputs at the
        constant state ``x0``. The gaps ``f(x_t, u_t) - x_{t+1}`` enter the
        backward pass and shrink to ``1 - alpha`` times theirs at each accepted
        step, so no guess can make the solve diverge. Should gaps be left
        when the iterations end, the returned nominal is the closed-loop
        rollout of the final policy (so the policy still reproduces it).
        """
        t_start = time.perf_counter()
        st = self.settings
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (self.nx,):
            raise DimensionError(f"x0 has shape {x0.shape}; the robot's state is ({self.nx},)")
        if not np.all(np.isfinite(x0)):
            raise DimensionError(f"x0={x0.tolist()} must be finite")
        if int(horizon) != horizon or horizon <= 0:
            raise DimensionError(f"horizon={horizon!r} must be a positive number of steps")
        if int(k0) != k0 or k0 < 0:
            raise DimensionError(f"k0={k0!r} must be a step index >= 0")
        T, k0 = int(horizon), int(k0)
        nx, nu = self.nx, self.nu
        ws = self._workspace(T)
        td = self.dynamics
        fuse = st.fuse_jacobians

        # ------------------------------------------------ initial rollout
        F0, r0 = ws.F0[:T], ws.r[:T]
        if warm_start is not None:
            if warm_start.nu != nu:
                raise DimensionError(f"warm_start has nu={warm_start.nu}, the robot nu={nu}")
            if warm_start.k0 > k0:
                raise DimensionError(
                    f"warm_start was computed at k0={warm_start.k0}, after the start k0={k0}"
                )
            warm_start.affine_rows(k0, T, nx, F0, r0)
        elif us_init is not None:
            u_i = np.asarray(us_init, dtype=float)
            if u_i.shape != (T, nu):
                raise DimensionError(f"us_init has shape {u_i.shape}; expected ({T}, {nu})")
            F0.fill(0.0)
            r0[:] = u_i
        else:
            F0.fill(0.0)
            r0.fill(0.0)
        cur, trial = 0, 1
        xs, us = ws.xs[cur][: T + 1], ws.us[cur][:T]
        gaps = ws.gaps[: T + 1]
        ws.side[:T] = 0  # no active-set guess carries over from another solve
        t_fw = time.perf_counter()
        ok = td.rollout(
            x0, F0, r0, xs, us, ws.Fx[cur][:T] if fuse else None, ws.Fu[cur][:T] if fuse else None
        )
        jac_current = fuse
        J = np.nan
        if ok:
            with np.errstate(over="ignore", invalid="ignore"):
                J = self.cost.total(k0, xs, us)
        feasible = True
        initial_guess, max_gap0 = "rollout", 0.0
        if not (ok and np.isfinite(J)):
            self._shooting_guess(x0, T, k0, xs, us, r0, warm_trajectory)
            if not td.defects(xs, us, gaps):
                raise SolverError(
                    "the initial guess diverges even one step at a time; check x0 and the model"
                )
            with np.errstate(over="ignore", invalid="ignore"):
                J = self.cost.total(k0, xs, us)
            if not np.isfinite(J):
                raise SolverError(f"the initial trajectory has cost {J}; check the cost and x0")
            feasible, jac_current = False, False
            initial_guess, max_gap0 = "shooting", float(np.max(np.abs(gaps)))
        forward_s = time.perf_counter() - t_fw
        history = [J]

        mu = float(st.reg_init)
        derivatives_s = backward_s = qp_s = 0.0
        qp_solves = 0
        self._n_proxsuite = 0
        iterations = 0
        reason = "max_iterations"
        converged = False
        gains_current = False
        alphas = np.asarray(st.alphas, dtype=float)
        last_accept = 0  # index in alphas of the last accepted step size

        while True:
            xs, us = ws.xs[cur][: T + 1], ws.us[cur][:T]
            Fx, Fu = ws.Fx[cur][:T], ws.Fu[cur][:T]
            # -------------------------------------------- derivatives
            t0 = time.perf_counter()
            if not jac_current:
                td.linearize(xs, us, Fx, Fu)
                jac_current = True
            d = ws.derivs.head(T)
            self.cost.derivatives_batch(k0, xs, us, d)
            derivatives_s += time.perf_counter() - t0
            # -------------------------------------------- backward pass
            t0 = time.perf_counter()
            while True:
                ok, nqp, tq = self._backward(ws, T, mu, st.reg_state, Fx, Fu, d, us, not feasible)
                qp_solves += nqp
                qp_s += tq
                if ok:
                    break
                mu = max(mu * st.reg_increase, st.reg_min)
                if mu > st.reg_max:
                    break
            backward_s += time.perf_counter() - t0
            if mu > st.reg_max:
                reason, converged = "regularisation_limit", False
                break
            gains_current = True
            k, K = ws.k[:T], ws.K[:T]
            grad = float(np.max(np.abs(k) / (1.0 + np.abs(us)), initial=0.0))
            if grad < st.tol_grad and feasible:
                reason, converged = "gradient", True
                break
            if iterations >= st.max_iterations:
                reason, converged = "max_iterations", False
                break
            dV1, dV2 = float(ws.dV[0]), float(ws.dV[1])
            if not feasible:
                # FDDP's model of the cost change along a step that also closes
                # the gaps (Mastalli et al. 2020, eqs. 17-18), in our signs.
                Vx, Vxx = ws.Vx[: T + 1], ws.Vxx[: T + 1]
                Vxx_f = np.einsum("tij,tj->ti", Vxx, gaps)
                dg = -dV1 - float(np.einsum("ti,ti->", Vx, gaps))
                dq = -2.0 * dV2 + float(np.einsum("ti,ti->", Vxx_f, gaps))
            # -------------------------------------------- line search
            t0 = time.perf_counter()
            accepted = None
            xs_t, us_t = ws.xs[trial][: T + 1], ws.us[trial][:T]
            r_t = ws.r[:T]
            fused = False
            for i_alpha, alpha in enumerate(alphas):
                # With torque limits the line search often backs off several
                # times; Jacobians are then fused only into the trial expected
                # to pass (the step index that passed last time), the others
                # are plain rollouts and an accepted plain one is linearised
                # afterwards. Without limits every trial is fused, as before.
                fused = fuse and (not self._adaptive_fuse or i_alpha == last_accept)
                Fx_t = ws.Fx[trial][:T] if fused else None
                Fu_t = ws.Fu[trial][:T] if fused else None
                kern.affine_offsets(us, xs[:T], K, k, alpha, r_t)
                if feasible:
                    ok = td.rollout(x0, K, r_t, xs_t, us_t, Fx_t, Fu_t)
                else:
                    ok = td.rollout(x0, K, r_t, xs_t, us_t, Fx_t, Fu_t, gaps, 1.0 - alpha)
                if not ok:
                    continue
                # A trial can stay finite but far enough out that its cost
                # overflows to inf: a rejected step like any other, not a warning.
                with np.errstate(over="ignore", invalid="ignore"):
                    J_new = self.cost.total(k0, xs_t, us_t)
                if not np.isfinite(J_new):
                    continue
                actual = J - J_new
                if feasible:
                    expected = -(alpha * dV1 + alpha * alpha * dV2)
                    take = (expected > 0 and actual >= st.accept_ratio * expected) or (
                        expected <= 0 and actual > 0
                    )
                else:
                    dv = -float(np.einsum("ti,ti->", Vxx_f, xs_t - xs))
                    expected = alpha * (dg + dv) + 0.5 * alpha * alpha * (dq - 2.0 * dv)
                    # a step that closes gaps may raise the cost: allow twice
                    # the predicted rise (FDDP's th_acceptnegstep = 2)
                    take = (
                        actual >= st.accept_ratio * expected
                        if expected > 0
                        else actual >= 2.0 * expected
                    )
                if take:
                    accepted = (float(alpha), J_new)
                    last_accept = i_alpha
                    break
            forward_s += time.perf_counter() - t0
            iterations += 1
            if accepted is None:
                mu = max(mu * st.reg_increase, st.reg_min)
                history.append(J)
                if mu > st.reg_max:
                    reason, converged = "regularisation_limit", False
                    break
                continue
            alpha, J_new = accepted
            cur, trial = trial, cur
            jac_current = fused
            gains_current = False
            rel = abs(J - J_new) / max(abs(J), np.finfo(float).tiny)
            J = J_new
            history.append(J)
            was_feasible = feasible
            if not feasible:
                if alpha == 1.0:
                    feasible = True
                else:
                    gaps *= 1.0 - alpha
                    scale = 1.0 + float(np.max(np.abs(ws.xs[cur][: T + 1])))
                    feasible = float(np.max(np.abs(gaps))) <= 1e-12 * scale
            if alpha >= st.alpha_large:
                mu /= st.reg_decrease
                if mu < st.reg_min:
                    mu = 0.0
            elif alpha <= st.alpha_small:
                mu = max(mu * st.reg_increase, st.reg_min)
            if was_feasible and rel < st.tol_cost_rel:
                reason, converged = "cost_change", True
                break

        xs, us = ws.xs[cur][: T + 1], ws.us[cur][:T]
        Fx, Fu = ws.Fx[cur][:T], ws.Fu[cur][:T]
        if not feasible:
            # Gaps left: the nominal becomes the closed-loop rollout of the
            # policy (the last gains about the gapped nominal), so that the
            # returned policy reproduces its trajectory.
            t0 = time.perf_counter()
            if not gains_current:
                if not jac_current:
                    td.linearize(xs, us, Fx, Fu)
                    jac_current = True
                d = ws.derivs.head(T)
                self.cost.derivatives_batch(k0, xs, us, d)
                ok, nqp, tq = self._backward(ws, T, max(mu, st.reg_min), 0.0, Fx, Fu, d, us, True)
                qp_solves += nqp
                qp_s += tq
                if not ok:
                    raise SolverError("the solve ended with open gaps and no usable gains")
            K = ws.K[:T]
            r_f = ws.r[:T]
            kern.affine_offsets(us, xs[:T], K, ws.k[:T], 0.0, r_f)
            xs_t, us_t = ws.xs[trial][: T + 1], ws.us[trial][:T]
            ok = td.rollout(x0, K, r_f, xs_t, us_t, ws.Fx[trial][:T], ws.Fu[trial][:T])
            if ok:
                with np.errstate(over="ignore", invalid="ignore"):
                    J = self.cost.total(k0, xs_t, us_t)
            if not (ok and np.isfinite(J)):
                raise SolverError(
                    f"the gaps of the multiple-shooting start were not closed in {iterations} "
                    f"iterations and the policy diverges from x0"
                )
            cur, trial = trial, cur
            xs, us = ws.xs[cur][: T + 1], ws.us[cur][:T]
            Fx, Fu = ws.Fx[cur][:T], ws.Fu[cur][:T]
            jac_current, gains_current = True, False
            history.append(J)
            converged = False
            forward_s += time.perf_counter() - t0
        # The policy's gains: an unregularised backward pass at the returned
        # nominal trajectory (regularisation only if Quu is not positive definite there).
        t0 = time.perf_counter()
        if not (gains_current and jac_current):
            if not jac_current:
                td.linearize(xs, us, Fx, Fu)
            d = ws.derivs.head(T)
            self.cost.derivatives_batch(k0, xs, us, d)
        derivatives_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        mu_f = 0.0
        while True:
            ok, nqp, tq = self._backward(ws, T, mu_f, 0.0, Fx, Fu, ws.derivs.head(T), us, False)
            qp_solves += nqp
            qp_s += tq
            if ok or mu_f > st.reg_max:
                break
            mu_f = max(mu_f * st.reg_increase, st.reg_min)
        backward_s += time.perf_counter() - t0
        if not ok:
            raise SolverError("no positive definite backward pass at the final trajectory")
        K = ws.K[:T].copy()
        r = us - np.einsum("tij,tj->ti", K, xs[:T])
        lo, hi = td.lohi
        policy = AffinePolicy(k0, K, r, lo, hi)
        xs_out, us_out = xs.copy(), us.copy()
        xs_out.setflags(write=False)
        us_out.setflags(write=False)
        hist = np.asarray(history)
        hist.setflags(write=False)
        total_s = time.perf_counter() - t_start
        return ILQGResult(
            policy=policy,
            xs=xs_out,
            us=us_out,
            cost=float(J),
            cost_history=hist,
            iterations=iterations,
            converged=converged,
            reason=reason,
            regularisation=float(mu),
            qp_solves=qp_solves,
            timings=ILQGTimings(derivatives_s, backward_s, forward_s, qp_s, total_s),
            k0=k0,
            qp_proxsuite=self._n_proxsuite,
            initial_guess=initial_guess,
            initial_max_gap=max_gap0,
        )

    def _shooting_guess(
        self,
        x0: np.ndarray,
        T: int,
        k0: int,
        xs: np.ndarray,
        us: np.ndarray,
        r0: np.ndarray,
        warm_trajectory: tuple[np.ndarray, np.ndarray, int] | None,
    ) -> None:
        """States and inputs of a multiple-shooting start (see :meth:`solve`), in place."""
        lo, hi = self.dynamics.lohi
        if warm_trajectory is not None:
            xw = np.asarray(warm_trajectory[0], dtype=float)
            uw = np.asarray(warm_trajectory[1], dtype=float)
            kw = int(warm_trajectory[2])
            if xw.ndim != 2 or xw.shape[1] != self.nx or uw.shape != (xw.shape[0] - 1, self.nu):
                raise DimensionError(
                    f"warm_trajectory has xs {xw.shape}, us {uw.shape}; expected [M+1, "
                    f"{self.nx}] and [M, {self.nu}]"
                )
            if kw > k0:
                raise DimensionError(f"warm_trajectory starts at k0={kw}, after the start {k0}")
            i0 = k0 - kw
            rows_x = np.minimum(np.arange(i0, i0 + T + 1), xw.shape[0] - 1)
            rows_u = np.minimum(np.arange(i0, i0 + T), uw.shape[0] - 1)
            xs[:] = xw[rows_x]
            us[:] = uw[rows_u]
        else:
            xs[:] = x0
            np.clip(r0, lo, hi, out=us)
        xs[0] = x0
        np.clip(us, lo, hi, out=us)

    # ------------------------------------------------------------ backward
    def _sweep(self) -> Any:
        """The Riccati sweep: the C++ one of :mod:`evtele.native` (the same numbers)
        when it is available, else the numba kernel."""
        if self._native_sweep is None:
            from evtele import native

            self._native_sweep = native.backward_sweep() or False
        return self._native_sweep or kern.backward_sweep

    def _run_sweep(self, sweep: Any, args: tuple[Any, ...]) -> tuple[int, int]:
        """``sweep(*args)``; the numba kernel if the C++ sweep refuses its arguments
        (it checks them all before it computes), ZeroDivisionError where it would raise."""
        if sweep is kern.backward_sweep:
            return sweep(*args)  # type: ignore[no-any-return]
        try:
            code, t = sweep(*args)
        except (ValueError, TypeError, BufferError):
            self._native_sweep = False
            return kern.backward_sweep(*args)  # type: ignore[no-any-return]
        if code == kern.SWEEP_ZERO_DIVISION:  # where the numba kernel raises
            raise ZeroDivisionError("division by zero")
        return code, t

    def _backward(
        self,
        ws: _Workspace,
        T: int,
        mu: float,
        xreg: float,
        Fx: np.ndarray,
        Fu: np.ndarray,
        d: StageDerivatives,
        us: np.ndarray,
        has_gaps: bool = False,
    ) -> tuple[bool, int, float]:
        """One Riccati sweep with box QPs where needed. Returns ``(ok, qp_solves, qp_time)``.

        ``has_gaps``: the nominal has the gaps ``ws.gaps`` (multiple shooting).
        """
        lohi = self.dynamics.lohi
        has_limits = self.dynamics.has_limits
        gaps = ws.gaps
        ws.Vx[T] = d.vx
        ws.Vxx[T] = d.vxx
        if has_gaps:
            kern.add_gap_term(T, ws.Vx, ws.Vxx, gaps)
        ws.dV[:] = 0.0
        ws.nbox[0] = 0
        kkt_tol = self._qp_kkt_tol
        k, K = ws.k[:T], ws.K[:T]
        Vx, Vxx = ws.Vx[: T + 1], ws.Vxx[: T + 1]
        t = T - 1
        nqp, tq = 0, 0.0
        sweep = self._sweep()
        while t >= 0:
            args = (
                t,
                mu,
                xreg,
                Fx,
                Fu,
                d.lx,
                d.lu,
                d.lxx,
                d.luu,
                d.lux,
                Vx,
                Vxx,
                k,
                K,
                us,
                lohi,
                has_limits,
                ws.Qx,
                ws.Qu,
                ws.Qxx,
                ws.Quu,
                ws.Qux,
                ws.Hreg,
                ws.L,
                ws.VA,
                ws.VB,
                ws.col,
                ws.dV,
                gaps,
                has_gaps,
                ws.box,
                ws.clamped,
                kkt_tol,
                ws.nbox,
                ws.side,
            )
            code, t = self._run_sweep(sweep, args)
            if code == kern.SWEEP_DONE:
                break
            if code == kern.SWEEP_NOT_PD:
                return False, nqp + int(ws.nbox[0]), tq
            t0 = time.perf_counter()
            if self._qp is None:
                self._qp = BoxQP(
                    self.nu, eps_abs=self.settings.qp_eps_abs, max_iter=self.settings.qp_max_iter
                )
            qp = self._qp
            try:
                qp._solve_inplace(ws.Hreg, ws.Qu, lohi[0] - us[t], lohi[1] - us[t])
                qp.free_gain(ws.Hreg, ws.Qux, qp._clamped_buf, K[t])
            except SolverError:
                # An ill-conditioned knot QP: treated like a Quu that is not
                # positive definite, so the caller raises mu (which conditions it).
                tq += time.perf_counter() - t0
                return False, nqp + int(ws.nbox[0]), tq
            k[t] = qp._x
            ws.side[t] = np.where(qp._clamped_buf, np.where(qp._x <= lohi[0] - us[t], -1, 1), 0)
            kern.finish_knot(t, k, K, ws.Qx, ws.Qu, ws.Qxx, ws.Quu, ws.Qux, Vx, Vxx, ws.dV, xreg)
            if has_gaps:
                kern.add_gap_term(t, ws.Vx, ws.Vxx, gaps)
            tq += time.perf_counter() - t0
            nqp += 1
            self._n_proxsuite += 1
            t -= 1
        return True, nqp + int(ws.nbox[0]), tq
