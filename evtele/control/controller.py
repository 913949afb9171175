"""Control design methods C (eq. (4)) behind one interface, as in ``docs/CONTRACTS.md``.

A :class:`Controller` turns the current step and state (or state prediction
``x_check``) into a policy, ``design(k, x) -> Policy``, and prices any policy
with the same cost, ``cost_of(policy, k, x) = J_pi(k, x)`` (eq. (9), by
:func:`~evtele.control.policies.policy_cost`), which the control trigger (17)
compares. The base class validates the inputs and owns the loop; a subclass
fills :meth:`Controller._design`.

- :class:`ILQGController`: the paper's choice (Sec. IV-B). The horizon is the
  time left, ``M = k_end - k``; each design warm-starts from the previous
  policy shifted to the new step.
- :class:`LQRController`: constant-gain LQR (eq. (8)) around an equilibrium.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from evtele.control.costs import Cost, QuadraticCost
from evtele.control.dynamics import DynamicsModel
from evtele.control.ilqg import ILQGResult, ILQGSettings, ILQGSolver
from evtele.control.lqr import dare_gain, linearize_at
from evtele.control.policies import AffinePolicy, LQRPolicy, Policy, policy_cost
from evtele.errors import ConfigError, DimensionError

__all__ = ["Controller", "ILQGController", "LQRController"]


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
    start step and run in closed loop from the new state); ``last_result``
    holds the solver's :class:`~evtele.control.ilqg.ILQGResult`. Call
    :meth:`reset` to forget the previous solution.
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

    @property
    def settings(self) -> ILQGSettings:
        return self.solver.settings

    def reset(self) -> None:
        """Drop the warm start: the next design starts cold."""
        self.last_result = None

    def _design(self, k: int, x: np.ndarray) -> AffinePolicy:
        M = self.k_end - k
        warm = self.last_result.policy if self.last_result is not None else None
        if warm is not None and warm.k0 > k:
            warm = None  # a policy from the future cannot seed the past
        us_init = None
        if warm is None and self._us_init is not None:
            us_init = self._us_init[k : k + M]
            if us_init.shape[0] != M:
                raise DimensionError(
                    f"us_init covers {self._us_init.shape[0]} steps; it must reach "
                    f"k_end={self.k_end}"
                )
        result = self.solver.solve(x, M, k, warm_start=warm, us_init=us_init)
        self.last_result = result
        return result.policy

    def cost_of(self, policy: Policy, k: int, x: np.ndarray) -> float:
        """``J_pi(k, x)``; for the policy just designed, at its own start, the solver's cost.

        The two are the same number (the policy reproduces the nominal
        trajectory it was computed with; a test checks this), so the rollout is
        skipped in that case.
        """
        res = self.last_result
        if (
            res is not None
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
