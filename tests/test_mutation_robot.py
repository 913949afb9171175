"""The robot's side of the receipts (PROTOCOL.md sections 15-16), on an exchange of
messages held in the test's hands: each estimate receipt is delivered, delayed, lost or
altered on purpose.

Written against the survivors of ``make mutation`` in ``evtele/nodes/robot_node.py``
(docs/MUTATION.md): ``RobotNode._on_estimate_receipt`` (which estimates a receipt
confirms, the digest check, the desync it opens and closes, what the robot repeats).
"""

from __future__ import annotations

from collections.abc import Callable

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.wire import Message, MsgType, ReceiptMsg, ReceiptStatus

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def _is_est_receipt(m: Message) -> bool:
    return isinstance(m, ReceiptMsg) and m.acked == MsgType.ESTIMATE


class _Loop:
    """The episode's order of events for robot and operator, with the messages passed by
    hand: ``to_robot(k, msgs)`` may drop, delay or alter what the operator sends."""

    def __init__(self, link: LinkSettings | None = None, **over) -> None:
        task = load_task(TASK).with_overrides(duration_s=1.0, **over)
        self.setup = build_setup(task, 0, link=link)
        self.rn, self.op = self.setup.robot, self.setup.operator
        self.k = 0
        self.to_op: list[Message] = []
        self.to_rn: list[Message] = []
        self.robot_sent: list[tuple[int, Message]] = []

    def step(self, to_robot: Callable[[int, list[Message]], list[Message]] | None = None):
        k, s, rn, op = self.k, self.setup, self.rn, self.op
        y = s.plant.measure(k)
        sensed = rn.sense(k, y, [])
        self.robot_sent += [(k, m) for m in sensed.outbox]
        ost = op.step(k, [*self.to_op, *sensed.outbox], decide=k % s.replan_every == 0)
        self.to_op = []
        msgs = [*self.to_rn, *ost.outbox]
        self.to_rn = []
        if to_robot is not None:
            msgs = to_robot(k, msgs)
        back = rn.receive(k, msgs)
        self.robot_sent += [(k, m) for m in back]
        self.to_op += list(back)
        u = rn.applied_input(k)
        rn.propagate(u)
        s.plant.advance(k, u)
        self.k += 1
        return sensed, ost

    def run(self, n: int, to_robot=None) -> None:
        for _ in range(n):
            self.step(to_robot)


def _hold_receipts(held: list):
    """Keep every estimate receipt from the robot (into ``held``); pass the rest."""

    def f(k, msgs):
        held.extend(m for m in msgs if _is_est_receipt(m))
        return [m for m in msgs if not _is_est_receipt(m)]

    return f


def test_a_receipt_confirms_its_estimate_and_every_earlier_one():
    loop = _Loop(delta_est=0.0)  # every step sends an estimate
    held: list = []
    loop.run(4, _hold_receipts(held))
    rn = loop.rn
    assert rn.estimate_in_flight and [m.step for m in held] == [0, 1, 2, 3]
    assert rn.counters.receipts == 0
    loop.step(lambda k, msgs: [held[2], *msgs])  # 2 confirms 0, 1 and 2, not 3 or 4
    assert rn.counters.receipts == 1 + 1  # the held one, and step 4's own
    assert not rn.estimate_in_flight and not rn.in_desync
    assert rn.counters.rejected == {}
    # a receipt for an estimate confirmed already: unexpected, counted, nothing else
    loop.step(lambda k, msgs: [held[1], *msgs])
    assert rn.counters.rejected == {"unexpected_receipt": 1}
    assert rn.counters.receipts == 3 and rn.counters.desyncs_detected == 0


def test_an_older_receipt_leaves_the_newer_estimates_unconfirmed():
    loop = _Loop(delta_est=0.0)
    held: list = []
    loop.run(4, _hold_receipts(held))
    rn = loop.rn
    loop.step(lambda k, msgs: [held[1]])  # only 1's receipt: 2, 3 and 4 still in flight
    assert rn.counters.receipts == 1 and rn.estimate_in_flight
    loop.step(lambda k, msgs: [held[3]])  # 3: 4 and 5 still in flight
    assert rn.counters.receipts == 2 and rn.estimate_in_flight
    assert not rn.in_desync and rn.counters.desyncs_detected == 0


def _altered(receipt: ReceiptMsg) -> ReceiptMsg:
    return ReceiptMsg(
        receipt.acked, receipt.step, receipt.at, receipt.status, receipt.ref ^ 1, receipt.cover
    )


def _alter_at(*steps):
    """Alter the digest of the estimate receipts sent at these steps."""

    def f(k, msgs):
        return [_altered(m) if _is_est_receipt(m) and k in steps else m for m in msgs]

    return f


def test_a_receipt_whose_digest_disagrees_opens_a_desync_that_an_agreeing_one_closes():
    """The operator's digest at ``at`` differs from the robot's rebuild: a desync from
    ``at`` on; the next receipt that agrees ends it, at its step."""
    loop = _Loop(delta_est=0.0)
    loop.run(2)
    rn = loop.rn
    assert rn.counters.receipts == 2 and not rn.in_desync
    loop.step(_alter_at(2))
    assert rn.in_desync and rn.counters.desyncs_detected == 1 and not rn.desync_events
    assert rn.counters.receipts == 3  # a receipt all the same
    loop.step()
    assert not rn.in_desync
    assert [(e.side, e.start, e.end) for e in rn.desync_events] == [("robot", 2, 3)]
    loop.run(2)
    assert len(rn.desync_events) == 1 and rn.counters.desyncs_detected == 1


def test_a_second_disagreement_during_a_desync_is_the_same_desync():
    loop = _Loop(delta_est=0.0)
    loop.run(2)
    rn = loop.rn

    def alter_all(k, msgs):
        return [_altered(m) if _is_est_receipt(m) else m for m in msgs]

    loop.run(3, alter_all)  # steps 2, 3, 4
    assert rn.in_desync and rn.counters.desyncs_detected == 1
    loop.run(1)
    assert not rn.in_desync and [(e.start, e.end) for e in rn.desync_events] == [(2, 5)]


def test_on_a_desync_the_robot_repeats_the_policy_receipts_since_the_estimate():
    """On a segmented link: a disagreeing receipt makes the robot repeat its receipt of
    every segment that took effect since the estimate the operator adopted."""
    link = LinkSettings("timed", latency_s=0.0, segment_steps=10)
    loop = _Loop(link, delta_est=0.0)
    loop.run(60)  # the first segments take effect
    rn = loop.rn
    in_force = [s for s in rn.timeline.segments if s.k_sw <= loop.k]
    assert len(in_force) >= 2
    n_before = len(loop.robot_sent)

    def alter(k, msgs):
        return [_altered(m) if _is_est_receipt(m) else m for m in msgs]

    loop.step(alter)
    assert rn.in_desync
    repeated = [
        m
        for _, m in loop.robot_sent[n_before:]
        if isinstance(m, ReceiptMsg) and m.acked == MsgType.POLICY
    ]
    est_step = loop.k - 1  # delta_est = 0: the receipt was of this step's estimate
    want = {(s.origin, s.k0) for s in rn.timeline.segments if s.k_sw >= est_step}
    assert len(want) >= 2
    assert sorted((m.ref, m.step) for m in repeated) == sorted(want)
    assert all(m.status in (ReceiptStatus.ADOPTED, ReceiptStatus.LATE) for m in repeated)
    # what an agreeing receipt does not do
    n_before = len(loop.robot_sent)
    loop.step()
    assert not [m for _, m in loop.robot_sent[n_before:] if isinstance(m, ReceiptMsg)]
