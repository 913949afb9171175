"""Joint position limits: the planner's penalty and the violation reported in summary.json."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control import ILQGSettings, ILQGSolver, QuadraticCost, StageDerivatives
from evtele.control import _kernels as kern
from evtele.control.limits import (
    JointLimitPenalty,
    joint_limit_violation,
    position_limits,
    with_joint_limits,
)
from evtele.robot import load_robot

X0 = np.array([0.0, 0.0, 0.0, 0.0])


def _penalised(weight=1e4):
    base = QuadraticCost(Q=np.ones(4), R=np.full(2, 1e-4), Qf=np.full(4, 1e3), x_ref=np.zeros(4))
    return base, JointLimitPenalty(
        base, np.array([-1.0, -np.inf]), np.array([1.0, np.inf]), weight=weight
    )


def test_penalty_is_zero_inside_and_its_derivatives_match_finite_differences(rng) -> None:
    base, pen = _penalised()
    u = rng.standard_normal(2)
    inside = np.array([0.9, 5.0, 0.3, -0.2])  # joint 2 unlimited
    assert pen.stage(3, inside, u) == base.stage(3, inside, u)
    assert pen.terminal(3, inside) == base.terminal(3, inside)
    # the margin: 2 % of the range, at most 0.05 rad, inside the limit
    assert pen.q_hi[0] == pytest.approx(1.0 - 0.04) and np.isinf(pen.q_hi[1])
    for x in (np.array([1.3, 0.0, 0.1, 0.0]), np.array([-1.2, 7.0, 0.0, 0.3])):
        lx, _, lxx, _, _ = pen.stage_derivatives(0, x, u)
        h = 1e-6
        for i in range(4):
            e = np.zeros(4)
            e[i] = h
            fd = (pen.stage(0, x + e, u) - pen.stage(0, x - e, u)) / (2 * h)
            assert lx[i] == pytest.approx(fd, rel=1e-6, abs=1e-6)
            fd2 = (
                pen.stage_derivatives(0, x + e, u)[0] - pen.stage_derivatives(0, x - e, u)[0]
            ) / (2 * h)
            np.testing.assert_allclose(lxx[:, i], fd2, rtol=1e-5, atol=1e-4)
    # batched = per step
    xs = rng.uniform(-1.5, 1.5, (6, 4))
    us = rng.standard_normal((5, 2))
    d = StageDerivatives.zeros(5, 4, 2)
    pen.derivatives_batch(0, xs, us, d)
    for t in range(5):
        lx, lu, lxx, _, _ = pen.stage_derivatives(t, xs[t], us[t])
        np.testing.assert_allclose(d.lx[t], lx)
        np.testing.assert_allclose(d.lxx[t], lxx)
    vx, vxx = pen.terminal_derivatives(5, xs[5])
    np.testing.assert_allclose(d.vx, vx)
    np.testing.assert_allclose(d.vxx, vxx)
    J = sum(pen.stage(t, xs[t], us[t]) for t in range(5)) + pen.terminal(5, xs[5])
    assert pen.total(0, xs, us) == pytest.approx(J, rel=1e-12)


def test_the_planned_reach_stays_inside_a_limit_it_would_cross() -> None:
    robot = load_robot("two_link_arm")
    robot.model.upperPositionLimit[:] = [0.8, 10.0]  # a copy of the shipped model: local
    xg = np.array([1.2, 0.5, 0.0, 0.0])  # beyond joint 1's limit
    base = QuadraticCost(
        Q=np.zeros(4), R=np.full(2, 1e-4), Qf=np.array([1e4, 1e4, 1e3, 1e3]), x_ref=xg
    )
    st = ILQGSettings(max_iterations=100)
    free = ILQGSolver(robot, base, st).solve(X0, 200)
    assert free.xs[:, 0].max() > 1.1  # without the penalty the plan crosses the limit
    pen = with_joint_limits(base, robot)
    assert isinstance(pen, JointLimitPenalty)
    res = ILQGSolver(robot, pen, st).solve(X0, 200)
    assert res.xs[:, 0].max() < 0.8 + 0.01
    assert np.linalg.norm(res.xs[-1, 1:2] - xg[1:2]) < 0.01  # the other joint still reaches


def test_unlimited_robots_keep_their_cost_object() -> None:
    class NoModel:
        pass

    base, _ = _penalised()
    assert with_joint_limits(base, NoModel()) is base
    dp = load_robot("double_pendulum")  # URDF limits 0, 0: "unspecified"
    assert position_limits(dp) is None
    assert with_joint_limits(base, dp) is base


def test_violation_is_measured_from_x_true() -> None:
    x = np.zeros((5, 4))
    lo, hi = np.array([-1.0, -np.inf]), np.array([1.0, np.inf])
    assert joint_limit_violation(x, lo, hi) == {
        "joint_limit_violation": 0.0,
        "joint_limit_violation_steps": 0,
        "joint_limit_violation_joint": -1,
    }
    x[2, 0] = 1.25
    x[3, 0] = -1.1
    x[4, 1] = 1e6  # unlimited
    v = joint_limit_violation(x, lo, hi)
    assert v["joint_limit_violation"] == pytest.approx(0.25)
    assert v["joint_limit_violation_steps"] == 2 and v["joint_limit_violation_joint"] == 0


def test_the_compiled_inside_check_is_numpys_comparison(rng) -> None:
    """``_inside`` (the skip of the penalty where it is exactly 0) answers as numpy's
    ``(q >= lo).all() and (q <= hi).all()`` does: on the bounds, past them by one ulp,
    at a NaN, with unlimited joints, on a view of more rows than it checks."""
    _, pen = _penalised()
    lo, hi = pen.q_lo, pen.q_hi

    def numpy_inside(xs, n):
        q = xs[:n, : pen.nq]
        return bool((q >= lo).all() and (q <= hi).all())

    base = rng.uniform(-0.9, 0.9, (8, 4))
    cases = [base]
    for value in (hi[0], lo[0], np.nextafter(hi[0], 2.0), np.nextafter(lo[0], -2.0), np.nan):
        x = base.copy()
        x[5, 0] = value
        cases.append(x)
    x = base.copy()
    x[2, 1] = 1e300  # joint 2 is unlimited
    cases.append(x)
    x = base.copy()
    x[:, 2:] = np.nan  # velocities are not positions
    cases.append(x)
    answers = set()
    for xs in cases:
        for n in (8, 5, 6):
            assert pen._inside(xs, n) == numpy_inside(xs, n)
            answers.add(pen._inside(xs, n))
        assert pen._inside(np.asfortranarray(xs), 8) == numpy_inside(xs, 8)
        for row in xs:  # the stage cost's check of one state
            assert kern.vector_inside(row, lo, hi) == numpy_inside(row[None, :], 1)
    assert answers == {True, False}
    # where it skips, the totals and derivatives are the base cost's bit for bit
    base_cost, pen = _penalised()
    xs, us = rng.uniform(-0.5, 0.5, (6, 4)), rng.standard_normal((5, 2))
    d0, d1 = StageDerivatives.zeros(5, 4, 2), StageDerivatives.zeros(5, 4, 2)
    base_cost.derivatives_batch(0, xs, us, d0)
    pen.derivatives_batch(0, xs, us, d1)
    for a, b in zip((d0.lx, d0.lxx, d0.vx, d0.vxx), (d1.lx, d1.lxx, d1.vx, d1.vxx), strict=True):
        assert a.tobytes() == b.tobytes()
    assert pen.total(0, xs, us) == base_cost.total(0, xs, us)
