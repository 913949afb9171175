"""Lean rollouts/linearisation equal RobotModel.step/step_derivatives; the paper episode is fast."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control import ILQGController, paper_arm_cost
from evtele.control.benchmarks import replanning_episode
from evtele.control.dynamics import TrajectoryDynamics
from evtele.robot import load_robot


@pytest.mark.parametrize(
    ("name", "integrator", "limits"),
    [
        ("two_link_arm", "euler", None),
        ("ur5", "euler", "urdf"),
        ("two_link_arm", "rk4", [0.5, 0.5]),
    ],
)
def test_rollout_and_jacobians_match_the_robot_model(name, integrator, limits) -> None:
    robot = load_robot(
        name, integrator=integrator, u_max=None if limits in (None, "urdf") else limits
    )
    td = TrajectoryDynamics(robot)
    assert td.fast == (integrator == "euler")
    rng = np.random.default_rng(0)
    T, nx, nu = 40, robot.nx, robot.nu
    F = 0.5 * rng.standard_normal((T, nu, nx))
    r = 5.0 * rng.standard_normal((T, nu))
    xs, us = np.zeros((T + 1, nx)), np.zeros((T, nu))
    Fx, Fu = np.zeros((T, nx, nx)), np.zeros((T, nx, nu))
    x0 = 0.3 * rng.standard_normal(nx)
    assert td.rollout(x0, F, r, xs, us, Fx, Fu)
    x = x0.copy()
    for t in range(T):
        u = np.clip(F[t] @ x + r[t], robot.u_min, robot.u_max)
        np.testing.assert_allclose(us[t], u, rtol=1e-12, atol=1e-12)
        x_next, A, B = robot.step_derivatives(x, u)
        np.testing.assert_allclose(Fx[t], A, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Fu[t], B, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(xs[t + 1], x_next, rtol=1e-12, atol=1e-12)
        x = x_next
    Fx2, Fu2 = np.zeros_like(Fx), np.zeros_like(Fu)
    td.linearize(xs, us, Fx2, Fu2)
    np.testing.assert_allclose(Fx2, Fx, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(Fu2, Fu, rtol=1e-13, atol=1e-14)


def test_rollout_reports_divergence() -> None:
    robot = load_robot("two_link_arm")
    td = TrajectoryDynamics(robot)
    T = 50
    xs, us = np.zeros((T + 1, 4)), np.zeros((T, 2))
    assert not td.rollout(np.zeros(4), np.zeros((T, 2, 4)), np.full((T, 2), np.nan), xs, us)


def test_closed_loop_paper_episode_reaches_the_goal() -> None:
    """20 s (2000 steps), replanning every 100 steps over the remaining horizon, J_pi twice.

    Its speed is measured in tools/bench_episode.py, against a reference in the same run;
    a wall-time bound here failed on a loaded machine (6.7 s against 5 s)."""
    robot = load_robot("two_link_arm")
    x0 = np.array([0.0, np.pi, 0.0, 0.0])
    xg = np.array([np.pi / 2, 0.0, 0.0, 0.0])
    K = 2000
    ctrl = ILQGController(robot, paper_arm_cost(xg), K)
    ctrl.design(0, x0)  # numba kernels compiled / loaded from cache before timing
    ctrl.reset()
    x = replanning_episode(
        robot, ctrl, x0, K, replan_every=100, delta_ctrl=1e-6, noise_std=2e-4, seed=0
    )
    assert np.abs(x - xg)[:2].max() < 0.01
