"""The robot node's policy and input around an estimate in flight, driven by hand: the
robot alone on the paper's arm task, a policy handed to it as a message, measurements
the predictors do not expect (so that the trigger sends), no receipt.

Written against the survivors of ``make mutation`` in ``evtele/nodes/robot_node.py`` and
``evtele/nodes/timeline.py`` (docs/MUTATION.md, "NODES, final round"): law (19) applies
the policy at the pending copy of the operator's predictor (the estimate just sent), not
at the known copy, while the estimate is unconfirmed; a robot that has received no policy
has none.
"""

from __future__ import annotations

import numpy as np

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.wire import PolicyMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
OFFSET = np.array([0.3, 0.0])  # rad: a measurement the predictors do not expect


def _robot():
    setup = build_setup(load_task(TASK).with_overrides(duration_s=1.0), 0)
    return setup.robot, setup.plant.measure(0)


def _policy_msg(rn, k0: int = 0, M: int = 30) -> PolicyMsg:
    rng = np.random.default_rng(3)
    nx = rn.p_hat.n
    F = 0.05 * rng.standard_normal((M, rn.nu, nx))  # small: no input reaches a limit
    r = 0.01 * rng.standard_normal((M, rn.nu))
    return PolicyMsg(k0, F, r)


def test_a_robot_has_no_policy_until_one_arrives_then_the_newest():
    rn, _ = _robot()
    assert rn.policy is None
    assert np.all(rn.applied_input(0) == 0.0)  # zero torque before any policy
    msg = _policy_msg(rn)
    rn.receive(0, [msg])
    assert rn.policy is not None and rn.policy.k0 == 0
    np.testing.assert_array_equal(rn.policy.F, msg.F)


def test_law_19_applies_the_policy_at_the_estimate_in_flight():
    """After a send and before its receipt, ``u_k = pi~(k, x_pending)``: the input the
    operator's predictor will assume once the estimate lands, not ``pi~(k, x_check)``."""
    rn, y = _robot()
    msg = _policy_msg(rn)
    rn.receive(0, [msg])
    for k in range(20):
        sensed = rn.sense(k, y + OFFSET)
        if sensed.gamma:
            break
        rn.propagate(rn.applied_input(k))
    else:
        raise AssertionError("the trigger never fired")
    assert rn.estimate_in_flight and rn.p_pending is not rn.p_check
    pol = rn.policy
    assert pol is not None
    u_pending = pol(k, rn.p_pending.mean)
    u_check = pol(k, rn.p_check.mean)
    assert np.max(np.abs(u_pending - u_check)) > 1e-6  # the two copies ask different inputs
    np.testing.assert_array_equal(rn.applied_input(k), u_pending)
    # the predictors still follow the input the operator computes on the known copy
    np.testing.assert_array_equal(rn.input_for_predictor(k), u_check)
