"""Plausibility limits: what a node accepts even from a genuine, authenticated peer.

Authentication says who sent a message, not that it makes sense. The robot
runs a policy, and the operator resets its predictor to an estimate, only
when its numbers lie inside limits taken from the robot model (overridable in
the task's ``[security]`` table). A message outside them is rejected as
``implausible`` and changes nothing.

Defaults (:meth:`Plausibility.from_robot`), with ``u_ref`` the largest finite
torque limit of the robot (``[robot] u_max`` or the URDF efforts; 1000 N m if
it has none):

- ``max_gain = u_ref / 1e-5``: no entry of a gain ``F_t`` may command more than
  the strongest actuator's full torque for a state error of 1e-5 (rad, m,
  rad/s or m/s). The paper's arm with ``u_max = 10`` N m allows 1e6; its
  iLQG gains reach 3.3e3.
- ``max_offset = u_ref + nx * max_gain * x_ref``, ``x_ref`` the largest finite
  bound of the plausible state box below (100 if none): an offset ``r_t`` is
  ``u_bar_t - F_t x_bar_t`` and can be no larger for a plausible nominal
  trajectory (the arm's reach 5.1e3 against a limit of 8.8e7).
- plausible state box: each joint position within its URDF limits widened by
  ``margin`` (10 %) of the range plus ``0.1``; each velocity within
  ``(1 + margin) * velocityLimit + 0.1``. A joint with equal or infinite
  limits (URDF's "unspecified") has no bound.
- an estimate's covariance must be positive definite with every standard
  deviation at most the width of the state box (or ``max_std`` = 1e3 where the
  box is unbounded).
- a policy must be finite, have the robot's dimensions, start at most
  ``max_lead_s`` (10 s) after the current step (protocol v2 sends policies
  that take effect at a later step) and, if it has more than one step, not
  have ended before it (``k < k0 + M``; a one-step constant-gain policy is
  held).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Plausibility", "policy_problem", "estimate_problem", "require_torque_limits"]

_DEFAULT_U_REF = 1e3
_GAIN_RESOLUTION = 1e-5
_DEFAULT_X_REF = 100.0
_DEFAULT_MAX_STD = 1e3


@dataclass(frozen=True)
class Plausibility:
    """Limits on what a node accepts. Vectors are ``[nx]`` (``inf``: no bound)."""

    max_gain: float
    max_offset: float
    x_lo: tuple[float, ...]
    x_hi: tuple[float, ...]
    max_std: tuple[float, ...]
    max_lead_steps: int = 1000

    @staticmethod
    def from_robot(
        robot,
        *,
        max_gain: float | None = None,
        max_offset: float | None = None,
        margin: float = 0.1,
        max_lead_s: float = 10.0,
    ) -> Plausibility:
        """The documented defaults for ``robot`` (a :class:`~evtele.robot.RobotModel`)."""
        m = robot.model
        lo = np.asarray(m.lowerPositionLimit, dtype=float)
        hi = np.asarray(m.upperPositionLimit, dtype=float)
        with np.errstate(over="ignore", invalid="ignore"):
            span = hi - lo
        bounded = np.isfinite(span) & (span > 0)
        pad = np.where(bounded, margin * np.where(bounded, span, 0.0) + 0.1, np.inf)
        q_lo = np.where(bounded, lo - pad, -np.inf)
        q_hi = np.where(bounded, hi + pad, np.inf)
        vl = np.asarray(m.velocityLimit, dtype=float)
        v_ok = np.isfinite(vl) & (vl > 0)
        v_hi = np.where(v_ok, (1.0 + margin) * np.where(v_ok, vl, 0.0) + 0.1, np.inf)
        x_lo = np.concatenate([q_lo, -v_hi])
        x_hi = np.concatenate([q_hi, v_hi])
        with np.errstate(over="ignore", invalid="ignore"):
            width = x_hi - x_lo
        max_std = np.where(np.isfinite(width), width, _DEFAULT_MAX_STD)
        u = np.asarray(robot.u_max, dtype=float)
        u_fin = u[np.isfinite(u)]
        u_ref = float(u_fin.max()) if u_fin.size else _DEFAULT_U_REF
        gain = float(max_gain) if max_gain is not None else u_ref / _GAIN_RESOLUTION
        fin = np.concatenate([np.abs(x_lo), np.abs(x_hi)])
        fin = fin[np.isfinite(fin)]
        x_ref = float(fin.max()) if fin.size else _DEFAULT_X_REF
        nx = x_lo.shape[0]
        offset = float(max_offset) if max_offset is not None else u_ref + nx * gain * x_ref
        for name, v in (("max_gain", gain), ("max_offset", offset)):
            if not (v > 0) or math.isnan(v):
                raise ValueError(f"[security] {name}={v} must be > 0")
        return Plausibility(
            max_gain=gain,
            max_offset=offset,
            x_lo=tuple(x_lo.tolist()),
            x_hi=tuple(x_hi.tolist()),
            max_std=tuple(max_std.tolist()),
            max_lead_steps=int(round(max_lead_s / robot.ts_s)),
        )


def policy_problem(F: np.ndarray, r: np.ndarray, k0: int, k: int, lim: Plausibility) -> str | None:
    """Why the policy ``(F [M, nu, nx], r [M, nu])`` from ``k0`` is implausible at ``k``.

    ``None`` if it is plausible. Shapes and finiteness are checked by the caller.
    """
    M = F.shape[0]
    if k0 > k + lim.max_lead_steps:
        return f"starts at k0={k0}, more than {lim.max_lead_steps} steps after the step {k}"
    if M > 1 and k >= k0 + M:
        return f"ended at step {k0 + M - 1}, before the current step {k}"
    g = float(np.max(np.abs(F))) if F.size else 0.0
    if not g <= lim.max_gain:
        return f"gain {g:.3g} exceeds max_gain {lim.max_gain:.3g}"
    o = float(np.max(np.abs(r))) if r.size else 0.0
    if not o <= lim.max_offset:
        return f"offset {o:.3g} exceeds max_offset {lim.max_offset:.3g}"
    return None


def estimate_problem(mean: np.ndarray, cov: np.ndarray, lim: Plausibility) -> str | None:
    """Why the estimate ``N(mean [nx], cov [nx, nx])`` is implausible (``None``: it is not).

    Shapes, finiteness and positive definiteness are checked by the caller.
    """
    lo, hi = np.asarray(lim.x_lo), np.asarray(lim.x_hi)
    out = np.flatnonzero(~((mean >= lo) & (mean <= hi)))
    if out.size:
        i = int(out[0])
        return f"mean[{i}]={mean[i]:.6g} outside the plausible [{lo[i]:.6g}, {hi[i]:.6g}]"
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    big = np.flatnonzero(~(std <= np.asarray(lim.max_std)))
    if big.size:
        i = int(big[0])
        return f"std[{i}]={std[i]:.6g} exceeds {lim.max_std[i]:.6g}"
    return None


def require_torque_limits(robot, what: str = "a CAN run") -> None:
    """Refuse ``what`` for a robot with a joint whose torque is not limited.

    Every torque the robot applies is clipped to ``robot.u_max`` (the URDF
    efforts, or the task's ``[robot] u_max``); a real link must not be able
    to command an unbounded torque, so a joint with no limit is an error.
    """
    from evtele.errors import ConfigError

    u = np.asarray(robot.u_max, dtype=float)
    free = np.flatnonzero(~np.isfinite(u))
    if free.size:
        names = [robot.model.names[int(i) + 1] for i in free[:3]]  # joint 0 is the universe
        more = f" and {free.size - 3} more" if free.size > 3 else ""
        raise ConfigError(
            f"{what} needs a torque limit on every joint, and robot {robot.name!r} has none "
            f"on {', '.join(names)}{more} (URDF effort 0 or missing); set [robot] u_max "
            f"in the task file"
        )
