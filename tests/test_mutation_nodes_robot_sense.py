"""The robot's estimation trigger between receipts (PROTOCOL.md sections 15-16), driven by
hand: the robot alone, measurements chosen by the test, estimate receipts written by the
test (agreeing or not with the robot's rebuild of the operator's predictor).

Written against the survivors of ``make mutation`` in ``evtele/nodes/robot_node.py``
(docs/MUTATION.md, "Nodes and divergences, this round"): how long an unconfirmed
estimate is waited for, the estimate sent at once after a disagreeing receipt, the
receipts repeated on a desync (the boundary step included), a second desync, a receipt
adopted at a step the robot never reached, and the pending copy of the operator's
predictor while a newer estimate is in flight.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.nodes.robot_node import RobotNode
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.wire import MsgType, PolicyMsg, ReceiptMsg, ReceiptStatus, belief_digest

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
OFFSET = np.array([0.3, 0.0])  # rad: a measurement the predictors do not expect


def _setup(**over):
    return build_setup(load_task(TASK).with_overrides(duration_s=1.0, **over), 0)


class _Robot:
    """One robot; ``step(k)`` is sense, receive, apply and propagate of step ``k``."""

    def __init__(self, rn: RobotNode, y: np.ndarray) -> None:
        self.rn = rn
        self.y = y
        self.sent: dict[int, object] = {}  # step -> the estimate as decoded (p_pending)

    def step(self, k: int, sense_inbox=(), act_inbox=(), offset=OFFSET):
        rn = self.rn
        sensed = rn.sense(k, self.y + offset, list(sense_inbox))
        if sensed.gamma:
            self.sent[k] = rn.p_pending
        back = rn.receive(k, list(act_inbox))
        rn.propagate(rn.applied_input(k))
        return sensed, back

    def receipt(self, step: int, at: int | None = None, agree: bool = True) -> ReceiptMsg:
        """The operator's receipt of the estimate of ``step``, adopted at ``step`` (or ``at``)."""
        b = self.sent[step]
        digest = belief_digest(b.mean, b.cov)
        if not agree:
            digest ^= 1
        return ReceiptMsg(MsgType.ESTIMATE, step, step if at is None else at, 0, digest)


def _first_send(r: _Robot, k_max: int = 20) -> int:
    """Step through the offset measurements until the trigger sends; that step."""
    for k in range(k_max):
        sensed, _ = r.step(k)
        if sensed.gamma:
            assert not sensed.retransmission
            return k
    raise AssertionError("the trigger never fired")


@pytest.fixture
def setup():
    return _setup()  # delta_est = 10: the offset takes a few steps to trigger


def _sends_after(r: _Robot, k_s: int, n: int) -> list[tuple[int, bool]]:
    out = []
    for k in range(k_s + 1, k_s + 1 + n):
        sensed, _ = r.step(k)
        if sensed.gamma:
            out.append((k, sensed.retransmission))
    return out


def test_an_unconfirmed_estimate_is_sent_again_after_retransmit_after_steps(setup):
    """No receipt comes: the trigger fires against the known copy at every step, but the
    pending copy still describes the estimate, so the robot waits ``retransmit_after``
    steps after each send, then retransmits."""
    rn = setup.robot
    assert rn.retransmit_after == 2 and rn.watchdog_reason is None
    r = _Robot(rn, setup.plant.measure(0))
    k_s = _first_send(r)
    d_pending = rn.trigger.decide(rn.p_hat, rn.p_pending)
    assert rn.estimate_in_flight
    sends = _sends_after(r, k_s, 6)
    assert sends == [(k_s + 2, True), (k_s + 4, True), (k_s + 6, True)], d_pending
    assert rn.counters.sent == 4 and rn.counters.retransmissions == 3


def test_by_default_an_unconfirmed_estimate_is_sent_again_the_next_step(setup):
    s = setup.robot
    rn = RobotNode(s.estimator, s.predictor, s.trigger, s.p_hat, u_min=s.u_min, u_max=s.u_max)
    r = _Robot(rn, setup.plant.measure(0))
    k_s = _first_send(r)
    assert _sends_after(r, k_s, 3) == [(k_s + 1, True), (k_s + 2, True), (k_s + 3, True)]


def test_a_receipt_that_agrees_ends_the_wait_and_one_that_disagrees_resends_at_once(setup):
    rn = setup.robot
    r = _Robot(rn, setup.plant.measure(0))
    k_s = _first_send(r)
    # agreeing: the known copy is rebuilt from the estimate; nothing more to send
    sensed, _ = r.step(k_s + 1, sense_inbox=[r.receipt(k_s)])
    assert not sensed.gamma and not rn.estimate_in_flight and not rn.in_desync
    assert rn.counters.receipts == 1
    sensed, _ = r.step(k_s + 2)
    assert not sensed.gamma
    # a new jump of the measurements, an estimate, and a receipt that disagrees
    for k in range(k_s + 3, k_s + 30):
        sensed, _ = r.step(k, offset=2 * OFFSET)
        if sensed.gamma:
            break
    k2 = k
    sensed, _ = r.step(k2 + 1, sense_inbox=[r.receipt(k2, agree=False)], offset=2 * OFFSET)
    assert rn.in_desync and rn.counters.desyncs_detected == 1
    # the receipt rebuilt the known copy from the estimate: the trigger alone would not send
    assert sensed.d_trigger < rn.trigger.delta_est
    assert sensed.gamma and not sensed.retransmission  # sent at once (section 16)
    assert len(sensed.outbox) == 1
    sensed, _ = r.step(k2 + 2, sense_inbox=[r.receipt(k2 + 1)], offset=2 * OFFSET)
    assert not rn.in_desync and not sensed.gamma
    assert [(e.start, e.end, e.resolved) for e in rn.desync_events] == [(k2, k2 + 2, True)]


@pytest.fixture
def chatty():
    return _setup(delta_est=0.0)  # an estimate at every step


def test_a_second_desync_after_the_first_ended_is_counted_again(chatty):
    rn = chatty.robot
    r = _Robot(rn, chatty.plant.measure(0))
    r.step(0)
    r.step(1, sense_inbox=[r.receipt(0, agree=False)])
    r.step(2, sense_inbox=[r.receipt(1)])
    assert not rn.in_desync and rn.counters.desyncs_detected == 1
    r.step(3, sense_inbox=[r.receipt(2)])
    r.step(4, sense_inbox=[r.receipt(3, agree=False)])
    assert rn.in_desync and rn.counters.desyncs_detected == 2
    r.step(5, sense_inbox=[r.receipt(4)])
    assert [(e.start, e.end) for e in rn.desync_events] == [(0, 2), (3, 5)]


def test_a_receipt_adopted_at_a_step_the_robot_has_not_reached_is_a_desync(chatty):
    """Its digest cannot be checked against the rebuild: treated as a disagreement, even
    with the digest of the estimate itself."""
    rn = chatty.robot
    r = _Robot(rn, chatty.plant.measure(0))
    r.step(0)
    r.step(1, sense_inbox=[r.receipt(0, at=0)])
    assert not rn.in_desync  # the same digest at the step it was adopted: agrees
    sensed, _ = r.step(2, sense_inbox=[r.receipt(1, at=9)])
    assert rn.in_desync and rn.counters.desyncs_detected == 1
    assert rn.counters.receipts == 2


def test_an_older_receipt_leaves_the_pending_copy_on_the_newest_estimate(chatty):
    """Estimates of steps 0 and 1 are in flight; the receipt of 0 rebuilds the known copy
    from estimate 0, but the operator will hold estimate 1 once it lands: law (19) keeps
    using that one. The receipt of 1 then makes both copies the same."""
    rn = chatty.robot
    r = _Robot(rn, chatty.plant.measure(0))
    r.rn.sense(0, r.y + OFFSET)
    r.sent[0] = rn.p_pending
    rn.propagate(rn.applied_input(0))
    rn.sense(1, r.y + 2 * OFFSET)
    r.sent[1] = rn.p_pending
    e1 = rn.p_pending
    rn.receive(1, [r.receipt(0)])
    assert rn.estimate_in_flight and not rn.in_desync
    assert rn.p_pending is e1
    assert not np.array_equal(rn.p_check.mean, e1.mean)
    rn.receive(1, [r.receipt(1)])
    assert not rn.estimate_in_flight and rn.p_pending is rn.p_check
    np.testing.assert_array_equal(rn.p_check.mean, e1.mean)


def _policy(k0: int, M: int, origin: int) -> PolicyMsg:
    return PolicyMsg(k0, np.zeros((M, 2, 4)), np.zeros((M, 2)), origin)


def _policy_receipts(out) -> list[tuple]:
    return [
        (m.step, m.at, m.status, m.ref)
        for m in out
        if isinstance(m, ReceiptMsg) and m.acked == MsgType.POLICY
    ]


def test_on_a_desync_the_receipts_from_the_adopted_estimates_step_on_are_repeated(chatty):
    """A segment that took effect at the very step of the adopted estimate, and a policy
    refused at that step, are both told again; an older segment is not."""
    rn = chatty.robot
    r = _Robot(rn, chatty.plant.measure(0))
    _, back = r.step(0, act_inbox=[_policy(0, 3, origin=0)])
    assert _policy_receipts(back) == [(0, 0, ReceiptStatus.ADOPTED, 0)]
    r.step(1, sense_inbox=[r.receipt(0)])
    r.step(2, sense_inbox=[r.receipt(1)])
    # step 3: a segment that takes effect now, and a policy whose steps are all past
    _, back = r.step(3, act_inbox=[_policy(3, 4, origin=3), _policy(0, 2, origin=1)])
    want = [(3, 3, ReceiptStatus.ADOPTED, 3), (0, 3, ReceiptStatus.REFUSED, 1)]
    assert _policy_receipts(back) == want
    # the receipt of the estimate of step 3 disagrees: both are told again, not segment 0
    sensed, _ = r.step(4, sense_inbox=[r.receipt(3, agree=False)])
    assert rn.in_desync
    assert sorted(_policy_receipts(sensed.outbox)) == sorted(want)
    assert sum(isinstance(m, ReceiptMsg) for m in sensed.outbox) == 2
