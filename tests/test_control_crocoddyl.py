"""iLQG against Crocoddyl on the same problems, discretisation and costs (issue 3, item 5).

Crocoddyl's conventions differ from ours (which are the paper's): its running
costs are multiplied by ``dt`` and its quadratic activations carry a 1/2. So a
running weight ``w`` of ours becomes ``2 w / dt`` there and a terminal weight
``2 w``; :func:`evtele.control.benchmarks.crocoddyl_problem` builds the
problems (``tools/bench_control.py`` times the same ones). Only pieces
checked to run under the pinned versions are used (ResidualModelState/Control,
ActivationModelWeightedQuad, CostModelSum, ActuationModelFull,
FreeFwdDynamics, IntegratedActionModelEuler); a subprocess builds them once
first, so a crash there skips instead of killing the test run.

Gravity: under crocoddyl 3.2.1 with pin 4.1.0, FreeFwdDynamics computes the
accelerations *without gravity* (``test_crocoddyl_dynamics_vs_ours`` pins this
down). The arm moves in a horizontal plane, where gravity does no work, so it
is unaffected; the UR5 comparison uses the UR5 with gravity set to zero on
both sides.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

from evtele.control import ILQGSettings, ILQGSolver, QuadraticCost, paper_arm_cost
from evtele.control.benchmarks import crocoddyl_problem
from evtele.robot import load_robot

# Crocoddyl is the reference of this module: without it (or when its pieces crash
# under the pinned pin) the module skips and says why, except in CI (CI=true), where
# the test extras install it and a missing reference is a failure, not a skip.
IN_CI = os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def _skip_or_fail(why: str) -> None:
    if IN_CI:
        pytest.fail(f"CI=true: {why}", pytrace=False)
    pytest.skip(why, allow_module_level=True)


try:
    import crocoddyl
except ImportError as _err:  # pragma: no cover - the test extras install it
    _skip_or_fail(f"crocoddyl does not import ({_err}); pip install -e '.[test]'")

_SMOKE = r"""
import numpy as np, crocoddyl, example_robot_data as erd
m = erd.load("ur5").model
st = crocoddyl.StateMultibody(m); act = crocoddyl.ActuationModelFull(st)
cs = crocoddyl.CostModelSum(st, 6)
cs.addCost("u", crocoddyl.CostModelResidual(st, crocoddyl.ActivationModelWeightedQuad(np.ones(6)),
           crocoddyl.ResidualModelControl(st, 6)), 1.0)
cs.addCost("x", crocoddyl.CostModelResidual(st, crocoddyl.ActivationModelWeightedQuad(np.ones(12)),
           crocoddyl.ResidualModelState(st, np.zeros(12), 6)), 1.0)
dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(st, act, cs)
iam = crocoddyl.IntegratedActionModelEuler(dam, 0.01)
iam.u_lb = -np.ones(6); iam.u_ub = np.ones(6)
d = iam.createData(); z12, z6 = np.zeros(12), np.zeros(6)
iam.calc(d, z12, z6); iam.calcDiff(d, z12, z6)
p = crocoddyl.ShootingProblem(np.zeros(12), [iam] * 3, iam)
for S in (crocoddyl.SolverFDDP, crocoddyl.SolverBoxFDDP):
    S(p).solve([np.zeros(12)] * 4, [np.zeros(6)] * 3, 2, True)
print("ok")
"""


@pytest.fixture(scope="module", autouse=True)
def _crocoddyl_pieces_run() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", _SMOKE], capture_output=True, text=True, timeout=120
    )
    if proc.returncode != 0 or "ok" not in proc.stdout:
        _skip_or_fail(
            f"crocoddyl pieces do not run here (rc={proc.returncode}): {proc.stderr[-300:]}"
        )


def _crocoddyl_solve(problem, solver_cls, us0, max_iter=300):
    s = solver_cls(problem)
    s.th_stop = 1e-16
    xs0 = problem.rollout(list(us0))
    s.solve(xs0, list(us0), max_iter, True)
    return s, np.array(s.xs), np.array(s.us)


_TIGHT = ILQGSettings(max_iterations=200, tol_cost_rel=1e-13, tol_grad=1e-10)


def test_crocoddyl_dynamics_vs_ours() -> None:
    """Same dynamics without gravity; with gravity, Crocoddyl here drops exactly g(q)."""
    robot = load_robot("ur5")
    state = crocoddyl.StateMultibody(robot.model)
    dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(
        state, crocoddyl.ActuationModelFull(state), crocoddyl.CostModelSum(state, 6)
    )
    d = dam.createData()
    rng = np.random.default_rng(3)
    q, v, u = rng.standard_normal(6), rng.standard_normal(6), 10 * rng.standard_normal(6)
    dam.calc(d, np.concatenate([q, v]), u)
    a_croc = np.array(d.xout)
    a_ours = robot.acceleration(q, v, u)
    pdata = robot.model.createData()
    # ours is right: inverse dynamics of our acceleration gives back the torque
    np.testing.assert_allclose(pin.rnea(robot.model, pdata, q, v, a_ours), u, atol=1e-9)
    residual = pin.rnea(robot.model, pdata, q, v, a_croc) - u
    gravity = robot.gravity_torque(q)
    # The known discrepancy of the pinned pair (constraints.txt): Crocoddyl's
    # accelerations lack exactly g(q). A release that fixes it fails here, and the
    # module docstring and the UR5 comparison (gravity zeroed) must be revisited.
    assert np.linalg.norm(gravity) > 1.0
    np.testing.assert_allclose(residual, gravity, atol=1e-8)
    robot.model.gravity = pin.Motion.Zero()
    dam2 = crocoddyl.DifferentialActionModelFreeFwdDynamics(
        crocoddyl.StateMultibody(robot.model),
        crocoddyl.ActuationModelFull(crocoddyl.StateMultibody(robot.model)),
        crocoddyl.CostModelSum(crocoddyl.StateMultibody(robot.model), 6),
    )
    d2 = dam2.createData()
    dam2.calc(d2, np.concatenate([q, v]), u)
    np.testing.assert_allclose(np.array(d2.xout), robot.acceleration(q, v, u), atol=1e-9)


def test_paper_arm_reach_T2000_matches_fddp() -> None:
    """Case (a): the paper's task, T = 2000, ts = 0.01, no limits, vs SolverFDDP."""
    robot = load_robot("two_link_arm")
    T = 2000
    x0 = np.array([0.0, np.pi, 0.0, 0.0])
    xg = np.array([np.pi / 2, 0.0, 0.0, 0.0])
    cost = paper_arm_cost(xg)
    ours = ILQGSolver(robot, cost, _TIGHT).solve(x0, T)
    assert ours.converged, ours.reason
    W = np.array([1e4, 1e4, 1e3, 1e3])
    prob = crocoddyl_problem(robot, x0, T, np.zeros(4), np.full(2, 1e-4), W, xg, False)
    s, xs_c, us_c = _crocoddyl_solve(prob, crocoddyl.SolverFDDP, np.zeros((T, 2)))
    # the problems are the same: our cost of Crocoddyl's trajectory is Crocoddyl's cost
    assert cost.total(0, xs_c, us_c) == pytest.approx(s.cost, rel=1e-12)
    assert abs(ours.cost - s.cost) / s.cost < 1e-6
    u_scale = np.abs(us_c).max()
    np.testing.assert_allclose(ours.us, us_c, atol=1e-4 * u_scale)
    np.testing.assert_allclose(ours.xs, xs_c, atol=1e-5)  # states of order pi; the optimum is flat
    assert np.all(np.isfinite(robot.u_max)) is np.False_  # no limits on the arm


def _ur5_case():
    robot = load_robot("ur5")
    robot.model.gravity = pin.Motion.Zero()  # see the module docstring
    T = 100
    x0 = np.zeros(12)
    xg = np.concatenate([np.full(6, 1.5) * np.array([1, -1, 1, 1, 1, 1]), np.zeros(6)])
    Q = np.concatenate([np.ones(6), np.full(6, 0.01)])
    R = np.full(6, 1e-4)
    Qf = np.concatenate([np.full(6, 1e3), np.full(6, 1e2)])
    return robot, T, x0, xg, Q, R, Qf


def test_ur5_reach_with_torque_limits_matches_boxfddp() -> None:
    """Case (b): UR5, limits 150/28 Nm from its URDF, T = 100, vs SolverBoxFDDP and BoxDDP."""
    robot, T, x0, xg, Q, R, Qf = _ur5_case()
    np.testing.assert_allclose(robot.u_max, [150, 150, 150, 28, 28, 28])
    cost = QuadraticCost(Q=Q, R=R, Qf=Qf, x_ref=xg)
    ours = ILQGSolver(robot, cost, _TIGHT).solve(x0, T)
    assert ours.converged, ours.reason
    assert ours.qp_solves > 0
    prob = crocoddyl_problem(robot, x0, T, Q, R, Qf, xg, True)
    for solver_cls in (crocoddyl.SolverBoxFDDP, crocoddyl.SolverBoxDDP):
        s, xs_c, us_c = _crocoddyl_solve(prob, solver_cls, np.zeros((T, 6)))
        assert cost.total(0, xs_c, us_c) == pytest.approx(s.cost, rel=1e-12)
        assert abs(ours.cost - s.cost) / s.cost < 1e-6, solver_cls.__name__
        np.testing.assert_allclose(ours.us, us_c, atol=1e-3)
        np.testing.assert_allclose(ours.xs, xs_c, atol=1e-4)
        assert np.all(np.abs(us_c) <= robot.u_max + 1e-9)
    # the limits are active (the goal was chosen for this) and kept to 1e-9
    at_limit = np.abs(np.abs(ours.us) - robot.u_max) < 1e-9
    assert at_limit[:, 3].any() and at_limit[:, 4].any()  # the two wrist joints, 28 Nm
    assert np.all(ours.us <= robot.u_max + 1e-9) and np.all(ours.us >= robot.u_min - 1e-9)
