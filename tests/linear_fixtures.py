"""The double integrator under a KF and an LQR controller (evtele.sim.linear), as the
operator-node tests build it: 40 steps, a replan every 20, seed 0."""

from __future__ import annotations

import numpy as np

from evtele.sim.linear import build_linear_setup, double_integrator
from evtele.transport.link import LinkSettings


def double_integrator_setup(link: LinkSettings | None):
    return build_linear_setup(
        double_integrator(0.01),
        x0=np.array([1.0, 0.0]),
        x_goal=np.zeros(2),
        n_steps=40,
        replan_every=20,
        process_std=1e-3,
        measurement_std=0.01,
        C=np.array([[1.0, 0.0]]),
        Q_lqr=np.diag([10.0, 1.0]),
        R_lqr=np.array([[0.1]]),
        delta_est=1.0,
        delta_ctrl=1e-6,
        seed=0,
        link=link,
    )
