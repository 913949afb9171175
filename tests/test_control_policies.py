"""Policies (eqs. (5), (7), (8), (10)), J_pi, LQR."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from evtele.control import (
    AffinePolicy,
    LQRController,
    LQRPolicy,
    OpenLoopPolicy,
    PolicyStepError,
    QuadraticCost,
    dare_gain,
    paper_arm_cost,
    policy_cost,
    rollout_policy,
)
from evtele.errors import ConfigError, DimensionError, SolverError
from evtele.robot import load_robot

XG = np.array([np.pi / 2, 0.0, 0.0, 0.0])


def _affine(M=5, nu=2, nx=4, k0=10, seed=0, **kw):
    rng = np.random.default_rng(seed)
    return AffinePolicy(k0, rng.standard_normal((M, nu, nx)), rng.standard_normal((M, nu)), **kw)


def test_affine_policy_is_eq10_and_holds_last_gain() -> None:
    p = _affine()
    x = np.arange(4.0)
    for i in range(5):
        np.testing.assert_allclose(p(10 + i, x), p.F[i] @ x + p.r[i])
    assert p.k0 == 10 and p.horizon == p.M == 5 and p.k_end == 15
    np.testing.assert_allclose(p(15, x), p.F[4] @ x + p.r[4])  # past the horizon: last gain
    np.testing.assert_allclose(p(1000, x), p.F[4] @ x + p.r[4])
    with pytest.raises(PolicyStepError, match="k0=10"):
        p(9, x)


def test_open_loop_policy_is_eq7() -> None:
    r = np.arange(6.0).reshape(3, 2)
    p = OpenLoopPolicy(4, r)
    np.testing.assert_array_equal(p(5, np.full(4, 7.0)), r[1])
    np.testing.assert_array_equal(p(99, np.zeros(4)), r[2])


def test_policies_clip_to_the_torque_box_and_inf_means_no_clip() -> None:
    lo, hi = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    p = _affine(u_min=lo, u_max=hi)
    big = 100 * np.ones(4)
    u = p(10, big)
    assert np.all(u >= lo) and np.all(u <= hi)
    free = _affine(u_min=np.full(2, -np.inf), u_max=np.full(2, np.inf))
    np.testing.assert_allclose(free(10, big), free.F[0] @ big + free.r[0])


def test_policy_arrays_are_read_only_copies() -> None:
    F = np.zeros((2, 1, 2))
    p = AffinePolicy(0, F, np.zeros((2, 1)))
    F[0, 0, 0] = 5.0
    assert p.F[0, 0, 0] == 0.0
    with pytest.raises(ValueError):
        p.F[0, 0, 0] = 1.0


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda: AffinePolicy(0, np.zeros((3, 2)), np.zeros((3, 2))), "F"),
        (lambda: AffinePolicy(0, np.zeros((3, 2, 4)), np.zeros((2, 2))), "r"),
        (lambda: AffinePolicy(-1, np.zeros((3, 2, 4)), np.zeros((3, 2))), "k0"),
        (lambda: AffinePolicy(0, np.zeros((0, 2, 4)), np.zeros((0, 2))), "horizon"),
        (lambda: AffinePolicy(0, np.zeros((1, 2, 4)), np.zeros((1, 2)), u_max=np.ones(3)), "u_max"),
        (lambda: OpenLoopPolicy(0, np.zeros(3)), "r"),
        (lambda: LQRPolicy(np.zeros((2, 4, 1))), "F"),
    ],
)
def test_bad_policy_inputs_name_the_input(make, name) -> None:
    with pytest.raises(DimensionError, match=name) as info:
        make()
    assert "\n" not in str(info.value)


def test_policy_cost_is_a_closed_loop_nominal_rollout() -> None:
    robot = load_robot("two_link_arm")
    cost = paper_arm_cost(XG)
    rng = np.random.default_rng(1)
    M = 30
    p = AffinePolicy(3, 1e-3 * rng.standard_normal((M, 2, 4)), 1e-2 * rng.standard_normal((M, 2)))
    x0 = np.array([0.1, 3.0, 0.0, 0.2])
    k, k_end = 5, 3 + M + 10  # starts inside the horizon, runs 10 steps past it
    x, J = x0.copy(), 0.0
    for j in range(k, k_end):
        u = p(j, x)
        J += cost.stage(j, x, u)
        x = robot.step(x, u)
    J += cost.terminal(k_end, x)
    assert policy_cost(p, robot, cost, k, x0, k_end) == pytest.approx(J, rel=1e-12)
    xs, us = rollout_policy(p, robot, k, x0, k_end)
    assert xs.shape == (k_end - k + 1, 4) and us.shape == (k_end - k, 2)
    np.testing.assert_allclose(xs[-1], x, atol=1e-12)
    # deterministic, and k_end == k is the terminal cost alone
    assert policy_cost(p, robot, cost, k, x0, k_end) == policy_cost(p, robot, cost, k, x0, k_end)
    assert policy_cost(p, robot, cost, k, x0, k) == cost.terminal(k, x0)
    with pytest.raises(DimensionError, match="k_end"):
        policy_cost(p, robot, cost, k, x0, k - 1)
    with pytest.raises(PolicyStepError):
        policy_cost(p, robot, cost, 2, x0, k_end)
    with pytest.raises(DimensionError, match="x"):
        policy_cost(p, robot, cost, k, np.zeros(3), k_end)


def test_policy_cost_uses_the_robots_box() -> None:
    robot = load_robot("two_link_arm", u_max=[0.01, 0.01])
    cost = paper_arm_cost(XG)
    p = OpenLoopPolicy(0, np.ones((20, 2)))  # no box of its own
    xs, us = rollout_policy(p, robot, 0, np.zeros(4), 20)
    np.testing.assert_array_equal(us, 0.01)
    tight = OpenLoopPolicy(0, np.ones((20, 2)), u_min=-np.full(2, 0.005), u_max=np.full(2, 0.005))
    _, us2 = rollout_policy(tight, robot, 0, np.zeros(4), 20)
    np.testing.assert_array_equal(us2, 0.005)
    assert np.isfinite(policy_cost(p, robot, cost, 0, np.zeros(4), 20))


def test_dare_gain_is_scipys_riccati_solution() -> None:
    rng = np.random.default_rng(2)
    A = np.eye(4) + 0.05 * rng.standard_normal((4, 4))
    B = rng.standard_normal((4, 2))
    Q, R = np.eye(4), 0.1 * np.eye(2)
    F, P = dare_gain(A, B, Q, R)
    P_ref = scipy.linalg.solve_discrete_are(A, B, Q, R)
    np.testing.assert_allclose(P, P_ref, rtol=1e-10)
    # a long finite-horizon recursion converges to the same gain
    Pk = Q.copy()
    for _ in range(2000):
        K = -np.linalg.solve(R + B.T @ Pk @ B, B.T @ Pk @ A)
        Pk = Q + A.T @ Pk @ A + A.T @ Pk @ B @ K
    np.testing.assert_allclose(F, K, atol=1e-8)
    assert np.all(np.abs(np.linalg.eigvals(A + B @ F)) < 1)
    with pytest.raises(ConfigError, match="R"):
        dare_gain(A, B, Q, -R)
    with pytest.raises(DimensionError, match="B"):
        dare_gain(A, B[:3], Q, R)


def test_lqr_controller_regulates_the_arm_to_the_goal() -> None:
    robot = load_robot("two_link_arm")
    cost = QuadraticCost(Q=[10, 10, 1, 1], R=[1e-2, 1e-2], Qf=[1e4, 1e4, 1e3, 1e3], x_ref=XG)
    ctrl = LQRController(robot, cost, k_end=500)
    p = ctrl.design(0, XG + 0.05)
    assert isinstance(p, LQRPolicy) and p.horizon == 1
    np.testing.assert_allclose(p.gain, ctrl.F)
    np.testing.assert_allclose(p(0, XG), ctrl.u_e, atol=1e-12)  # u = u_e at the equilibrium
    xs, _ = rollout_policy(p, robot, 0, XG + 0.05, 500)
    assert np.abs(xs[-1] - XG).max() < 1e-3
    assert ctrl.cost_of(p, 0, XG + 0.05) == policy_cost(p, robot, cost, 0, XG + 0.05, 500)
    with pytest.raises(SolverError, match="stabilise"):
        LQRController(robot, paper_arm_cost(XG), k_end=10)  # stage Q = 0: no stabilising gain
