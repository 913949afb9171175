"""The operator node's predictor and its inputs, and a constant-gain controller with a
compact encoding (``OperatorNode``, docs/MUTATION.md, "op, final round"):

- a correction of the policy record rebuilds the predictor from the step it changed,
  from the beliefs it kept since the last estimate, not from that estimate: the number of
  propagations a step performs is seen through a predictor that counts them, and the
  rebuilt predictor is bit for bit the one a propagation from the estimate gives;
- with a linear predictor (its covariance does not depend on the inputs) a late switch
  found after it is a desync;
- the predictor is propagated with the policy's input clipped to the limits the node was
  given (the robot's box), at both ends;
- an LQR controller (no solver result, no nominal states) with a compact encoding over a
  timed link.

Written against the survivors of the whole ``make mutation`` run (commit 95e8e3c) in
``evtele/nodes/operator_node.py``. The arm for 1 s and the double integrator, a few dozen
node steps each, no episode.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from linear_fixtures import double_integrator_setup

from evtele.control.policies import AffinePolicy, LQRPolicy
from evtele.nodes.convert import estimate_msg, policy_from_wire, policy_msg
from evtele.nodes.operator_node import OperatorNode
from evtele.nodes.timeline import repropagate
from evtele.policy_codec import PolicySelector, make_encoding
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.triggers import ControlTrigger
from evtele.wire import Codec, MsgType, PolicyMsg, ReceiptMsg, ReceiptStatus

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


class _Counting:
    """The operator's predictor, counting its propagations (the work a step does)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.calls = 0

    def predict(self, b, u):
        self.calls += 1
        return self.inner.predict(b, u)


def _rebuilt(o: OperatorNode, **kw) -> OperatorNode:
    """A node with ``o``'s parts (the simulator's), some replaced."""
    args = dict(
        wire_image=o.wire_image,
        encoded_size=o.encoded_size,
        lead_steps=o.lead_steps,
        receipt_timeout=o.receipt_timeout,
        segment_steps=o.segment_steps,
        k_end=o.k_end,
        limits=o.limits,
        policy_selector=o.selector,
        codec=o.codec,
        u_min=o.u_min,
        u_max=o.u_max,
    )
    args.update(kw)
    predictor = args.pop("predictor", o.predictor)
    return OperatorNode(predictor, o.controller, o.trigger, o.p_check, **args)


def _late(k0: int, at: int, origin: int = 0) -> ReceiptMsg:
    return ReceiptMsg(MsgType.POLICY, k0, at, ReceiptStatus.LATE, origin)


def test_a_rebuild_propagates_from_the_changed_step_with_the_beliefs_kept_since_the_estimate():
    """One-step segments from step 37 on. An estimate of step 36 adopted at 39 is
    propagated to 39 (3 steps); the receipt at 41 that segment 37 took effect at 38
    rebuilds from the belief at 37 (4 steps), and the two receipts at 45 from 42, which
    the step there kept (3), then from 43, which that rebuild kept (2): each from a belief
    the node kept, plus one propagation a step."""
    link = LinkSettings("timed", latency_s=0.02, segment_steps=1)
    o = build_setup(
        load_task(TASK).with_overrides(duration_s=1.0, policy_encoding="full"), 0, link=link
    ).operator
    pred = _Counting(o.predictor)
    op = _rebuilt(o, predictor=pred)
    st = op.step(0, decide=True)
    k0s = [m.k0 for m in st.outbox if isinstance(m, PolicyMsg)]
    assert k0s[:7] == list(range(37, 44))  # one-step segments, origin 0
    calls: dict[int, int] = {}
    est = None
    for k in range(1, 46):
        inbox: list = []
        if k == 36:
            est = estimate_msg(
                type(st.p_check)(np.array(op.p_check.mean) + 0.01, np.array(op.p_check.cov), 36)
            )
        if k == 39:
            inbox = [est]
        if k == 41:
            inbox = [_late(37, 38)]
        if k == 45:
            inbox = [_late(42, 43), _late(43, 44)]
        before = pred.calls
        s = op.step(k, inbox)
        calls[k] = pred.calls - before
        if k == 39:
            assert s.adopted == 1
    assert op.counters.receipts == 3
    assert (calls[39], calls[41], calls[45]) == (3 + 1, 4 + 1, 3 + 2 + 1)
    assert {calls[k] for k in calls if k not in (39, 41, 45)} == {1}
    # the kept beliefs are a record of the same propagation: the same floats
    base = op._base
    assert base.k == 36
    want = repropagate(o.predictor, base, 46, op.timeline)
    np.testing.assert_array_equal(op.p_check.mean, want.mean)
    np.testing.assert_array_equal(op.p_check.cov, want.cov)


def test_with_a_linear_predictor_a_late_switch_found_after_it_is_a_desync():
    """The KF's covariance does not depend on the inputs: the rebuilt predictor has the
    same covariance and another mean, and that is a desync from the policy's k0 to now."""
    op = double_integrator_setup(LinkSettings("timed", latency_s=0.02)).operator
    st = op.step(0, decide=True)
    (msg,) = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    k0 = msg.k0
    assert k0 > 0 and msg.origin_step == k0
    for k in range(1, k0 + 4):
        op.step(k)
    before = op.p_check
    after = op.step(k0 + 4, [_late(k0, k0 + 2, origin=k0)]).p_check
    assert op.counters.receipts == 1 and after.k == before.k == k0 + 4
    np.testing.assert_array_equal(after.cov, before.cov)
    assert not np.array_equal(after.mean, before.mean)
    assert op.counters.desyncs_detected == 1
    ev = op.desync_events[-1]
    assert (ev.side, ev.start, ev.end) == ("operator", k0, k0 + 4)


def test_the_predictor_is_propagated_with_the_input_clipped_to_the_nodes_limits():
    """Limits narrower than the designed inputs (the node's limits are the robot's box):
    every input the predictor is propagated with is the policy's clipped to them, as the
    robot applies it, and both ends of both joints are reached."""
    o = build_setup(load_task(TASK).with_overrides(duration_s=1.0), 0).operator
    # joint 0's designed input falls from 4.8 to 1.9 N m over these steps, joint 1's
    # from -0.1 to -0.7: a box inside both ranges
    lo, hi = np.array([2.5, -0.5]), np.array([4.0, -0.2])
    op = _rebuilt(o, u_min=lo, u_max=hi)
    op.step(0, decide=True)
    F, r = np.asarray(op.policy.F), np.asarray(op.policy.r)
    us = []
    for k in range(1, 30):
        x = np.array(op.p_check.mean)
        u = op.step(k).u_pred
        np.testing.assert_array_equal(u, np.clip(F[k] @ x + r[k], lo, hi))
        us.append(u)
    us = np.array(us)
    assert (us.min(axis=0) == lo).all() and (us.max(axis=0) == hi).all()


@pytest.mark.parametrize("encoding", ["knots16", "knots8z"])
def test_a_constant_gain_controller_sends_a_compact_policy_over_a_timed_link(encoding):
    """An LQR controller has no solver result (no nominal states to encode around): its
    one-row policy goes in the chosen encoding, from when it can arrive, and the decision
    reports no iterations."""
    o = double_integrator_setup(LinkSettings("timed", latency_s=0.02)).operator
    assert not hasattr(o.controller, "last_result")
    op = _rebuilt(o, policy_selector=PolicySelector(encoding))
    st = op.step(0, decide=True)
    dec = st.decision
    assert dec is not None and dec.gamma and dec.iterations == 0 and not dec.replan_failed
    (msg,) = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert msg.horizon == 1 and msg.k0 == dec.k_valid > 0
    assert dec.encoding == msg.encoding != "full"
    c = o.controller  # its gain, from k_valid on, for ever
    gain = LQRPolicy(c.F, c.r, k0=msg.k0, u_min=op.u_min, u_max=op.u_max)
    want = Codec().preview(policy_msg(gain), make_encoding(msg.encoding))
    assert msg.body == want.body
    assert dec.bytes_sent == o.encoded_size(msg)


# ------------------------------------------------------------ leads and resends, by hand
T = 5  # receipt_timeout of the nodes built below


@pytest.fixture(scope="module")
def arm():
    """The simulator's operator for 1 s of the arm (100 steps), ideal link: its parts."""
    return build_setup(load_task(TASK).with_overrides(duration_s=1.0), 0).operator


def _segment_bytes(o: OperatorNode, S: int) -> int:
    """Bytes of an S-step segment in the full encoding (its shape fixes its size)."""
    zero = AffinePolicy(0, np.zeros((S, 2, 4)), np.zeros((S, 2)))
    return int(o.encoded_size(policy_msg(zero, origin=0)))


def _sends(op: OperatorNode, n_steps: int) -> dict[int, list[int]]:
    """k0 -> the steps each policy message went at (no receipt ever comes)."""
    sent: dict[int, list[int]] = {}
    for k in range(n_steps):
        for m in op.step(k, decide=k == 0).outbox:
            if isinstance(m, PolicyMsg):
                sent.setdefault(int(m.k0), []).append(k)
    return sent


@pytest.mark.parametrize("linear", [False, True], ids=["ilqg", "lqr"])
def test_a_link_that_delivers_within_the_step_takes_the_policy_at_once(arm, linear):
    """Sizes known and a lead of 0 steps: the policy takes effect at the decision's step,
    as one message (the whole horizon, or the one row of a constant gain)."""
    o = double_integrator_setup(LinkSettings("timed", latency_s=0.02)).operator if linear else arm
    op = _rebuilt(o, encoded_size=o.encoded_size, lead_steps=lambda k, n: 0)
    st = op.step(0, decide=True)
    assert st.decision.k_valid == 0
    sent = [(m.k0, m.horizon) for m in st.outbox if isinstance(m, PolicyMsg)]
    assert sent == [(0, 1 if linear else 100)]


@pytest.mark.parametrize("spare", [0, -1])
def test_a_compact_stream_is_sized_as_sent_nominal_states_and_origin_included(arm, spare):
    """knots16 segments are encoded around their nominal states, with their origin, and
    that is their size: the stream is sized as its first segment as it would be sent,
    times the segments of the horizon. A link that carries exactly those bytes at once
    takes it from the retry margin on; one that carries a byte less cannot deliver it."""
    S = 10
    c = arm.controller
    c.reset()  # a cold start: the design below is the same
    new = c.design(0, np.array(arm.p_check.mean))
    xs = np.asarray(c.last_result.xs)
    first = AffinePolicy(0, np.asarray(new.F)[:S], np.asarray(new.r)[:S], new.u_min, new.u_max)
    sent_as = Codec().preview(policy_msg(first, origin=0, x_ref=xs[:S]), make_encoding("knots16"))
    one = int(arm.encoded_size(sent_as))  # the stream is sized on its first segment
    bare = Codec().preview(policy_msg(first, origin=0), make_encoding("knots16"))
    assert one != int(arm.encoded_size(bare))  # the nominal states change the size
    cap = 10 * one + spare  # the horizon's 10 segments
    c.reset()
    op = _rebuilt(
        arm,
        policy_selector=PolicySelector("knots16"),
        receipt_timeout=T,
        segment_steps=S,
        encoded_size=arm.encoded_size,
        lead_steps=lambda k, n: 0 if n <= cap else 10**6,
    )
    dec = op.step(0, decide=True).decision
    if spare == 0:
        assert dec.gamma and dec.k_valid == 2 * T
    else:
        assert not dec.gamma and dec.k_valid == -1


def test_a_segments_receipt_is_due_after_the_streams_bytes_up_to_it_arrived(arm):
    """A link that takes one step per segment's bytes (rounded up): segment i of the
    stream arrives i + 1 steps after the decision, and goes again T steps after that;
    the robot accepts segments up to 31 steps ahead (max_lead_steps 41 less 2 T), so the
    segment at 31 goes with the decision and those beyond it wait until 31 steps ahead."""
    S = 10
    one = _segment_bytes(arm, S)
    limits = dataclasses.replace(arm.limits, max_lead_steps=41)
    op = _rebuilt(
        arm,
        receipt_timeout=T,
        segment_steps=S,
        encoded_size=arm.encoded_size,
        lead_steps=lambda k, n: -(-n // one),
        limits=limits,
        policy_selector=None,
    )
    sent = _sends(op, 16)
    # the lead: 1 step (the first segment's bytes), and the retry margin 2 T
    assert sorted(sent) == [11, 21, 31, 41]
    assert sent[11][:2] == [0, 6] and sent[21][:2] == [0, 7] and sent[31][:2] == [0, 8]
    assert sent[41] == [10]  # 41 - 31 steps ahead: released, its own arrival counts then


def test_a_segment_further_ahead_backs_off_up_to_eight_timeouts():
    """T = 1, no lead, no receipts: the last segment (steps 90..99) goes again after 2, 3,
    ... 8 timeouts, then every 8 (its first time again waits a step: 8 a step at most)."""
    o = build_setup(load_task(TASK).with_overrides(duration_s=1.0), 0).operator
    op = _rebuilt(
        o, receipt_timeout=1, segment_steps=10, encoded_size=None, lead_steps=None, limits=None
    )
    steps = _sends(op, 70)[90]
    assert steps[:2] == [0, 2]
    assert np.diff(steps[1:]).tolist()[:10] == [2, 3, 4, 5, 6, 7, 8, 8, 8, 8]


def test_a_segment_whose_last_step_is_the_current_one_is_past():
    """T = 1, 2-step segments, no receipts: at most one segment whose steps are all past
    goes again per step, and a segment [k0, k0 + 2) is past at step k0 + 2."""
    o = build_setup(load_task(TASK).with_overrides(duration_s=1.0), 0).operator
    op = _rebuilt(
        o, receipt_timeout=1, segment_steps=2, encoded_size=None, lead_steps=None, limits=None
    )
    n_past = []
    for k in range(40):
        out = op.step(k, decide=k == 0).outbox
        k0s = [int(m.k0) for m in out if isinstance(m, PolicyMsg)]
        n_past.append(sum(1 for k0 in k0s if k0 + 2 <= k))
    assert max(n_past) == 1 and n_past.count(1) > 10


def test_a_one_row_policy_on_a_one_step_segmented_link_waits_for_its_own_bytes():
    """A constant-gain policy on a link of one-step segments goes as one segment: its
    lead is that of its own bytes (the stream has one segment), then the retry margin."""
    o = double_integrator_setup(LinkSettings("timed", latency_s=0.02)).operator
    op = _rebuilt(o, segment_steps=1, lead_steps=lambda k, n: n // 10)
    st = op.step(0, decide=True)
    (msg,) = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    nbytes = o.encoded_size(msg)
    assert nbytes >= 20 and msg.horizon == 1 and msg.origin == 0
    assert st.decision.k_valid == msg.k0 == nbytes // 10 + 2 * o.receipt_timeout


@pytest.mark.parametrize("j_pi", ["nominal", "sigma_points"])
def test_a_compact_candidate_is_costed_as_the_robot_decodes_it_within_the_nodes_limits(arm, j_pi):
    """Limits narrower than the controller's box (the node's are the robot's): a later
    decision that sends nothing reports J of the compact candidate decoded with the node's
    limits, as the robot would run it (nominal, or over the sigma points)."""
    lo, hi = np.array([2.5, -0.5]), np.array([4.0, -0.2])
    never = ControlTrigger(1e30)  # only the first decision sends
    op = _rebuilt(arm, u_min=lo, u_max=hi, policy_selector=PolicySelector("knots16"))
    op.trigger = never
    op.j_pi = j_pi
    assert op.step(0, decide=True).decision.gamma
    for k in range(1, 10):
        op.step(k)
    st = op.step(10, decide=True)
    dec = st.decision
    assert not dec.gamma and dec.encoding == "knots16"
    res = op.controller.last_result
    new = res.policy
    codec = op.codec if op.codec is not None else Codec()
    msg = codec.preview(
        policy_msg(new, x_ref=np.asarray(res.xs)[: new.horizon]), make_encoding("knots16")
    )
    decoded = policy_from_wire(msg, lo, hi)
    xs = [st.p_check.mean] if j_pi == "nominal" else list(st.p_check.sigma_points())
    J = [float(op.controller.cost_of(decoded, 10, x)) for x in xs]
    assert dec.J_new == (J[0] if j_pi == "nominal" else float(np.mean(J)))
    wide = policy_from_wire(msg, arm.u_min, arm.u_max)  # the controller's box: another J
    assert dec.J_new != float(op.controller.cost_of(wide, 10, st.p_check.mean))
