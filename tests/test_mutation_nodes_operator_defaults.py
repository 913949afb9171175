"""An operator node built with only its required arguments, as a user of
:class:`~evtele.nodes.operator_node.OperatorNode` would (the simulator passes every
argument, so its defaults are what these tests are about): whole policies, a receipt
waited for 50 steps, the nominal J_pi of the control trigger, the horizon taken from the
controller, and the plausibility limits it is given.

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(docs/MUTATION.md, "Nodes and divergences, this round").
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.nodes.operator_node import OperatorNode
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.wire import EstimateMsg, PolicyMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


@pytest.fixture
def parts():
    """The pieces of the simulator's operator for 1 s of the arm (100 steps), ideal link."""
    return build_setup(load_task(TASK).with_overrides(duration_s=1.0), 0).operator


def _node(o: OperatorNode, **kw) -> OperatorNode:
    return OperatorNode(
        o.predictor, o.controller, o.trigger, o.p_check, u_min=o.u_min, u_max=o.u_max, **kw
    )


def _policies(st) -> list[tuple[int, int, int | None]]:
    return [(m.k0, m.horizon, m.origin) for m in st.outbox if isinstance(m, PolicyMsg)]


def test_by_default_a_whole_policy_goes_again_after_50_steps_without_a_receipt(parts):
    op = _node(parts)
    assert op.k_end == parts.controller.k_end == 100  # the controller's horizon
    assert not op.policy_in_flight(0)  # nothing sent yet
    st = op.step(0, decide=True)
    assert st.decision is not None and st.decision.gamma
    assert st.decision.bytes_sent == 0  # no encoded_size given: no sizes known
    assert _policies(st) == [(0, 100, None)]  # one message, no segments
    assert op.policy_in_flight(0)
    resent = [k for k in range(1, 60) if _policies(op.step(k))]
    assert resent == [50]
    assert op.counters.retransmissions == 1 and op.counters.sent == 1


def test_by_default_the_trigger_compares_nominal_costs(parts):
    """A decision that sends nothing reports J of the policy in force as the controller
    computes it from the predicted mean (not an expectation over sigma points)."""
    op = _node(parts)
    op.step(0, decide=True)
    for k in range(1, 50):
        op.step(k)
    st = op.step(50, decide=True)
    d = st.decision
    assert d is not None and not d.gamma
    x = np.array(st.p_check.mean)
    assert d.J_exec == float(parts.controller.cost_of(op.policy, 50, x))
    sigma = np.mean(
        [float(parts.controller.cost_of(op.policy, 50, p)) for p in st.p_check.sigma_points()]
    )
    assert d.J_exec != sigma


def test_a_given_horizon_end_and_receipt_timeout_are_used(parts):
    assert _node(parts, k_end=37).k_end == 37
    op = _node(parts, receipt_timeout=1)  # the smallest: every step until a receipt
    op.step(0, decide=True)
    assert [k for k in range(1, 6) if _policies(op.step(k))] == [1, 2, 3, 4, 5]
    assert op.counters.retransmissions == 5


def test_the_limits_it_is_given_refuse_an_implausible_estimate(parts):
    assert parts.limits is not None
    far = EstimateMsg(0, np.full(4, 1e3), np.eye(4))  # beyond the arm's plausible states
    near = EstimateMsg(0, np.zeros(4), np.eye(4))
    op = _node(parts, limits=parts.limits)
    assert op.receive(0, [far], []) == 0
    assert op.counters.rejected == {"implausible": 1}
    assert op.receive(0, [near], []) == 1
    loose = _node(parts)  # no limits: the same estimate is adopted
    assert loose.receive(0, [far], []) == 1 and loose.counters.rejected == {}
