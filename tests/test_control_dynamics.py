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


@pytest.mark.parametrize("name", ["two_link_arm", "ur5"])
def test_table_kernel_rollouts_equal_the_per_array_kernels_bit_for_bit(name) -> None:
    """The two-argument table kernel (C-contiguous arrays) against the per-array kernels.

    A Fortran-ordered copy of ``F`` (or of ``Fx``) makes the rollout take the
    per-array path; the results must be the same bits, with and without
    Jacobians and gaps, and for ``linearize``.
    """
    robot = load_robot(name)
    td = TrajectoryDynamics(robot)
    rng = np.random.default_rng(1)
    T, nx, nu = 30, robot.nx, robot.nu
    F = 0.5 * rng.standard_normal((T, nu, nx))
    r = 5.0 * rng.standard_normal((T, nu))
    gaps = 1e-3 * rng.standard_normal((T + 1, nx))
    x0 = 0.3 * rng.standard_normal(nx)
    F_f = np.asfortranarray(F)
    xs0, us0 = np.zeros((T + 1, nx)), np.zeros((T, nu))
    assert td._table(xs0, us0, F, r, None, None, None, 0.0) is not None
    assert td._table(xs0, us0, F_f, r, None, None, None, 0.0) is None
    xs0.setflags(write=False)  # an output the kernel would write through its address
    assert td._table(xs0, us0, F, r, None, None, None, 0.0) is None

    def run(Fm, jac, with_gaps):
        xs, us = np.zeros((T + 1, nx)), np.zeros((T, nu))
        Fx = np.zeros((T, nx, nx)) if jac else None
        Fu = np.zeros((T, nx, nu)) if jac else None
        g = gaps if with_gaps else None
        assert td.rollout(x0, Fm, r, xs, us, Fx, Fu, g, 0.25 if with_gaps else 0.0)
        return [a for a in (xs, us, Fx, Fu) if a is not None]

    for jac in (False, True):
        for with_gaps in (False, True):
            fast, ref = run(F, jac, with_gaps), run(F_f, jac, with_gaps)
            for a, b in zip(fast, ref, strict=True):
                assert a.tobytes() == b.tobytes(), (jac, with_gaps)
    xs, us, Fx, Fu = run(F, True, False)
    Fx2, Fu2 = np.zeros_like(Fx), np.zeros_like(Fu)
    td.linearize(xs, us, Fx2, Fu2)
    Fx3, Fu3 = np.asfortranarray(np.zeros_like(Fx)), np.zeros_like(Fu)
    td.linearize(xs, us, Fx3, Fu3)  # Fortran-ordered Fx: the per-array kernel
    assert Fx2.tobytes() == Fx.tobytes() and Fu2.tobytes() == Fu.tobytes()
    assert np.ascontiguousarray(Fx3).tobytes() == Fx.tobytes() and Fu3.tobytes() == Fu.tobytes()
