"""Joint position limits in the controller: a penalty in the cost, and the violation of a run.

The URDF's position limits ``q_min <= q <= q_max`` are not a constraint of
the iLQG problem (the box QPs are on the torques); they enter as a quadratic
penalty that is zero inside the limits shrunk by a margin ::

    p(q) = w * sum_i ( max(0, q_i - (q_max_i - m_i))^2 + max(0, (q_min_i + m_i) - q_i)^2 )

added to every stage cost (weight ``w``) and to the terminal cost (weight
``w_terminal``, larger, so that a terminal cost pulling towards a goal near
a limit does not outweigh it) (:class:`JointLimitPenalty`).
``m_i`` is ``margin_frac`` of the joint's range, at most ``margin_max_rad``, so
that the planned motion stays clear of the limits and the closed loop, whose
noise moves it off the plan, rarely crosses them. Inside the margin the
penalty, its gradient and Hessian are exactly zero, so a task that never
comes near its limits (the paper's arm, limits +-4 pi) is solved exactly as
without it.

A joint whose limits are equal (the URDF's "unspecified" 0, 0) or not finite
counts as unlimited, as in :func:`evtele.sim.task.default_task`.

:func:`joint_limit_violation` measures how far a trajectory went past the
URDF's limits (no margin): summary.json reports it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from evtele.control import _kernels as kern
from evtele.control.costs import Cost, StageDerivatives
from evtele.errors import DimensionError

__all__ = ["position_limits", "JointLimitPenalty", "with_joint_limits", "joint_limit_violation"]


def position_limits(robot: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """``(q_min [nq], q_max [nq])`` of a Pinocchio-backed robot, ``-inf/inf`` where unlimited.

    None if the robot has no model or no joint is limited.
    """
    model = getattr(robot, "model", None)
    if model is None or not hasattr(model, "lowerPositionLimit"):
        return None
    lo = np.array(model.lowerPositionLimit, dtype=float)
    hi = np.array(model.upperPositionLimit, dtype=float)
    unlimited = ~(np.isfinite(lo) & np.isfinite(hi)) | (hi <= lo) | (np.abs(lo) > 1e10)
    lo[unlimited], hi[unlimited] = -np.inf, np.inf
    if not np.any(np.isfinite(lo)):
        return None
    return lo, hi


class JointLimitPenalty(Cost):
    """``base`` plus the joint-limit penalty ``p(q)`` (module docstring) at every step.

    ``q_min``, ``q_max [nq]`` (``+-inf``: unlimited); ``weight`` ``w`` per
    step and ``terminal_weight`` at the end, in cost units per rad^2; the
    state is ``x = (q, v)`` with the first ``nq`` entries the joint positions.
    """

    def __init__(
        self,
        base: Cost,
        q_min: np.ndarray,
        q_max: np.ndarray,
        *,
        weight: float = 1e4,
        terminal_weight: float = 1e6,
        margin_frac: float = 0.02,
        margin_max_rad: float = 0.05,
    ) -> None:
        lo = np.asarray(q_min, dtype=float)
        hi = np.asarray(q_max, dtype=float)
        if lo.shape != hi.shape or lo.ndim != 1 or lo.shape[0] > base.nx:
            raise DimensionError(
                f"q_min {lo.shape} and q_max {hi.shape} must be [nq] with nq <= nx={base.nx}"
            )
        for name, w in (("weight", weight), ("terminal_weight", terminal_weight)):
            if not (np.isfinite(w) and w > 0):
                raise DimensionError(f"{name}={w!r} must be a positive number")
        self.base = base
        self.nx, self.nu = base.nx, base.nu
        self.nq = int(lo.shape[0])
        rng = np.where(np.isfinite(hi - lo), hi - lo, 0.0)
        m = np.minimum(margin_frac * rng, margin_max_rad)
        self.q_lo = lo + m  # where the penalty starts
        self.q_hi = hi - m
        self.weight = float(weight)
        self.terminal_weight = float(terminal_weight)

    def _inside(self, xs: np.ndarray, n_rows: int) -> bool:
        """Whether the positions of ``xs[:n_rows]`` are all inside the shrunk limits (a
        NaN is not), where the penalty, its gradient and Hessian are exactly 0."""
        if xs.ndim != 2 or xs.shape[0] < n_rows or xs.shape[1] < self.nq:
            q = xs[:n_rows, : self.nq]  # numpy says what is wrong
            return bool((q >= self.q_lo).all() and (q <= self.q_hi).all())
        return bool(kern.rows_inside(xs, n_rows, self.q_lo, self.q_hi))

    def _excess(self, q: np.ndarray) -> np.ndarray:
        """Signed excess past the shrunk limits (0 inside), same shape as ``q [..., nq]``."""
        return np.maximum(q - self.q_hi, 0.0) - np.maximum(self.q_lo - q, 0.0)

    def penalty(self, q: np.ndarray, weight: float | None = None) -> np.ndarray:
        """``p(q)`` for ``q [..., nq]`` (stage weight unless ``weight`` is given)."""
        e = self._excess(q)
        return (self.weight if weight is None else weight) * np.sum(e * e, axis=-1)

    # ------------------------------------------------------------ per step
    def stage(self, k: int, x: np.ndarray, u: np.ndarray) -> float:
        q = np.asarray(x)[: self.nq]
        if (
            kern.vector_inside(x, self.q_lo, self.q_hi)
            if type(x) is np.ndarray and x.ndim == 1 and x.shape[0] >= self.nq
            else bool((q >= self.q_lo).all() and (q <= self.q_hi).all())
        ):
            # inside the shrunk limits the penalty is exactly +0.0 (a NaN: below)
            return self.base.stage(k, x, u) + 0.0
        return self.base.stage(k, x, u) + float(self.penalty(q))

    def terminal(self, k: int, x: np.ndarray) -> float:
        p = self.penalty(np.asarray(x)[: self.nq], self.terminal_weight)
        return self.base.terminal(k, x) + float(p)

    def _add_grad_hess(self, q: np.ndarray, lx: np.ndarray, lxx: np.ndarray, w: float) -> None:
        e = self._excess(q)
        act = e != 0.0
        if not np.any(act):
            return
        nq = self.nq
        lx[..., :nq] += 2.0 * w * e
        idx = np.arange(nq)
        lxx[..., idx, idx] += 2.0 * w * act

    def stage_derivatives(
        self, k: int, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        lx, lu, lxx, luu, lux = self.base.stage_derivatives(k, x, u)
        lx, lxx = np.array(lx, dtype=float), np.array(lxx, dtype=float)
        self._add_grad_hess(np.asarray(x)[: self.nq], lx, lxx, self.weight)
        return lx, lu, lxx, luu, lux

    def terminal_derivatives(self, k: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vx, vxx = self.base.terminal_derivatives(k, x)
        vx, vxx = np.array(vx, dtype=float), np.array(vxx, dtype=float)
        self._add_grad_hess(np.asarray(x)[: self.nq], vx, vxx, self.terminal_weight)
        return vx, vxx

    # ------------------------------------------------------------- batched
    def stage_batch(self, k0: int, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        return self.base.stage_batch(k0, xs, us) + self.penalty(xs[:, : self.nq])

    def total(self, k0: int, xs: np.ndarray, us: np.ndarray) -> float:
        J = self.base.total(k0, xs, us)
        T = us.shape[0]
        if self._inside(xs, T + 1):
            return J  # no state past the shrunk limits: every excess is 0 (a NaN: below)
        p = float(np.sum(self.penalty(xs[:T, : self.nq])))
        p += float(self.penalty(xs[T, : self.nq], self.terminal_weight))
        # exactly the base cost when no state is past the shrunk limits
        return J + p if p else J

    def derivatives_batch(
        self, k0: int, xs: np.ndarray, us: np.ndarray, out: StageDerivatives
    ) -> None:
        self.base.derivatives_batch(k0, xs, us, out)
        T = us.shape[0]
        if self._inside(xs, T + 1):
            return  # every excess is 0: both additions below would add nothing
        self._add_grad_hess(xs[:T, : self.nq], out.lx, out.lxx, self.weight)
        self._add_grad_hess(xs[T, : self.nq], out.vx, out.vxx, self.terminal_weight)


def with_joint_limits(cost: Cost, robot: Any, **kw: float) -> Cost:
    """``cost`` with the robot's position-limit penalty, or ``cost`` itself if it has no limits."""
    lim = position_limits(robot)
    if lim is None:
        return cost
    return JointLimitPenalty(cost, lim[0], lim[1], **kw)


def joint_limit_violation(
    x_true: np.ndarray, q_min: np.ndarray, q_max: np.ndarray
) -> dict[str, float | int]:
    """How far ``x_true [K+1, nx]`` went past ``q_min <= q <= q_max`` (``[nq]``, ``+-inf`` = none).

    Returns ``joint_limit_violation`` (the largest excess over all steps and
    joints, rad or m, 0 if none), ``joint_limit_violation_steps`` (steps with
    any joint past a limit) and ``joint_limit_violation_joint`` (the joint
    index of the largest excess, -1 if none).
    """
    lo, hi = np.asarray(q_min, dtype=float), np.asarray(q_max, dtype=float)
    q = np.asarray(x_true, dtype=float)[:, : lo.shape[0]]
    e = np.maximum(np.maximum(q - hi, lo - q), 0.0)
    worst = float(np.max(e, initial=0.0))
    return {
        "joint_limit_violation": worst,
        "joint_limit_violation_steps": int(np.count_nonzero(np.any(e > 0.0, axis=1))),
        "joint_limit_violation_joint": int(np.unravel_index(np.argmax(e), e.shape)[1])
        if worst > 0
        else -1,
    }
