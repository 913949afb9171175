"""The robot's safe action: what it applies when no valid policy covers the step.

Gravity compensation plus joint damping, from Pinocchio::

    u = clip(g(q) - M(q) v / tau_s,  -u_max, u_max)

``g(q)`` is the generalised gravity (``computeGeneralizedGravity``), ``M(q)`` the
joint-space inertia (CRBA). The damping is scaled by the inertia so that every
joint's velocity decays alike, ``dv/dt = -v / tau_s`` up to the Coriolis terms,
whatever its load; ``tau_s`` defaults to ``10 ts_s`` (0.1 s at 100 Hz). Under
the semi-implicit Euler step, ``v+ = (1 - ts_s / tau_s) v``: stable for any
``tau_s > ts_s / 2``. A robot at rest stays at rest; a robot moving at ``v``
comes to rest about ``tau_s |v|`` further on. The torque is clipped to the
robot's limits like every applied torque, so a pose the limits cannot hold
(Baxter's outstretched neutral) sags.

It is a pure function of the model and the state: the robot evaluates it on
its own estimate, with nothing from the link.

:class:`Watchdog` decides when the robot uses it: at a step that no valid
policy covers (none has come yet, or the last one has ended), or, if a
silence time is configured (``[security] watchdog_silence_s``), when nothing
valid has arrived for longer than that. Event-based communication is silent
by design when all goes well (the paper's arm hears nothing from its operator
between 0 and 6 s), so the silence rule is off unless a task asks for it,
and only makes sense with traffic that a healthy link always carries.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from evtele.errors import ConfigError

__all__ = ["safe_action", "default_damping_time_s", "Watchdog", "policy_covers"]


def default_damping_time_s(robot: Any) -> float:
    """``10 ts_s``, the default ``tau_s`` of :func:`safe_action`."""
    return 10.0 * float(robot.ts_s)


def safe_action(robot: Any, x: np.ndarray, *, damping_time_s: float | None = None) -> np.ndarray:
    """Gravity compensation plus damping at state ``x [nx]``; returns ``u [nu]``."""
    tau = default_damping_time_s(robot) if damping_time_s is None else float(damping_time_s)
    if not (tau > 0.5 * robot.ts_s) or not np.isfinite(tau):
        raise ConfigError(
            f"damping_time_s={tau}: must be finite and > ts_s/2 = {0.5 * robot.ts_s} "
            f"(else the damped Euler step is unstable)"
        )
    x = np.asarray(x, dtype=float)
    q, v = x[: robot.nq], x[robot.nq :]
    u = robot.gravity_torque(q) - robot.mass_matrix(q) @ v / tau
    return robot.clip_torque(u)


def policy_covers(policy: Any, k: int) -> bool:
    """Whether ``policy`` (``k0``, ``horizon``) defines the input at step ``k``.

    A one-step (constant-gain) policy covers every step from its ``k0``; a
    longer one covers ``k0 .. k0 + M - 1``.
    """
    if policy is None:
        return False
    k0, M = int(policy.k0), int(policy.horizon)
    return k0 <= k and (M == 1 or k < k0 + M)


class Watchdog:
    """When the robot falls back to :func:`safe_action`, and how often it did.

    ``ts_s``: the sampling time; ``silence_s``: the longest time without a
    valid message before it engages (``None``: no silence rule);
    ``gap_steps``: how long a policy segment is held past its last step (its
    last row, as the predictors assume) before the policy counts as ended --
    on a lossy link the next segment may be on its way again. Call
    :meth:`heard` at each step a valid message arrived and :meth:`check` once
    per step; ``engaged_steps`` counts the steps it was engaged.
    """

    def __init__(self, ts_s: float, silence_s: float | None = None, gap_steps: int = 0) -> None:
        if silence_s is not None and (not (silence_s > 0) or not np.isfinite(silence_s)):
            raise ConfigError(f"watchdog_silence_s={silence_s}: must be a finite number > 0")
        if gap_steps < 0:
            raise ConfigError(f"gap_steps={gap_steps}: must be >= 0")
        self.silence_steps = None if silence_s is None else max(1, round(silence_s / ts_s))
        self.gap_steps = int(gap_steps)
        self.last_heard = 0  # the episode's start counts as heard
        self.engaged_steps = 0
        self.reasons: dict[str, int] = {}

    def heard(self, k: int) -> None:
        self.last_heard = int(k)

    def check(self, k: int, policy: Any) -> str | None:
        """``None`` if ``policy`` may run at ``k``; else why the safe action runs instead.

        Reasons: ``"no_policy"``, ``"policy_ended"``, ``"policy_not_started"``,
        ``"silence"``.
        """
        reason = None
        if policy is None:
            reason = "no_policy"
        elif not policy_covers(policy, k):
            if k < policy.k0:
                reason = "policy_not_started"
            elif k >= int(policy.k0) + int(policy.horizon) + self.gap_steps:
                reason = "policy_ended"
        elif self.silence_steps is not None and k - self.last_heard > self.silence_steps:
            reason = "silence"
        if reason is not None:
            self.engaged_steps += 1
            self.reasons[reason] = self.reasons.get(reason, 0) + 1
        return reason
