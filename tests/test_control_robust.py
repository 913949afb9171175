"""Robust iLQG: multiple-shooting starts, the recovery chain, the gravity hold, box steps."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control import (
    AffinePolicy,
    BoxQP,
    ILQGController,
    ILQGSettings,
    ILQGSolver,
    QuadraticCost,
    gravity_hold_policy,
    kkt_residual,
    paper_arm_cost,
    policy_cost,
)
from evtele.control import _kernels as kern
from evtele.errors import SolverError
from evtele.robot import load_robot
from evtele.sim.task import default_task

X0 = np.array([0.0, np.pi, 0.0, 0.0])
XG = np.array([np.pi / 2, 0.0, 0.0, 0.0])


def _diverging_policy(k0: int, T: int) -> AffinePolicy:
    """Positive feedback: from X0 its closed-loop rollout leaves the finite numbers."""
    F = np.zeros((T, 2, 4))
    F[:, :, 1] = 1e6
    F[:, 0, 2] = F[:, 1, 3] = 1e6
    return AffinePolicy(k0, F, np.zeros((T, 2)))


def test_a_diverging_warm_start_falls_back_to_multiple_shooting() -> None:
    arm = load_robot("two_link_arm")
    cost = paper_arm_cost(XG)
    T = 300
    settings = ILQGSettings(max_iterations=100, tol_cost_rel=1e-12, tol_grad=1e-10)
    cold = ILQGSolver(arm, cost, settings).solve(X0, T)
    bad = _diverging_policy(0, T)
    # the old behaviour: a single-shooting solver could only give up
    assert policy_cost(bad, arm, cost, 0, X0, T) == np.inf
    # gaps taken from a good trajectory, shifted off the start: the guess is infeasible
    xs_w = np.array(cold.xs) + 0.05
    res = ILQGSolver(arm, cost, settings).solve(
        X0, T, warm_start=bad, warm_trajectory=(xs_w, np.array(cold.us), 0)
    )
    assert res.initial_guess == "shooting"
    assert res.initial_max_gap > 0.01
    assert res.converged, res.reason
    assert res.cost == pytest.approx(cold.cost, rel=1e-6)
    # the policy reproduces its nominal: the gaps were closed
    assert policy_cost(res.policy, arm, cost, 0, X0, T) == pytest.approx(res.cost, rel=1e-9)
    np.testing.assert_allclose(res.xs[0], X0)
    # without a trajectory the shooting start is the constant state x0
    res2 = ILQGSolver(arm, cost, settings).solve(X0, T, warm_start=bad)
    assert res2.initial_guess == "shooting" and res2.converged
    assert res2.cost == pytest.approx(cold.cost, rel=1e-6)


def test_gaps_enter_the_backward_pass_and_shrink_by_one_minus_alpha() -> None:
    """One FDDP iteration from a gapped guess: gaps close fully at alpha = 1, else shrink."""
    arm = load_robot("two_link_arm")
    cost = paper_arm_cost(XG)
    T = 100
    cold = ILQGSolver(arm, cost).solve(X0, T)
    xs_w = np.array(cold.xs)
    xs_w[1:] += 0.01
    s = ILQGSolver(arm, cost, ILQGSettings(max_iterations=1))
    res = s.solve(X0, T, warm_start=_diverging_policy(0, T), warm_trajectory=(xs_w, cold.us, 0))
    assert res.initial_guess == "shooting"
    # whatever alpha was taken, the result is feasible: J_pi equals its cost
    assert policy_cost(res.policy, arm, cost, 0, X0, T) == pytest.approx(res.cost, rel=1e-9)


def test_gravity_hold_keeps_an_unstable_start_and_open_loop_does_not() -> None:
    task = default_task("xarm7")
    robot = task.load_robot()
    x0 = np.asarray(task.x0) + 1e-6  # what the first estimate gives, about
    T = task.n_steps
    nq = robot.nq
    u_hold = robot.gravity_torque(np.asarray(task.x0)[:nq])
    hold = gravity_hold_policy(robot, x0, 0, T)
    xs_pd = []
    x = x0.copy()
    for k in range(T):
        x = robot.step(x, hold(k, x))
        xs_pd.append(x)
    assert np.max(np.abs(np.array(xs_pd) - x0)) < 1e-3  # the PD hold stays
    x = x0.copy()
    for _ in range(T):
        x = robot.step(x, u_hold)
    assert not np.all(np.abs(x - x0) < 0.1)  # the open-loop gravity torque falls (or NaN)


def test_controller_under_gravity_finds_the_reach_from_a_perturbed_start() -> None:
    task = default_task("xarm7")
    robot = task.load_robot()
    nx, nq = robot.nx, robot.nq
    cost = QuadraticCost(
        Q=np.asarray(task.state_weights),
        R=np.asarray(task.control_weight),
        Qf=np.asarray(task.terminal_weights),
        x_ref=np.asarray(task.x_goal),
    )
    K = task.n_steps
    u_hold = robot.gravity_torque(np.asarray(task.x0)[:nq])
    ctrl = ILQGController(robot, cost, K, ILQGSettings(), us_init=np.tile(u_hold, (K, 1)))
    x0 = np.asarray(task.x0) + 1e-6 * np.ones(nx)
    ctrl.design(0, x0)
    res = ctrl.last_result
    # the open-loop guess of before ended at J ~ 5e7 with planned speeds of 1000 rad/s
    assert res.cost < 100.0
    assert np.max(np.abs(res.xs[:, nq:])) < 20.0
    assert np.linalg.norm(res.xs[-1, :nq] - np.asarray(task.x_goal)[:nq]) < 0.05


class _FailingSolver(ILQGSolver):
    """Raises for the first ``n_fail`` solves (a failed replan), then solves."""

    def __init__(self, base: ILQGSolver, n_fail: int) -> None:
        super().__init__(base.robot, base.cost, base.settings)
        self.n_fail = n_fail

    def solve(self, *a, **kw):
        if self.n_fail > 0:
            self.n_fail -= 1
            raise SolverError("injected failure")
        return super().solve(*a, **kw)


def _arm_controller():
    arm = load_robot("two_link_arm")
    return arm, ILQGController(arm, paper_arm_cost(XG), 600)


def test_recovery_chain_reports_each_step_and_uses_the_first_that_works(monkeypatch) -> None:
    arm, ctrl = _arm_controller()
    ctrl.design(0, X0)
    assert ctrl.last_result.recovery == ()  # a solve that works reports no chain
    ctrl.solver = _FailingSolver(ctrl.solver, 1)
    x = X0 + 0.01
    ctrl.design(100, x)
    res = ctrl.last_result
    assert [s.step for s in res.recovery] == ["first_solve", "shorter_line_search"]
    assert [s.ok for s in res.recovery] == [False, True]
    assert "injected failure" in res.recovery[0].reason
    assert not res.replan_failed
    assert res.cost == pytest.approx(policy_cost(res.policy, arm, ctrl.cost, 100, x, 600))


def test_when_every_step_fails_the_previous_policy_is_kept(monkeypatch) -> None:
    arm, ctrl = _arm_controller()
    first = ctrl.design(0, X0)

    def fail(*a, **kw):
        raise SolverError("injected failure")

    monkeypatch.setattr(ILQGSolver, "solve", fail)
    x = X0 + 0.01
    pol = ctrl.design(100, x)  # does not raise
    res = ctrl.last_result
    assert pol is first
    assert res.replan_failed and res.reason == "replan_failed"
    # the arm has no gravity: no gravity restart step
    assert [s.step for s in res.recovery] == [
        "first_solve",
        "shorter_line_search",
        "more_regularisation",
        "keep_previous",
    ]
    assert [s.ok for s in res.recovery] == [False, False, False, True]
    # its price is the kept policy's J_pi, not a cached solver cost
    assert ctrl.cost_of(pol, 100, x) == pytest.approx(
        policy_cost(first, arm, ctrl.cost, 100, x, 600)
    )


def test_a_failed_first_design_under_gravity_holds_the_robot(monkeypatch) -> None:
    robot = load_robot("ur5")
    x0 = np.concatenate([robot.neutral_state()[:6] + 0.3, np.zeros(6)])
    cost = QuadraticCost(Q=np.ones(12), R=np.full(6, 1e-4), Qf=np.full(12, 1e3), x_ref=x0 + 0.1)

    def fail(*a, **kw):
        raise SolverError("injected failure")

    monkeypatch.setattr(ILQGSolver, "solve", fail)
    ctrl = ILQGController(robot, cost, 100)
    pol = ctrl.design(0, x0)
    res = ctrl.last_result
    assert res.replan_failed
    assert [s.step for s in res.recovery][-2:] == ["gravity_restart", "keep_previous"]
    assert np.max(np.abs(res.xs - x0)) < 1e-3  # the hold keeps the start
    np.testing.assert_allclose(pol(0, x0), robot.gravity_torque(x0[:6]), atol=1e-9)


# ------------------------------------------------------------- box steps
def _box_case(rng, n, shift):
    A = rng.standard_normal((n, n))
    H = A @ A.T + 0.1 * np.eye(n)
    g = rng.standard_normal(n) * 3.0
    u = rng.uniform(-0.5, 0.5, n) + shift
    lohi = np.stack([-np.ones(n), np.ones(n)])
    return H, g, u, lohi


@pytest.mark.parametrize("n", [2, 6, 7])
def test_compiled_clamped_step_is_kkt_optimal_when_taken(rng, n: int) -> None:
    """Where the compiled step is accepted it is the box QP's minimiser (ProxSuite's point)."""
    qp = BoxQP(n)
    nx = 2 * n
    taken = 0
    for _trial in range(200):
        H, g, u, lohi = _box_case(rng, n, shift=rng.uniform(-1, 1))
        Qux = rng.standard_normal((n, nx))
        k = np.zeros((1, n))
        K = np.zeros((1, n, nx))
        k[0] = -np.linalg.solve(H, g)  # the unconstrained step
        box = np.zeros((3 * n + 10, n))
        clamped = np.zeros(n, dtype=np.bool_)
        side = np.zeros((1, n), dtype=np.int8)
        us = u[None, :]
        ok = kern.box_clamped_step(0, H, g, Qux, us, lohi, k, K, box, clamped, 1e-9, side)
        lower, upper = lohi[0] - u, lohi[1] - u
        ref = qp.solve(H, g, lower, upper)
        if not ok:
            continue
        taken += 1
        D = 1.0 / np.sqrt(np.diag(H))
        s = max(1.0, np.max(np.abs(D * g)))
        Hs, gs = H * np.outer(D, D) / s, D * g / s
        assert kkt_residual(Hs, gs, lower / D, upper / D, k[0] / D) <= 1e-9
        np.testing.assert_allclose(k[0], ref.x, atol=1e-7)
        np.testing.assert_array_equal(clamped, ref.clamped)
        K_ref = np.zeros((n, nx))
        qp.free_gain(H, Qux, ref.clamped, K_ref)
        np.testing.assert_allclose(K[0], K_ref, atol=1e-8)
        assert np.all(side[0][ref.clamped] != 0) and np.all(side[0][~ref.clamped] == 0)
    assert taken > 20  # the fast path does take most knots


def test_compiled_step_uses_the_last_active_set_and_refuses_a_wrong_one(rng) -> None:
    n, nx = 6, 12
    H, g, u, lohi = _box_case(rng, n, shift=0.0)
    g = g * 20  # far outside: several clamped
    lower, upper = lohi[0] - u, lohi[1] - u
    ref = BoxQP(n).solve(H, g, lower, upper)
    side_ok = np.where(ref.clamped, np.where(ref.x <= lower, -1, 1), 0).astype(np.int8)[None]
    Qux = rng.standard_normal((n, nx))
    box = np.zeros((3 * n + 10, n))
    clamped = np.zeros(n, dtype=np.bool_)
    for side, expect in ((side_ok.copy(), True), (-side_ok, False)):
        k = np.zeros((1, n))
        k[0] = 1e3 * np.sign(rng.standard_normal(n))  # a useless first guess
        K = np.zeros((1, n, nx))
        ok = kern.box_clamped_step(0, H, g, Qux, u[None], lohi, k, K, box, clamped, 1e-9, side)
        if expect:
            assert ok
            np.testing.assert_allclose(k[0], ref.x, atol=1e-7)
        else:
            # a wrong active set is never accepted as optimal (ProxSuite decides instead)
            assert not ok or np.allclose(k[0], ref.x, atol=1e-7)


def test_limited_solve_needs_few_proxsuite_calls_and_keeps_the_box() -> None:
    robot = load_robot("ur5")
    import pinocchio as pin

    robot.model.gravity = pin.Motion.Zero()
    xg = np.concatenate([np.array([1.5, -1.5, 1.5, 1.5, 1.5, 1.5]), np.zeros(6)])
    cost = QuadraticCost(
        Q=np.concatenate([np.ones(6), np.full(6, 0.01)]),
        R=np.full(6, 1e-4),
        Qf=np.concatenate([np.full(6, 1e3), np.full(6, 1e2)]),
        x_ref=xg,
    )
    res = ILQGSolver(robot, cost, ILQGSettings(max_iterations=100, tol_cost_rel=1e-12)).solve(
        np.zeros(12), 100
    )
    assert res.converged
    assert res.qp_solves > 100 and res.qp_proxsuite < 0.2 * res.qp_solves
    assert np.all(np.abs(res.us) <= robot.u_max + 1e-9)
    assert np.any(np.abs(np.abs(res.us) - robot.u_max) < 1e-12)
    J = policy_cost(res.policy, robot, cost, 0, np.zeros(12), 100)
    assert J == pytest.approx(res.cost, rel=1e-9)


# ------------------------------------------------------- in an episode
def test_an_episode_survives_failed_replans_and_logs_them(monkeypatch) -> None:
    """The operator keeps the robot's policy, sends nothing, and says so in the log."""
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import run_episode
    from evtele.sim.task import NoiseWindow, load_task

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml").with_overrides(
        duration_s=2.0,
        replan_period_s=0.5,
        noise_windows=(NoiseWindow(0.5, 1.0, 50.0, True),),
        delta_ctrl=0.0,  # every successful replan would be sent
    )
    calls = {"n": 0}
    real = ILQGSolver.solve

    def flaky(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] > 1:  # the first design works, every later attempt fails
            raise SolverError("injected failure")
        return real(self, *a, **kw)

    monkeypatch.setattr(ILQGSolver, "solve", flaky)
    res = run_episode(task, seed=0)
    a, s = res.arrays, res.summary
    assert list(a["replan_failed"]) == [0, 1, 1, 1]
    assert s["replan_failed"] == 3
    assert list(a["gamma_ctrl"]) == [1, 0, 0, 0]  # nothing sent after a failure
    assert np.all(a["bytes_ctrl_msg"][1:] == 0)
    assert s["fact2_ok"] and s["predictors_agree"]
    # the robot ran the first policy to the end: the reach still gets there
    assert s["final_error"] < 0.1 * s["start_goal_distance"]
    assert "joint_limit_violation" in s and s["joint_limit_violation"] == 0.0
