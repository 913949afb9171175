"""Plausibility limits: what the robot runs and what the operator believes."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.nodes.base import NodeCounters
from evtele.nodes.convert import belief_from_msg_checked, policy_from_msg
from evtele.security.plausibility import Plausibility
from evtele.wire import EstimateMsg, PolicyMsg


@pytest.fixture(scope="module")
def arm10(robot_loader):
    return robot_loader("two_link_arm").with_options(u_max=np.array([10.0, 10.0]))


def _policy(k0=0, M=5, gain=1.0, offset=0.5):
    F = np.full((M, 2, 4), gain)
    r = np.full((M, 2), offset)
    return PolicyMsg(k0=k0, F=F, r=r)


def _run(msg, lim, k=0):
    c = NodeCounters()
    lo, hi = -np.full(2, 10.0), np.full(2, 10.0)
    pol = policy_from_msg(msg, 4, 2, lo, hi, k, c, limits=lim)
    return pol, c


def test_defaults_come_from_the_robot_model(arm10) -> None:
    lim = Plausibility.from_robot(arm10)
    assert lim.max_gain == pytest.approx(10.0 / 1e-5)
    # joints: URDF limits +-12.566 widened by 10 % of the range + 0.1; velocity 20 -> 22.1
    pad = 0.1 * 2 * 12.566 + 0.1
    assert lim.x_hi == pytest.approx((12.566 + pad, 12.566 + pad, 22.1, 22.1))
    assert lim.x_lo == pytest.approx(tuple(-v for v in lim.x_hi))
    assert lim.max_offset == pytest.approx(10.0 + 4 * lim.max_gain * 22.1)
    # the paper's arm's real policies (gains up to 3.3e3, offsets 5.1e3) are far inside
    assert lim.max_gain > 100 * 3.3e3 and lim.max_offset > 100 * 5.1e3
    override = Plausibility.from_robot(arm10, max_gain=5.0, max_offset=7.0)
    assert (override.max_gain, override.max_offset) == (5.0, 7.0)


def test_robot_without_any_limit_gets_the_documented_fallbacks(robot_loader) -> None:
    lim = Plausibility.from_robot(robot_loader("two_link_arm"))  # effort 0: no torque limit
    assert lim.max_gain == pytest.approx(1e3 / 1e-5)


@pytest.mark.parametrize(
    ("msg", "k", "reason"),
    [
        (_policy(gain=1e30), 0, "implausible"),  # the attack of issue 11
        (_policy(gain=-2e6), 0, "implausible"),
        (_policy(offset=1e9), 0, "implausible"),
        (_policy(k0=0, M=5), 5, "implausible"),  # its horizon ended before step 5
        (_policy(k0=1004, M=5), 3, "implausible"),  # takes effect more than 10 s ahead
        (_policy(gain=np.inf), 0, "non_finite"),
        (PolicyMsg(k0=0, F=np.ones((5, 2, 3)), r=np.ones((5, 2))), 0, "wrong_dimension"),
    ],
)
def test_implausible_policies_are_rejected_and_counted(arm10, msg, k, reason) -> None:
    pol, c = _run(msg, Plausibility.from_robot(arm10), k)
    assert pol is None and dict(c.rejected) == {reason: 1}


def test_plausible_policies_pass(arm10) -> None:
    lim = Plausibility.from_robot(arm10)
    for msg, k in [
        (_policy(gain=3.3e3, offset=5.1e3), 0),
        (_policy(k0=0, M=5), 4),  # last covered step
        (_policy(k0=0, M=1), 50),  # a one-step constant-gain policy is held
        (_policy(gain=lim.max_gain, offset=-lim.max_offset), 0),  # limits are inclusive
    ]:
        pol, c = _run(msg, lim, k)
        assert pol is not None and c.n_rejected == 0
    from evtele.security.plausibility import policy_problem

    F, r = np.ones((5, 2, 4)), np.ones((5, 2))
    assert lim.max_lead_steps == 1000  # 10 s at 100 Hz
    assert policy_problem(F, r, 1003, 3, lim) is None  # takes effect later (protocol v2)
    assert "more than 1000 steps" in policy_problem(F, r, 1004, 3, lim)
    # without limits (the old call) the huge policy would have been run
    pol, c = _run(_policy(gain=1e30), None)
    assert pol is not None


def _est(mean, cov):
    return EstimateMsg(step=3, mean=np.asarray(mean, float), cov=np.asarray(cov, float))


def test_estimates_outside_the_state_box_or_with_huge_covariance(arm10) -> None:
    lim = Plausibility.from_robot(arm10)
    ok_cov = np.eye(4) * 1e-4
    cases = [
        ([0.0, 3.14, 0.0, 0.0], ok_cov, None),
        ([lim.x_hi[0] - 1e-9, 0.0, 0.0, 0.0], ok_cov, None),
        ([lim.x_hi[0] + 1e-6, 0.0, 0.0, 0.0], ok_cov, "implausible"),
        ([0.0, 0.0, 0.0, -25.0], ok_cov, "implausible"),  # 25 rad/s > 22.1
        ([0.0, 0.0, 1e8, 0.0], ok_cov, "implausible"),  # the forged estimate of issue 11
        ([0.0, 0.0, 0.0, 0.0], np.eye(4) * 1e6, "implausible"),  # std 1e3 > the box width
        ([0.0, 0.0, 0.0, 0.0], -np.eye(4), "covariance_not_pd"),
    ]
    for mean, cov, reason in cases:
        c = NodeCounters()
        b = belief_from_msg_checked(_est(mean, cov), 4, 3, c, limits=lim)
        if reason is None:
            assert b is not None and c.n_rejected == 0, mean
        else:
            assert b is None and dict(c.rejected) == {reason: 1}, (mean, c.rejected)
