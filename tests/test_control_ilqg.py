"""iLQG solver: LQ exactness, J_pi consistency, warm starts, limits, results, errors."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control import (
    AffinePolicy,
    Cost,
    ILQGController,
    ILQGResult,
    ILQGSettings,
    ILQGSolver,
    QuadraticCost,
    paper_arm_cost,
    policy_cost,
)
from evtele.errors import ConfigError, DimensionError, EvteleError
from evtele.robot import load_robot

X0 = np.array([0.0, np.pi, 0.0, 0.0])
XG = np.array([np.pi / 2, 0.0, 0.0, 0.0])


class LinearRobot:
    """``x+ = A x + B u``: the step/step_derivatives interface of RobotModel, nothing more."""

    def __init__(self, A: np.ndarray, B: np.ndarray, u_max: np.ndarray | None = None) -> None:
        self.A, self.B = A, B
        self.nx, self.nu = B.shape
        self.ts_s = 0.1
        self.u_max = np.full(self.nu, np.inf) if u_max is None else u_max

    @property
    def u_min(self) -> np.ndarray:
        return -self.u_max

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.A @ x + self.B @ u

    def step_derivatives(self, x, u):
        return self.A @ x + self.B @ u, self.A.copy(), self.B.copy()


def _lq_problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    nx, nu = 4, 2
    A = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))
    B = 0.1 * rng.standard_normal((nx, nu))
    Q = np.diag(rng.uniform(0.5, 2.0, nx))
    R = np.diag(rng.uniform(0.5, 2.0, nu))
    Qf = 10 * np.eye(nx)
    return LinearRobot(A, B), Q, R, Qf, rng.standard_normal(nx)


def _riccati_reference(A, B, Q, R, Qf, T):
    """Finite-horizon LQR by the textbook recursion (cost x'Qx + u'Ru, terminal x'Qf x)."""
    P = Qf.copy()
    gains = [None] * T
    for t in range(T - 1, -1, -1):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ A + A.T @ P @ B @ K
        P = 0.5 * (P + P.T)
        gains[t] = K
    return np.array(gains), P


def test_lq_problem_converges_in_one_iteration_to_finite_horizon_lqr() -> None:
    robot, Q, R, Qf, x0 = _lq_problem()
    T = 50
    cost = QuadraticCost(Q=Q, R=R, Qf=Qf, x_ref=np.zeros(4))
    res = ILQGSolver(robot, cost).solve(x0, T)
    assert res.iterations == 1
    assert res.converged and res.reason == "gradient"
    K_ref, P0 = _riccati_reference(robot.A, robot.B, Q, R, Qf, T)
    np.testing.assert_allclose(res.policy.F, K_ref, atol=1e-8, rtol=0)
    # affine term is zero for a regulator to the origin, and the cost is x0' P0 x0
    np.testing.assert_allclose(res.policy.r, 0.0, atol=1e-8)
    assert res.cost == pytest.approx(float(x0 @ P0 @ x0), rel=1e-9)


def test_policy_cost_at_start_equals_solver_cost() -> None:
    robot = load_robot("two_link_arm")
    cost = paper_arm_cost(XG)
    T = 400
    res = ILQGSolver(robot, cost).solve(X0, T, k0=7)
    J = policy_cost(res.policy, robot, cost, 7, X0, 7 + T)
    assert J == pytest.approx(res.cost, rel=1e-9, abs=0)
    assert res.policy.k0 == 7 and res.policy.horizon == T
    # the policy reproduces the nominal trajectory
    x = X0.copy()
    for t in range(T):
        u = res.policy(7 + t, x)
        np.testing.assert_allclose(u, res.us[t], atol=1e-10)
        x = robot.step(x, u)
    np.testing.assert_allclose(x, res.xs[-1], atol=1e-9)


def test_warm_started_replan_one_second_in_is_faster_and_reaches_same_cost() -> None:
    """The operator replans after 1 s (100 steps) from its predicted state, over the rest."""
    robot = load_robot("two_link_arm")
    cost = paper_arm_cost(XG)
    K = 2000
    settings = ILQGSettings(tol_cost_rel=1e-11)
    first = ILQGSolver(robot, cost, settings).solve(X0, K)
    rng = np.random.default_rng(5)
    x = X0.copy()
    for k in range(100):  # the robot runs the policy under process noise
        x = robot.step(x, first.policy(k, x)) + rng.normal(0.0, 2e-4, 4)
    warm = ILQGSolver(robot, cost, settings).solve(x, K - 100, k0=100, warm_start=first.policy)
    cold = ILQGSolver(robot, cost, settings).solve(x, K - 100, k0=100)
    assert warm.converged and cold.converged
    assert warm.iterations < cold.iterations
    assert warm.cost == pytest.approx(cold.cost, rel=1e-6)
    # the new solution is no worse than keeping the old policy (trigger (17) compares these)
    assert warm.cost <= policy_cost(first.policy, robot, cost, 100, x, K) * (1 + 1e-12)


def test_controller_warm_starts_over_the_remaining_horizon() -> None:
    robot = load_robot("two_link_arm")
    cost = paper_arm_cost(XG)
    ctrl = ILQGController(robot, cost, k_end=600)
    p0 = ctrl.design(0, X0)
    it0 = ctrl.last_result.iterations
    x = X0.copy()
    for k in range(100):
        x = robot.step(x, p0(k, x))
    p1 = ctrl.design(100, x)
    assert isinstance(p1, AffinePolicy) and p1.k0 == 100 and p1.horizon == 500
    assert ctrl.last_result.iterations < it0
    # cost_of: the designed policy at its own start is the solver's cost; the old
    # policy evaluated at the same (k, x) is J_pi by rollout, and is no better
    assert ctrl.cost_of(p1, 100, x) == ctrl.last_result.cost
    assert ctrl.cost_of(p1, 100, x) == pytest.approx(
        policy_cost(p1, robot, cost, 100, x, 600), rel=1e-9
    )
    assert ctrl.cost_of(p0, 100, x) >= ctrl.last_result.cost * (1 - 1e-9)
    with pytest.raises(DimensionError, match="k_end"):
        ctrl.design(600, x)


def test_torque_limits_are_kept_and_policy_clips() -> None:
    robot = load_robot("two_link_arm", u_max=[0.01, 0.004])
    cost = paper_arm_cost(XG)
    res = ILQGSolver(robot, cost).solve(X0, 300)
    assert res.qp_solves > 0
    assert np.all(np.abs(res.us) <= robot.u_max + 1e-9)
    assert np.any(np.abs(np.abs(res.us) - robot.u_max) < 1e-12)  # active, exactly on the bound
    np.testing.assert_array_equal(res.policy.u_max, robot.u_max)
    u = res.policy(0, X0 + 5.0)  # far off the nominal: feedback would exceed the box
    assert np.all(np.abs(u) <= robot.u_max)
    J = policy_cost(res.policy, robot, cost, 0, X0, 300)
    assert J == pytest.approx(res.cost, rel=1e-9)


def test_result_is_typed_and_complete() -> None:
    robot = load_robot("two_link_arm")
    res = ILQGSolver(robot, paper_arm_cost(XG), ILQGSettings(max_iterations=3)).solve(X0, 200)
    assert isinstance(res, ILQGResult)
    assert res.xs.shape == (201, 4) and res.us.shape == (200, 2)
    assert res.cost_history.shape == (res.iterations + 1,)
    assert res.cost == res.cost_history[-1]
    assert np.all(np.diff(res.cost_history) <= 0)
    assert res.iterations == 3 and not res.converged and res.reason == "max_iterations"
    t = res.timings
    for v in (t.derivatives_s, t.backward_s, t.forward_s, t.qp_s):
        assert 0.0 <= v <= t.total_s
    assert not res.xs.flags.writeable and not res.policy.F.flags.writeable


class _SoftCost(Cost):
    """User cost: log-cosh on the input (not quadratic) and a quadratic terminal cost."""

    def __init__(self, xg: np.ndarray) -> None:
        self.nx, self.nu, self.xg = 4, 2, xg

    def stage(self, k, x, u):
        return float(1e-3 * np.sum(np.logaddexp(10 * u, -10 * u) - np.log(2.0)))  # log cosh

    def terminal(self, k, x):
        d = x - self.xg
        return float(1e3 * d @ d)

    def stage_derivatives(self, k, x, u):
        th = np.tanh(10 * u)
        return (
            np.zeros(4),
            1e-2 * th,
            np.zeros((4, 4)),
            np.diag(0.1 * (1 - th**2)),
            np.zeros((2, 4)),
        )

    def terminal_derivatives(self, k, x):
        return 2e3 * (x - self.xg), 2e3 * np.eye(4)


def test_user_supplied_cost_is_minimised() -> None:
    robot = load_robot("two_link_arm")
    cost = _SoftCost(XG)
    res = ILQGSolver(robot, cost, ILQGSettings(max_iterations=50)).solve(X0, 300)
    assert res.converged, res.reason
    assert res.cost < 1e-2 * res.cost_history[0]
    assert policy_cost(res.policy, robot, cost, 0, X0, 300) == pytest.approx(res.cost, rel=1e-9)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_a_trial_whose_cost_overflows_is_rejected_without_a_warning(monkeypatch) -> None:
    """Double pendulum under gravity, terminal cost only, cold start from zero torque:
    some line-search trials run far enough out that their terminal cost overflows to
    inf; they are rejected steps, not numpy warnings, and the solve goes on."""
    from evtele.sim.task import default_task

    infinite = []
    total = QuadraticCost.total

    def spy(self, k0, xs, us):
        J = total(self, k0, xs, us)
        if not np.isfinite(J):
            infinite.append(J)
        return J

    monkeypatch.setattr(QuadraticCost, "total", spy)
    task = default_task("double_pendulum")
    robot = task.load_robot()
    x0, xg = np.array(task.x0), np.array(task.x_goal)
    cost = QuadraticCost(Q=np.zeros(4), R=np.full(2, 1e-4), Qf=[1e4, 1e4, 1e3, 1e3], x_ref=xg)
    res = ILQGSolver(robot, cost, ILQGSettings(max_iterations=20)).solve(x0, 100)
    assert infinite, "no trial cost overflowed: the case no longer tests the rejected trial"
    assert np.isfinite(res.cost) and res.cost < res.cost_history[0]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"max_iterations": -1}, "max_iterations"),
        ({"tol_grad": -1.0}, "tol_grad"),
        ({"reg_increase": 1.0}, "reg_increase"),
        ({"reg_state": float("nan")}, "reg_state"),
        ({"alphas": ()}, "alphas"),
        ({"alphas": (1.0, 2.0)}, "alphas"),
    ],
)
def test_bad_settings_are_refused(kwargs, match) -> None:
    with pytest.raises(ConfigError, match=match):
        ILQGSettings(**kwargs)


def test_bad_inputs_name_the_input() -> None:
    robot = load_robot("two_link_arm")
    s = ILQGSolver(robot, paper_arm_cost(XG))
    cases = [
        (lambda: s.solve(np.zeros(3), 10), "x0"),
        (lambda: s.solve(X0, 0), "horizon"),
        (lambda: s.solve(X0, -5), "horizon"),
        (lambda: s.solve(X0, 10, k0=-1), "k0"),
        (lambda: s.solve(X0, 10, us_init=np.zeros((9, 2))), "us_init"),
        (lambda: ILQGSolver(robot, QuadraticCost(0.0, np.ones(3), 1.0, np.zeros(6))), "cost"),
        (lambda: ILQGController(robot, paper_arm_cost(XG), k_end=0), "k_end"),
    ]
    for fn, name in cases:
        with pytest.raises(EvteleError, match=name) as info:
            fn()
        assert "\n" not in str(info.value)
    res = s.solve(X0, 20, k0=50)
    with pytest.raises(DimensionError, match="warm_start"):
        s.solve(X0, 20, k0=10, warm_start=res.policy)
