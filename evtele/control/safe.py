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
"""

from __future__ import annotations

import numpy as np

from evtele.errors import ConfigError

__all__ = ["safe_action", "default_damping_time_s"]


def default_damping_time_s(robot) -> float:
    """``10 ts_s``, the default ``tau_s`` of :func:`safe_action`."""
    return 10.0 * float(robot.ts_s)


def safe_action(robot, x: np.ndarray, *, damping_time_s: float | None = None) -> np.ndarray:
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
