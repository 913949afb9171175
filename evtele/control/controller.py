"""Control design methods C (eq. (4)) behind one interface, as in ``docs/CONTRACTS.md``.

A :class:`Controller` turns the current step and state (or state prediction
``x_check``) into a policy, ``design(k, x) -> Policy``, and prices any policy
with the same cost, ``cost_of(policy, k, x) = J_pi(k, x)`` (eq. (9), by
:func:`~evtele.control.policies.policy_cost`), which the control trigger (17)
compares. The base class validates the inputs and owns the loop; a subclass
fills :meth:`Controller._design`.

- :class:`ILQGController`: the paper's choice (Sec. IV-B). The horizon is the
  time left, ``M = k_end - k``; each design warm-starts from the previous
  policy shifted to the new step. A replan that fails goes through a
  recovery chain (see the class) and never raises.
- :class:`LQRController`: constant-gain LQR (eq. (8)) around an equilibrium.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import replace
from typing import Any

import numpy as np

from evtele.control.costs import Cost, QuadraticCost
from evtele.control.dynamics import DynamicsModel
from evtele.control.ilqg import ILQGResult, ILQGSettings, ILQGSolver, ILQGTimings, RecoveryStep
from evtele.control.lqr import dare_gain, linearize_at
from evtele.control.policies import AffinePolicy, LQRPolicy, Policy, policy_cost, rollout_policy
from evtele.errors import ConfigError, DimensionError, SolverError

__all__ = ["Controller", "ILQGController", "LQRController", "gravity_hold_policy"]

#: The steps of :class:`ILQGController`'s recovery chain, in order.
RECOVERY_STEPS = (
    "first_solve",
    "shorter_line_search",
    "more_regularisation",
    "gravity_restart",
    "keep_previous",
)


def _gravity(robot: Any, q: np.ndarray) -> np.ndarray | None:
    """``g(q)`` if the robot model has it and it is not zero, else None."""
    fn = getattr(robot, "gravity_torque", None)
    if fn is None or getattr(robot, "mass_matrix", None) is None:
        return None
    g = np.asarray(fn(q), dtype=float)
    return g if np.any(np.abs(g) > 1e-9) else None


def gravity_hold_policy(
    robot: Any,
    x: np.ndarray,
    k0: int,
    horizon: int,
    *,
    u_ff: np.ndarray | None = None,
    omega_rad_s: float = 10.0,
) -> AffinePolicy:
    """Hold the configuration of ``x``: gravity compensation plus a joint-space PD.

    ``u = u_ff - Kp (q - q_x) - Kd v`` with ``Kp = omega^2 M(q_x)``,
    ``Kd = 2 omega M(q_x)`` (critically damped at ``omega_rad_s`` about the
    hold) and ``u_ff [horizon, nu]`` the feedforward (default: ``g(q_x)`` at
    every step). An open-loop gravity torque alone is no hold: about an
    unstable equilibrium (an arm standing up, xarm7, z1) a start perturbed by
    1e-6 falls within the 3 s horizon, and iLQG from that guess ends in a wild
    local optimum. Requires ``robot.mass_matrix`` and ``robot.gravity_torque``
    (a :class:`~evtele.robot.RobotModel`, ``nq = nv``).
    """
    x = np.asarray(x, dtype=float)
    nq = int(robot.nq)
    q = x[:nq]
    M = np.asarray(robot.mass_matrix(q), dtype=float)
    Kp, Kd = omega_rad_s**2 * M, 2.0 * omega_rad_s * M
    F = np.concatenate([-Kp, -Kd], axis=1)
    if u_ff is None:
        u_ff = np.tile(np.asarray(robot.gravity_torque(q), dtype=float), (horizon, 1))
    u_ff = np.asarray(u_ff, dtype=float)
    r = u_ff + (Kp @ q)[None, :]
    return AffinePolicy(k0, np.tile(F, (horizon, 1, 1)), r, robot.u_min, robot.u_max)


class Controller(ABC):
    """A control design method ``C: (k, x) -> pi_k`` (eq. (4)) with its cost ``J_pi``."""

    def __init__(self, robot: DynamicsModel, cost: Cost, k_end: int) -> None:
        if int(k_end) != k_end or k_end <= 0:
            raise DimensionError(f"k_end={k_end!r} must be a positive step index")
        if cost.nx != robot.nx or cost.nu != robot.nu:
            raise DimensionError(
                f"cost is for nx={cost.nx}, nu={cost.nu} but the robot has nx={robot.nx}, "
                f"nu={robot.nu}"
            )
        self.robot = robot
        self.cost = cost
        self.k_end = int(k_end)

    def design(self, k: int, x: np.ndarray) -> Policy:
        """Policy ``pi_k`` computed at step ``k`` from state ``x [nx]`` (eq. (4))."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.robot.nx,):
            raise DimensionError(f"x has shape {x.shape}; the robot's state is ({self.robot.nx},)")
        if int(k) != k or k < 0:
            raise DimensionError(f"k={k!r} must be a step index >= 0")
        if k >= self.k_end:
            raise DimensionError(
                f"k={k} is at or past the task's end k_end={self.k_end}; the horizon "
                f"k_end - k must be positive"
            )
        return self._design(int(k), x)

    @abstractmethod
    def _design(self, k: int, x: np.ndarray) -> Policy:
        """Subclass hook: ``k`` and ``x`` are validated."""

    def cost_of(self, policy: Policy, k: int, x: np.ndarray) -> float:
        """``J_pi(k, x)`` to ``k_end``: closed-loop nominal rollout (eq. (9), trigger (17))."""
        return policy_cost(policy, self.robot, self.cost, k, x, self.k_end)


class ILQGController(Controller):
    """iLQG design over the remaining horizon ``M = k_end - k`` (Sec. IV-B).

    Each :meth:`design` warm-starts from the previous policy (shifted to the new
    start step and run in closed loop from the new state; should that rollout
    diverge, the solver starts from the previous nominal trajectory with gaps,
    its multiple-shooting variant). ``last_result`` holds the solver's
    :class:`~evtele.control.ilqg.ILQGResult`. Call :meth:`reset` to forget the
    previous solution.

    First guess: ``us_init`` open loop (the paper's arm: zero torque). For a
    robot under gravity the guess is instead :func:`gravity_hold_policy` with
    ``us_init`` as its feedforward, because an open-loop hold falls off an
    unstable equilibrium.

    **Recovery.** When a solve raises :class:`~evtele.errors.SolverError` or
    returns a non-finite cost, the design tries, in order: a shorter line
    search (steps from 1/2 down to 2^-20), more regularisation
    (``reg_init = reg_min = 1e-3``), a restart from gravity compensation
    (:func:`gravity_hold_policy` at the current state, no warm start), and
    finally keeps the previous policy (at the first design, with none, the
    gravity-holding policy). Every step taken is in
    ``last_result.recovery``; ``last_result.replan_failed`` says the last one
    was reached. :meth:`design` never raises a solver failure.
    """

    def __init__(
        self,
        robot: DynamicsModel,
        cost: Cost,
        k_end: int,
        settings: ILQGSettings | None = None,
        us_init: np.ndarray | None = None,
    ) -> None:
        super().__init__(robot, cost, k_end)
        self.solver = ILQGSolver(robot, cost, settings)
        self.last_result: ILQGResult | None = None
        self._us_init = None if us_init is None else np.asarray(us_init, dtype=float)
        self._recovery_solvers: dict[str, ILQGSolver] = {}

    @property
    def settings(self) -> ILQGSettings:
        return self.solver.settings

    def reset(self) -> None:
        """Drop the warm start: the next design starts cold."""
        self.last_result = None

    def _recovery_solver(self, step: str) -> ILQGSolver:
        sv = self._recovery_solvers.get(step)
        if sv is None:
            st = self.settings
            if step == "shorter_line_search":
                st = replace(st, alphas=tuple(2.0 ** -np.arange(1, 21)))
            elif step == "more_regularisation":
                st = replace(st, reg_init=1e-3, reg_min=1e-3, alphas=tuple(2.0 ** -np.arange(21)))
            sv = ILQGSolver(self.robot, self.cost, st)
            self._recovery_solvers[step] = sv
        return sv

    def _design(self, k: int, x: np.ndarray) -> AffinePolicy:
        M = self.k_end - k
        prev = self.last_result
        if prev is not None and prev.policy.k0 > k:
            prev = None  # a policy from the future cannot seed the past
        warm = prev.policy if prev is not None else None
        warm_traj = None
        if prev is not None and not prev.replan_failed:
            warm_traj = (prev.xs, prev.us, prev.k0)
        us_init = None
        if warm is None and self._us_init is not None:
            us_init = self._us_init[k : k + M]
            if us_init.shape[0] != M:
                raise DimensionError(
                    f"us_init covers {self._us_init.shape[0]} steps; it must reach "
                    f"k_end={self.k_end}"
                )
        first: dict[str, Any] = {"warm_start": warm, "us_init": us_init}
        g = _gravity(self.robot, x[: getattr(self.robot, "nq", 0)]) if warm is None else None
        if g is not None:
            first = {"warm_start": gravity_hold_policy(self.robot, x, k, M, u_ff=us_init)}
        first["warm_trajectory"] = warm_traj
        steps: list[RecoveryStep] = []
        result = self._attempt("first_solve", self.solver, x, M, k, first, steps)
        if result is None:
            for name in ("shorter_line_search", "more_regularisation"):
                result = self._attempt(name, self._recovery_solver(name), x, M, k, first, steps)
                if result is not None:
                    break
        if result is None and _gravity(self.robot, x[: getattr(self.robot, "nq", 0)]) is not None:
            hold = {"warm_start": gravity_hold_policy(self.robot, x, k, M)}
            result = self._attempt(
                "gravity_restart", self._recovery_solver("gravity_restart"), x, M, k, hold, steps
            )
        if result is None:
            result = self._keep_previous(prev, x, k, M, steps)
        elif len(steps) > 1:
            result = replace(result, recovery=tuple(steps))
        self.last_result = result
        return result.policy

    def _attempt(
        self,
        step: str,
        solver: ILQGSolver,
        x: np.ndarray,
        M: int,
        k: int,
        kwargs: dict[str, Any],
        steps: list[RecoveryStep],
    ) -> ILQGResult | None:
        try:
            res = solver.solve(x, M, k, **kwargs)
        except SolverError as err:
            steps.append(RecoveryStep(step, False, str(err).splitlines()[0][:200]))
            return None
        if not np.isfinite(res.cost):
            steps.append(RecoveryStep(step, False, f"cost {res.cost}", res.iterations))
            return None
        steps.append(RecoveryStep(step, True, res.reason, res.iterations))
        return res

    def _keep_previous(
        self,
        prev: ILQGResult | None,
        x: np.ndarray,
        k: int,
        M: int,
        steps: list[RecoveryStep],
    ) -> ILQGResult:
        """The last step of the chain: the previous policy (or, with none, a gravity hold)."""
        if prev is not None:
            policy: AffinePolicy = prev.policy
            what = "kept the previous policy"
        else:
            u_ff = None
            if self._us_init is not None:
                u_ff = self._us_init[k : k + M]
            if _gravity(self.robot, x[: getattr(self.robot, "nq", 0)]) is not None:
                policy = gravity_hold_policy(self.robot, x, k, M, u_ff=u_ff)
            else:
                r = np.zeros((M, self.robot.nu)) if u_ff is None else np.asarray(u_ff)
                F = np.zeros((M, self.robot.nu, self.robot.nx))
                policy = AffinePolicy(k, F, r, self.robot.u_min, self.robot.u_max)
            what = "no previous policy: a gravity-holding one"
        steps.append(RecoveryStep("keep_previous", True, what))
        xs, us = rollout_policy(policy, self.robot, k, x, self.k_end)
        J = policy_cost(policy, self.robot, self.cost, k, x, self.k_end)
        for a in (xs, us):
            a.setflags(write=False)
        hist = np.array([J])
        hist.setflags(write=False)
        return ILQGResult(
            policy=policy,
            xs=xs,
            us=us,
            cost=float(J),
            cost_history=hist,
            iterations=sum(s.iterations for s in steps),
            converged=False,
            reason="replan_failed",
            regularisation=float("nan"),
            qp_solves=0,
            timings=ILQGTimings(0.0, 0.0, 0.0, 0.0, 0.0),
            k0=k,
            recovery=tuple(steps),
            replan_failed=True,
        )

    def cost_of(self, policy: Policy, k: int, x: np.ndarray) -> float:
        """``J_pi(k, x)``; for the policy just designed, at its own start, the solver's cost.

        The two are the same number (the policy reproduces the nominal
        trajectory it was computed with; a test checks this), so the rollout is
        skipped in that case.
        """
        res = self.last_result
        if (
            res is not None
            and not res.replan_failed
            and policy is res.policy
            and k == res.k0
            and np.array_equal(np.asarray(x, dtype=float), res.xs[0])
            and res.k0 + res.horizon == self.k_end
        ):
            return res.cost
        return super().cost_of(policy, k, x)


class LQRController(Controller):
    """Constant-gain LQR (eq. (8)) for the model linearised at ``(x_e, u_e)``.

    ``Q [nx, nx]`` and ``R [nu, nu]`` default to the stage weights of a
    :class:`QuadraticCost` (and ``x_e`` to its ``x_ref``); for the paper's cost,
    whose stage state weight is 0, pass ``Q`` explicitly. The gain is computed
    once; ``design(k, x)`` returns an :class:`LQRPolicy` starting at ``k``,
    ``u = clip(u_e + F (x - x_e))``.
    """

    def __init__(
        self,
        robot: DynamicsModel,
        cost: Cost,
        k_end: int,
        *,
        Q: np.ndarray | None = None,
        R: np.ndarray | None = None,
        x_e: np.ndarray | None = None,
        u_e: np.ndarray | None = None,
    ) -> None:
        super().__init__(robot, cost, k_end)
        if Q is None or R is None or x_e is None:
            if not isinstance(cost, QuadraticCost):
                raise ConfigError("give Q, R and x_e, or a QuadraticCost to take them from")
        Q_a = np.asarray(cost.Q if Q is None else Q, dtype=float)  # type: ignore[attr-defined]
        R_a = np.asarray(cost.R if R is None else R, dtype=float)  # type: ignore[attr-defined]
        x_ea = np.asarray(cost.x_ref if x_e is None else x_e, dtype=float)  # type: ignore[attr-defined]
        A, B, u_ea = linearize_at(robot, x_ea, u_e)
        self.A, self.B = A, B
        self.F, self.P = dare_gain(A, B, Q_a, R_a)
        self.x_e, self.u_e = x_ea, u_ea
        self.r = u_ea - self.F @ x_ea

    def _design(self, k: int, x: np.ndarray) -> LQRPolicy:
        return LQRPolicy(self.F, self.r, k0=k, u_min=self.robot.u_min, u_max=self.robot.u_max)
