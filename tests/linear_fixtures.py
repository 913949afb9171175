"""The double integrator under a KF and an LQR controller (evtele.sim.linear), as the
tests build it: by default 40 steps, a replan every 20, seed 0, the ideal link."""

from __future__ import annotations

import numpy as np

from evtele.sim.linear import build_linear_setup, double_integrator
from evtele.transport.link import LinkSettings


def double_integrator_setup(
    link: LinkSettings | None = None,
    *,
    n_steps: int = 40,
    replan_every: int = 20,
    delta_est: float = 1.0,
    delta_ctrl: float = 1e-6,
    seed: int = 0,
):
    return build_linear_setup(
        double_integrator(0.01),
        x0=np.array([1.0, 0.0]),
        x_goal=np.zeros(2),
        n_steps=n_steps,
        replan_every=replan_every,
        process_std=1e-3,
        measurement_std=0.01,
        C=np.array([[1.0, 0.0]]),
        Q_lqr=np.diag([10.0, 1.0]),
        R_lqr=np.array([[0.1]]),
        delta_est=delta_est,
        delta_ctrl=delta_ctrl,
        seed=seed,
        link=link,
    )
