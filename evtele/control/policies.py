"""Control policies ``u_k = pi_{k0}(k, x_k)`` of eq. (5) and their cost ``J_pi`` (eq. (9)).

Every policy knows the step ``k0`` at which it was computed and its horizon
``M``: it covers the input steps ``k0 .. k0+M-1``. Three kinds exist:

- :class:`OpenLoopPolicy`: ``u_k = r_k`` (eq. (7));
- :class:`AffinePolicy`: ``u_k = F_k x_k + r_k`` (eq. (10)), what iLQG
  produces and what travels on the wire (``F [M, nu, nx]``, ``r [M, nu]``);
- :class:`LQRPolicy`: ``u_k = F x_k + r`` with one constant gain (eq. (8);
  ``r`` is the offset of an equilibrium, 0 for the paper's linear case).

Conventions, the same for all policies:

- **Outside the horizon** a policy holds its last gain: for ``k >= k0 + M``
  it applies ``(F_{M-1}, r_{M-1})`` (an open-loop policy holds ``r_{M-1}``).
  An LQR policy has ``M = 1`` and so holds its one gain forever. Evaluating
  at ``k < k0`` (before the policy existed) raises :class:`PolicyStepError`.
- **Torque limits**: the input is clipped to the robot's box
  ``[u_min, u_max]`` given at construction; infinite limits mean no clipping.

``policy_cost`` is ``J_pi(k, x)``: the cost (9) of applying the policy from
state ``x`` at step ``k`` until ``k_end``, computed as a **deterministic
closed-loop rollout of the nominal (noise-free) model**: stage costs for the
steps ``k .. k_end-1`` and the terminal cost at ``k_end``. The paper's
``J_pi`` is an expectation; the noise-free rollout is its certainty-equivalent
value, which is what the control trigger (17) needs: cheap, deterministic, the
same number on the robot and the operator side.
"""

from __future__ import annotations

import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from evtele.control.dynamics import DynamicsModel, TrajectoryDynamics, trajectory_dynamics
from evtele.errors import DimensionError, EvteleError

try:  # the ufunc np.clip ends in, without its wrappers (a fifth of its cost on [nu])
    from numpy._core.umath import clip as _clip  # type: ignore[attr-defined]
except ImportError:  # numpy < 2
    from numpy.core.umath import clip as _clip  # type: ignore[no-redef]

if TYPE_CHECKING:
    from evtele.control.costs import Cost

__all__ = [
    "Policy",
    "OpenLoopPolicy",
    "AffinePolicy",
    "LQRPolicy",
    "PolicyStepError",
    "policy_cost",
    "rollout_policy",
]


class PolicyStepError(EvteleError, ValueError):
    """A policy was evaluated at a step before the one it was computed at."""


def _limits(
    u_min: np.ndarray | None, u_max: np.ndarray | None, nu: int
) -> tuple[np.ndarray, np.ndarray]:
    lo = np.full(nu, -np.inf) if u_min is None else np.asarray(u_min, dtype=float).copy()
    hi = np.full(nu, np.inf) if u_max is None else np.asarray(u_max, dtype=float).copy()
    if lo.shape != (nu,):
        raise DimensionError(f"u_min has shape {lo.shape}; the policy has nu={nu}")
    if hi.shape != (nu,):
        raise DimensionError(f"u_max has shape {hi.shape}; the policy has nu={nu}")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        raise DimensionError(f"u_min={lo.tolist()} must be <= u_max={hi.tolist()} (no NaN)")
    lo.setflags(write=False)
    hi.setflags(write=False)
    return lo, hi


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, order="C", copy=True)
    a.setflags(write=False)
    return a


class Policy(ABC):
    """A policy ``pi_{k0}(k, x)`` (eq. (5)) over the input steps ``k0 .. k0+M-1``.

    The base class owns evaluation: it checks the step, maps it to the index
    ``i = min(k - k0, M - 1)`` (hold the last gain), asks the subclass for the
    affine terms at ``i`` and clips to ``[u_min, u_max]``.
    """

    def __init__(
        self, k0: int, horizon: int, nu: int, u_min: np.ndarray | None, u_max: np.ndarray | None
    ) -> None:
        if int(k0) != k0 or k0 < 0:
            raise DimensionError(f"k0={k0!r} must be a step index >= 0")
        if int(horizon) != horizon or horizon <= 0:
            raise DimensionError(f"horizon={horizon!r} must be a positive number of steps")
        self.k0 = int(k0)
        self.horizon = int(horizon)
        self.nu = int(nu)
        self.u_min, self.u_max = _limits(u_min, u_max, self.nu)
        self._clip = bool(np.any(np.isfinite(self.u_min)) or np.any(np.isfinite(self.u_max)))

    @property
    def M(self) -> int:
        """The horizon (number of input steps covered), the paper's ``M``."""
        return self.horizon

    @property
    def k_end(self) -> int:
        """First step past the horizon, ``k0 + M``."""
        return self.k0 + self.horizon

    def index(self, k: int) -> int:
        """Row of the policy used at step ``k``: ``min(k - k0, M - 1)``."""
        if k < self.k0:
            raise PolicyStepError(
                f"step k={k} is before the policy's start k0={self.k0}; a policy is "
                f"defined from the step it was computed at"
            )
        return min(int(k) - self.k0, self.horizon - 1)

    def __call__(self, k: int, x: np.ndarray) -> np.ndarray:
        """``u_k [nu] = clip(F_i x + r_i)`` with ``i = index(k)`` (eqs. (7), (8), (10))."""
        i = self.index(k)
        F, r = self.affine_terms(i)
        u = r.copy() if F is None else F @ np.asarray(x, dtype=float) + r
        if self._clip:
            _clip(u, self.u_min, self.u_max, out=u)
        return u

    @abstractmethod
    def affine_terms(self, i: int) -> tuple[np.ndarray | None, np.ndarray]:
        """``(F_i [nu, nx] or None, r_i [nu])`` at row ``i`` (``None``: no feedback)."""

    def affine_rows(self, k: int, n: int, nx: int, F_out: np.ndarray, r_out: np.ndarray) -> None:
        """Fill ``F_out [n, nu, nx]``, ``r_out [n, nu]`` with the terms for steps ``k .. k+n-1``.

        The vectorised form of :meth:`affine_terms` used by rollouts. Default:
        loops over rows; subclasses with stored arrays override it.
        """
        i0 = self.index(k)
        for t in range(n):
            F, r = self.affine_terms(min(i0 + t, self.horizon - 1))
            if F is None:
                F_out[t] = 0.0
            else:
                F_out[t] = F
            r_out[t] = r


def _fill_rows(src: np.ndarray, i0: int, n: int, out: np.ndarray) -> None:
    """``out[t] = src[min(i0 + t, M - 1)]`` for ``t < n`` without a per-row loop."""
    M = src.shape[0]
    m = max(0, min(n, M - i0))
    out[:m] = src[i0 : i0 + m]
    if m < n:
        out[m:n] = src[M - 1]


class OpenLoopPolicy(Policy):
    """Open-loop input trajectory ``u_k = r_k`` (eq. (7)); ``r [M, nu]``."""

    def __init__(
        self,
        k0: int,
        r: np.ndarray,
        u_min: np.ndarray | None = None,
        u_max: np.ndarray | None = None,
    ) -> None:
        r_a = np.asarray(r, dtype=float)
        if r_a.ndim != 2:
            raise DimensionError(f"r has shape {r_a.shape}; give the inputs as [M, nu]")
        super().__init__(k0, r_a.shape[0], r_a.shape[1], u_min, u_max)
        self.r = _readonly(r_a)

    def affine_terms(self, i: int) -> tuple[None, np.ndarray]:
        return None, self.r[i]

    def affine_rows(self, k: int, n: int, nx: int, F_out: np.ndarray, r_out: np.ndarray) -> None:
        F_out[:n] = 0.0
        _fill_rows(self.r, self.index(k), n, r_out)


class AffinePolicy(Policy):
    """Time-varying affine policy ``u_k = clip(F_k x_k + r_k)`` (eq. (10)).

    ``F [M, nu, nx]``, ``r [M, nu]``, stored read-only. From iLQG's
    ``u = u_bar + K (x - x_bar)``: ``F = K``, ``r = u_bar - K x_bar``.
    """

    def __init__(
        self,
        k0: int,
        F: np.ndarray,
        r: np.ndarray,
        u_min: np.ndarray | None = None,
        u_max: np.ndarray | None = None,
    ) -> None:
        F_a = np.asarray(F, dtype=float)
        r_a = np.asarray(r, dtype=float)
        if F_a.ndim != 3:
            raise DimensionError(f"F has shape {F_a.shape}; give the gains as [M, nu, nx]")
        if r_a.shape != F_a.shape[:2]:
            raise DimensionError(
                f"r has shape {r_a.shape} but F has shape {F_a.shape}; r must be [M, nu] = "
                f"{F_a.shape[:2]}"
            )
        super().__init__(k0, F_a.shape[0], F_a.shape[1], u_min, u_max)
        self.nx = int(F_a.shape[2])
        self.F = _readonly(F_a)
        self.r = _readonly(r_a)

    def affine_terms(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.F[i], self.r[i]

    def __call__(self, k: int, x: np.ndarray) -> np.ndarray:
        """:meth:`Policy.__call__` with its row lookup inlined (the nodes call it
        several times per step); the same operations."""
        i = int(k) - self.k0
        if i < 0:
            self.index(k)  # raises PolicyStepError
        if i >= self.horizon:
            i = self.horizon - 1
        u = self.F[i] @ np.asarray(x, dtype=float) + self.r[i]
        if self._clip:
            _clip(u, self.u_min, self.u_max, out=u)
        return u

    def affine_rows(self, k: int, n: int, nx: int, F_out: np.ndarray, r_out: np.ndarray) -> None:
        i0 = self.index(k)
        _fill_rows(self.F, i0, n, F_out)
        _fill_rows(self.r, i0, n, r_out)

    def __repr__(self) -> str:
        return f"AffinePolicy(k0={self.k0}, M={self.horizon}, nu={self.nu}, nx={self.nx})"


class LQRPolicy(AffinePolicy):
    """Constant-gain policy ``u_k = clip(F x_k + r)`` (eq. (8)), valid for every ``k >= k0``.

    ``F [nu, nx]``, ``r [nu]`` (default 0; for a nonlinear robot linearised at
    an equilibrium ``(x_e, u_e)``, ``r = u_e - F x_e``). Stored as an
    :class:`AffinePolicy` of horizon 1, so it holds its gain forever and goes
    on the wire like any affine policy.
    """

    def __init__(
        self,
        F: np.ndarray,
        r: np.ndarray | None = None,
        k0: int = 0,
        u_min: np.ndarray | None = None,
        u_max: np.ndarray | None = None,
    ) -> None:
        F_a = np.asarray(F, dtype=float)
        if F_a.ndim != 2:
            raise DimensionError(f"F has shape {F_a.shape}; give the LQR gain as [nu, nx]")
        r_a = np.zeros(F_a.shape[0]) if r is None else np.asarray(r, dtype=float)
        if r_a.shape != (F_a.shape[0],):
            raise DimensionError(
                f"r has shape {r_a.shape}; give the offset as [nu] = ({F_a.shape[0]},)"
            )
        super().__init__(k0, F_a[None], r_a[None], u_min, u_max)

    @property
    def gain(self) -> np.ndarray:
        """The constant gain ``F [nu, nx]``."""
        return self.F[0]


# ----------------------------------------------------------------- J_pi
def rollout_policy(
    policy: Policy, robot: DynamicsModel, k: int, x: np.ndarray, k_end: int
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop nominal rollout of ``policy`` from ``x`` at step ``k`` to ``k_end``.

    Returns copies ``xs [k_end-k+1, nx]``, ``us [k_end-k, nu]``. The inputs are
    clipped to the robot's torque box (and to the policy's own).
    """
    xs, us = _rollout(policy, robot, k, x, k_end)
    return xs.copy(), us.copy()


def _rollout(
    policy: Policy, robot: DynamicsModel, k: int, x: np.ndarray, k_end: int
) -> tuple[np.ndarray, np.ndarray]:
    x_a = _check_rollout_args(policy, robot, k, x, k_end)
    td, n, xs, us, F, r, slow = _rows(policy, robot, k, k_end)
    if slow:
        return _rollout_slow(policy, robot, k, x_a, n, xs, us)
    td.rollout(x_a, F, r, xs, us)
    return xs, us


def _check_rollout_args(
    policy: Policy, robot: DynamicsModel, k: int, x: np.ndarray, k_end: int
) -> np.ndarray:
    x_a = np.asarray(x, dtype=float)
    if x_a.shape != (robot.nx,):
        raise DimensionError(f"x has shape {x_a.shape}; the robot's state is ({robot.nx},)")
    if policy.nu != robot.nu:
        raise DimensionError(f"policy has nu={policy.nu} but the robot has nu={robot.nu}")
    if int(k_end) != k_end or k_end < k:
        raise DimensionError(f"k_end={k_end!r} must be a step >= k={k}")
    return x_a


def _rows(
    policy: Policy, robot: DynamicsModel, k: int, k_end: int
) -> tuple[TrajectoryDynamics, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """``(td, n, xs, us, F, r, slow)``: the scratch buffers with the policy's rows for
    steps ``k .. k_end-1`` in ``F``, ``r``; ``slow`` if a policy box tighter than the
    robot's needs the plain loop."""
    n = int(k_end) - int(k)
    td = trajectory_dynamics(robot)
    xs, us, F, r = td.scratch(n)
    if n:
        policy.affine_rows(int(k), n, robot.nx, F, r)
        if policy._clip:
            # The robot's box is applied by the rollout; a tighter policy box is folded in here.
            lo = np.maximum(policy.u_min, td.lohi[0])
            hi = np.minimum(policy.u_max, td.lohi[1])
            if np.any(lo != td.lohi[0]) or np.any(hi != td.lohi[1]):
                return td, n, xs, us, F, r, True
    else:
        policy.index(int(k))
    return td, n, xs, us, F, r, False


def _rollout_slow(
    policy: Policy,
    robot: DynamicsModel,
    k: int,
    x: np.ndarray,
    n: int,
    xs: np.ndarray,
    us: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    xs[0] = x
    lo, hi = np.asarray(robot.u_min), np.asarray(robot.u_max)
    for t in range(n):
        us[t] = np.clip(policy(k + t, xs[t]), lo, hi)
        xs[t + 1] = robot.step(xs[t], us[t])
    return xs, us


def policy_cost(
    policy: Policy, robot: DynamicsModel, cost: Cost, k: int, x: np.ndarray, k_end: int
) -> float:
    """``J_pi(k, x)`` of eq. (9) by a deterministic closed-loop rollout of the nominal model.

    Stage costs ``g_j(x_j, u_j)`` for ``j = k .. k_end-1`` with
    ``u_j = pi(j, x_j)`` (clipped), plus the terminal cost ``g_{k_end}(x_{k_end})``.
    ``x [nx]``; ``k >= policy.k0``; ``k_end >= k`` (``k_end == k``: terminal
    cost only). Beyond the policy's horizon its last gain is held. Returns
    ``inf`` if the rollout diverges.
    """
    x_a = _check_rollout_args(policy, robot, k, x, k_end)
    td, n, xs, us, F, r, slow = _rows(policy, robot, k, k_end)
    if slow:
        xs, us = _rollout_slow(policy, robot, k, x_a, n, xs, us)
        return float("inf") if not np.all(np.isfinite(xs[-1])) else cost.total(int(k), xs, us)
    memo = _COST_MEMO.setdefault(td, [])
    for entry in memo:
        if entry.matches(cost, k, k_end, x_a, F, r):
            return entry.J
    td.rollout(x_a, F, r, xs, us)
    J = float("inf") if not np.all(np.isfinite(xs[-1])) else cost.total(int(k), xs, us)
    memo.insert(0, _CostEntry(cost, int(k), int(k_end), x_a.copy(), F.copy(), r.copy(), J))
    del memo[_COST_MEMO_SIZE:]
    return J


#: J_pi of the last few (policy rows, start, state) per rollout workspace. The
#: operator evaluates the same policy from the same state more than once per
#: decision (the chosen compact encoding, then the timeline that runs it); the
#: rollout is deterministic, so a hit returns the very number a rollout would.
_COST_MEMO: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_COST_MEMO_SIZE = 4


@dataclass(frozen=True, eq=False)
class _CostEntry:
    cost: object
    k: int
    k_end: int
    x: np.ndarray
    F: np.ndarray
    r: np.ndarray
    J: float

    def matches(
        self, cost: object, k: int, k_end: int, x: np.ndarray, F: np.ndarray, r: np.ndarray
    ) -> bool:
        return (
            cost is self.cost
            and k == self.k
            and k_end == self.k_end
            and F.shape == self.F.shape
            and bool((x == self.x).all())
            and bool((r == self.r).all())
            and bool((F == self.F).all())
        )
