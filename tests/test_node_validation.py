"""A node that receives a message it cannot use rejects it, counts why, and keeps its state.

Messages that decode on the wire but make no sense to the node: the wrong type, the
wrong dimension, a step from the past or the future, non-finite numbers, a covariance
that is not positive definite. Each is handed to a real node of an assembled episode
as its inbox and must change nothing but the node's counters.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.wire import EstimateMsg, PolicyMsg

NX, NU = 4, 2


@pytest.fixture
def setup():
    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    return build_setup(task.with_overrides(duration_s=1.0), 0)


def _estimate(step=5, n=NX, mean=None, cov=None):
    m = np.full(n, 0.1) if mean is None else mean
    c = 1e-3 * np.eye(n) if cov is None else cov
    return EstimateMsg(step=step, mean=m, cov=c)


def _policy(k0=5, M=3, nu=NU, nx=NX, F=None, r=None):
    F = np.zeros((M, nu, nx)) if F is None else F
    r = np.full((M, nu), 0.5) if r is None else r
    return PolicyMsg(k0=k0, F=F, r=r)


BAD_ESTIMATES = {
    "unexpected_type": lambda: _policy(),
    "wrong_dimension": lambda: _estimate(n=3),
    "future_step": lambda: _estimate(step=6),
    "non_finite": lambda: _estimate(mean=np.array([0.1, np.nan, 0.0, 0.0])),
    "covariance_not_pd": lambda: _estimate(cov=-np.eye(NX)),
}
BAD_POLICIES = {
    "unexpected_type": lambda: _estimate(),
    "wrong_dimension": lambda: _policy(nx=3),
    "non_finite": lambda: _policy(r=np.full((3, NU), np.inf)),
}


@pytest.mark.parametrize("reason", sorted(BAD_ESTIMATES))
def test_operator_rejects_an_unusable_estimate(setup, reason):
    op = setup.operator
    before = op.p_check
    out: list = []
    assert op.receive(5, [BAD_ESTIMATES[reason]()], out) == 0
    assert op.p_check is before and out == []
    assert dict(op.counters.rejected) == {reason: 1}
    assert op.counters.received == 0
    assert op.receive(5, [_estimate()], out) == 1  # and it keeps working
    np.testing.assert_array_equal(op.p_check.mean, np.full(NX, 0.1))


@pytest.mark.parametrize("reason", sorted(BAD_POLICIES))
def test_robot_rejects_an_unusable_policy(setup, reason):
    rn = setup.robot
    rn.receive(5, [_policy(k0=5)])
    good = rn.policy
    assert good is not None
    assert rn.receive(5, [BAD_POLICIES[reason]()]) == ()
    assert rn.policy is good
    assert dict(rn.counters.rejected) == {reason: 1}
    np.testing.assert_array_equal(rn.applied_input(5), [0.5, 0.5])


# ----------------------------------------------------- what the nodes decide
@pytest.mark.parametrize("law", ["predicted", "estimated"])
def test_the_control_law_picks_the_state_the_policy_is_applied_to(law):
    """(19) applies pi~ at the prediction x_check, (20) at the estimate x_hat."""
    from evtele.estimation.belief import Gaussian

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    rn = build_setup(task.with_overrides(duration_s=1.0, control_law=law), 0).robot
    F = np.zeros((3, NU, NX))
    F[:, 0, 0] = 1.0  # u_0 = q_1
    rn.receive(1, [_policy(k0=1, F=F, r=np.zeros((3, NU)))])
    assert rn.policy is not None
    check = Gaussian(np.array([-0.2, 0, 0, 0]), 1e-3 * np.eye(NX), 1)
    rn.p_hat = Gaussian(np.array([0.3, 0, 0, 0]), 1e-3 * np.eye(NX), 1)
    rn.p_check = rn.p_pending = check
    want = 0.3 if law == "estimated" else -0.2
    np.testing.assert_allclose(rn.applied_input(1), [want, 0.0])
    np.testing.assert_allclose(rn.input_for_predictor(1), [-0.2, 0.0])  # always (19)


@pytest.mark.parametrize("knows", [True, False])
def test_only_a_robot_that_knows_the_noise_window_inflates_its_estimator(knows):
    """A window with robot_knows = true enters the robot's EKF; the predictors never
    know it; the plant's noise rises either way."""
    from evtele.sim.task import NoiseWindow

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml").with_overrides(
        duration_s=1.0, noise_windows=(NoiseWindow(0.2, 0.6, 50.0, knows),)
    )
    s = build_setup(task, 0)
    nominal = np.diag(np.square(task.process_std))
    inside, outside = 40, 80
    np.testing.assert_allclose(
        s.robot.estimator.Q.cov(inside), nominal * (2500.0 if knows else 1.0)
    )
    np.testing.assert_allclose(s.robot.estimator.Q.cov(outside), nominal)
    np.testing.assert_allclose(s.robot.predictor.Q.cov(inside), nominal)
    np.testing.assert_allclose(s.operator.predictor.Q.cov(inside), nominal)
    np.testing.assert_allclose(s.plant.Q.cov(inside), nominal * 2500.0)
