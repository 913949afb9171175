"""When the operator's policy can take effect and when its segments go (``OperatorNode``'s
plan, its lead and the robot's lead limit, PROTOCOL.md section 17), on links given to it
as two callbacks: how long a message of some size takes (``lead_steps``) and how big a
message is (``encoded_size``), or neither (no lead). And, on the simulator's segmented
timed link, the label of the encodings a decision used and the sigma-point trigger.

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(docs/MUTATION.md, "Nodes and divergences, this round"). The arm for 1 s (100 steps).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evtele.nodes.operator_node import OperatorNode
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.wire import PolicyMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
T = 5  # receipt_timeout of the nodes built here


@pytest.fixture
def parts():
    return build_setup(load_task(TASK).with_overrides(duration_s=1.0), 0).operator


def _node(o: OperatorNode, max_lead: int | None = None, **kw) -> OperatorNode:
    limits = None if max_lead is None else dataclasses.replace(o.limits, max_lead_steps=max_lead)
    return OperatorNode(
        o.predictor,
        o.controller,
        o.trigger,
        o.p_check,
        u_min=o.u_min,
        u_max=o.u_max,
        receipt_timeout=T,
        limits=limits,
        **kw,
    )


def _first_sends(op: OperatorNode, n_steps: int) -> dict[int, int]:
    """k0 -> the step each policy message first went (no receipt ever comes)."""
    first: dict[int, int] = {}
    for k in range(n_steps):
        st = op.step(k, decide=k == 0)
        for m in st.outbox:
            if isinstance(m, PolicyMsg):
                first.setdefault(m.k0, k)
    return first


@pytest.mark.parametrize("sized", [False, True], ids=["no-callbacks", "sizes-only"])
@pytest.mark.parametrize("max_lead", [30, 2 * T + 1])
def test_segments_further_ahead_than_the_robot_accepts_wait_until_they_are_within_its_limit(
    parts, max_lead, sized
):
    """No lead (segments of 10 steps from step 0 on; the sizes known or not, as on the
    ideal link): a segment that starts more than the robot's limit less two receipt
    timeouts ahead is held, and goes first exactly when it is that close."""
    size = {"encoded_size": parts.encoded_size} if sized else {}
    op = _node(parts, max_lead=max_lead, segment_steps=10, **size)
    first = _first_sends(op, 95)
    ahead = max(1, max_lead - 2 * T)  # 20, or 1 (the smallest)
    assert sorted(first) == list(range(0, 100, 10))
    assert first == {k0: max(0, k0 - ahead) if k0 > ahead else 0 for k0 in first}


def test_on_a_link_whose_lead_is_zero_segments_start_two_timeouts_late_and_held_ones_wait(parts):
    """Both callbacks, a lead of 0 steps: the stream starts at the retry margin (two
    timeouts: room for a lost first segment to go again); a held segment, once sent,
    waits one timeout for its receipt before it goes again."""
    op = _node(
        parts,
        max_lead=30,
        segment_steps=10,
        lead_steps=lambda k, n: 0,
        encoded_size=parts.encoded_size,
    )
    st = op.step(0, decide=True)
    assert st.decision is not None and st.decision.k_valid == 2 * T
    sent = {m.k0 for m in st.outbox if isinstance(m, PolicyMsg)}
    assert sent == {10, 20}  # 30 .. 90 are more than 30 - 2 T = 20 steps ahead
    when: dict[int, list[int]] = {}
    for k in range(1, 40):
        for m in op.step(k).outbox:
            if isinstance(m, PolicyMsg):
                when.setdefault(m.k0, []).append(k)
    assert when[30][:2] == [10, 10 + T]  # released at 30 - 20, then one timeout later
    assert when[40][:2] == [20, 20 + T]


def test_without_a_lead_a_segmented_node_sends_segments_from_the_decision_step(parts):
    op = _node(parts, segment_steps=10)
    st = op.step(0, decide=True)
    msgs = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert [(m.k0, m.horizon, m.origin) for m in msgs] == [(k0, 10, 0) for k0 in range(0, 100, 10)]
    assert st.decision is not None and st.decision.k_valid == 0


def test_a_policy_that_would_arrive_only_at_its_end_is_not_sent(parts):
    """The whole policy takes its horizon to arrive (anything smaller, one step): it could
    never take effect, so nothing is sent; J is the designed policy's own."""
    op = _node(
        parts, lead_steps=lambda k, n: 100 if n > 500 else 1, encoded_size=parts.encoded_size
    )
    st = op.step(0, decide=True)
    d = st.decision
    assert d is not None and not d.gamma and d.k_valid == -1 and d.bytes_sent == 0
    assert np.isnan(d.J_exec)  # the robot runs nothing the operator sent
    assert not [m for m in st.outbox if isinstance(m, PolicyMsg)] and len(op.timeline) == 0
    x = np.array(st.p_check.mean)
    assert d.J_new == float(parts.controller.cost_of(parts.controller.last_result.policy, 0, x))


@pytest.fixture
def segmented():
    def make(**over):
        task = load_task(TASK).with_overrides(duration_s=1.0, **over)
        return build_setup(task, 0, link=LinkSettings("timed", latency_s=0.02, segment_steps=10))

    return make


def test_a_decision_names_each_encoding_its_segments_use_once_in_order(segmented):
    op = segmented().operator
    st = op.step(0, decide=True)
    msgs = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    names = list(dict.fromkeys(m.encoding for m in msgs))
    assert len(names) >= 2  # auto picked a compact encoding for some, full for others
    assert st.decision is not None and st.decision.encoding == ",".join(names)


def test_the_sigma_point_trigger_decides_on_a_segmented_link(segmented):
    """J_pi as the expectation over sigma points, with compact segments in flight: the
    trigger's value differs from the nominal one of the same decision."""
    d = {}
    for j_pi in ("nominal", "sigma_points"):
        op = segmented(j_pi=j_pi).operator
        for k in range(21):
            st = op.step(k, decide=k in (0, 20))
        d[j_pi] = st.decision
    assert d["nominal"].gamma and d["sigma_points"].gamma
    assert np.isfinite(d["sigma_points"].d_trigger)
    assert d["sigma_points"].d_trigger != d["nominal"].d_trigger
    assert d["sigma_points"].k_valid == d["nominal"].k_valid


def test_a_whole_policy_that_arrives_before_its_first_step_is_waited_for_from_that_step():
    """On the timed link with compact encodings, a replan's policy can arrive before the
    step it takes effect at (its lead was sized as knots16z; it went smaller): its receipt
    is due a timeout after its first step, not after its arrival."""
    task = load_task(TASK).with_overrides(duration_s=1.0)
    op = build_setup(task, 0, link=LinkSettings("timed", latency_s=0.02)).operator
    assert op.segment_steps == 0
    resent: list[int] = []
    for k in range(0, 60):
        st = op.step(k, decide=k in (0, 20))
        if k == 20:
            d = st.decision
            assert d is not None and d.gamma
            arrival = k + op.lead_steps(k, d.bytes_sent)
            assert d.k_valid > arrival  # the case in question
        elif k > 20:
            resent += [k for m in st.outbox if isinstance(m, PolicyMsg) and m.k0 == d.k_valid]
    assert resent[0] == d.k_valid + op.receipt_timeout
