"""What the robot does with the policies it is sent (``RobotNode._on_policy``, eq. 15 and
PROTOCOL.md sections 6-6a): the receipt of each (adopted, late, refused, repeated), its
counters, the cover of a cumulative receipt, the watchdog it feeds, and an open desync
closed at the end of an episode.

The robot is that of a 1 s episode of the arm; policies are handed to ``receive`` at
chosen steps. Written against the survivors of ``make mutation`` in
``evtele/nodes/robot_node.py`` (docs/MUTATION.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control.safe import Watchdog
from evtele.nodes.base import DesyncEvent
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.wire import MsgType, PolicyMsg, ReceiptMsg, ReceiptStatus

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
ADOPTED, LATE, REFUSED = ReceiptStatus.ADOPTED, ReceiptStatus.LATE, ReceiptStatus.REFUSED


@pytest.fixture
def setup():
    # delta_est = 0: the robot sends an estimate at every step
    return build_setup(load_task(TASK).with_overrides(duration_s=1.0, delta_est=0.0), 0)


def _seg(k0: int, M: int, origin: int = 0, r: float = 0.0, F: float = 0.0) -> PolicyMsg:
    return PolicyMsg(k0, np.full((M, 2, 4), F), np.full((M, 2), r), origin)


def _receipts(out) -> list[tuple]:
    return [(m.step, m.at, m.status, m.ref, m.cover) for m in out if isinstance(m, ReceiptMsg)]


def test_receipts_say_adopted_late_or_refused_and_a_repeat_gets_the_same_receipt(setup):
    rn = setup.robot
    c = rn.counters
    assert _receipts(rn.receive(0, [_seg(0, 5)])) == [(0, 0, ADOPTED, 0, 0)]
    assert _receipts(rn.receive(6, [_seg(5, 5)])) == [(5, 6, LATE, 0, 0)]  # cover 0: late
    assert _receipts(rn.receive(7, [_seg(6, 1, origin=6)])) == [(6, 7, LATE, 6, 0)]  # 1 step
    assert _receipts(rn.receive(8, [_seg(6, 2, origin=1)])) == [(6, 8, REFUSED, 1, 0)]  # 6..7
    assert _receipts(rn.receive(9, [_seg(4, 5, origin=2)])) == [(4, 9, REFUSED, 2, 0)]  # 4..8
    assert (c.received, c.late_policies, c.expired_policies) == (3, 2, 2)
    # repeats (the operator missed a receipt): the same receipt again, nothing counted twice
    assert _receipts(rn.receive(10, [_seg(5, 5)])) == [(5, 6, LATE, 0, 0)]
    assert _receipts(rn.receive(10, [_seg(6, 2, origin=1)])) == [(6, 8, REFUSED, 1, 0)]
    assert _receipts(rn.receive(11, [_seg(6, 2, origin=1)])) == [(6, 8, REFUSED, 1, 0)]
    assert _receipts(rn.receive(11, [_seg(6, 1, origin=6)])) == [(6, 7, LATE, 6, 0)]
    assert (c.received, c.late_policies, c.expired_policies) == (3, 2, 2)
    assert c.rejected == {"duplicate": 1}  # the one-step policy, repeated
    # a malformed policy whose steps are past: rejected for its reason, no receipt
    bad = PolicyMsg(0, np.zeros((3, 2, 3)), np.zeros((3, 2)), 3)
    assert _receipts(rn.receive(12, [bad])) == []
    assert c.rejected == {"duplicate": 1, "wrong_dimension": 1} and c.expired_policies == 2


def test_a_policy_outside_the_plausibility_limits_is_refused_without_a_receipt(setup):
    rn = setup.robot
    assert rn.limits is not None
    huge = _seg(0, 5, F=1e9)
    assert _receipts(rn.receive(0, [huge])) == []
    assert rn.counters.rejected == {"implausible": 1} and rn.timeline.policy_at(0) is None


def test_the_applied_input_stays_within_the_robots_torque_limits(setup):
    rn = setup.robot
    rn.limits = None  # offsets past the plausible ones
    rn.receive(0, [_seg(0, 5, r=1e6), _seg(5, 5, r=-1e6, origin=1)])
    np.testing.assert_array_equal(rn.applied_input(0), rn.u_max)
    np.testing.assert_array_equal(rn.applied_input(5), rn.u_min)
    assert np.all(np.isfinite(rn.u_max)) and np.all(rn.u_max > 0)


def test_a_receipt_covers_the_adjoining_segments_that_took_effect_on_time(setup):
    rn = setup.robot
    rn.limits = None  # segments far ahead: the plausibility limits would refuse them
    rn.receive(0, [_seg(0, 1)])
    rn.receive(0, [_seg(1, 0xFFFF)])  # 1 .. 65535
    (rc,) = _receipts(rn.receive(0, [_seg(0x10000, 1)]))
    # segment 1 adjoins and took effect on time (65535 steps back: within the 16-bit
    # cover); segment 0 as well, but 65536 steps back does not fit
    assert rc == (0x10000, 0x10000, ADOPTED, 0, 0xFFFF)
    rn.receive(0, [_seg(0x10001, 3, origin=4)])
    (rc,) = _receipts(rn.receive(0, [_seg(0x10004, 2, origin=4)]))
    assert rc[4] == 3  # only its own origin's segments count


def test_every_valid_policy_feeds_the_watchdog(setup):
    rn = setup.robot
    rn.watchdog = Watchdog(setup.link.ts_s, silence_s=0.05)  # 5 steps of silence
    for k in range(0, 30, 3):  # a policy every 3 steps
        rn.receive(k, [_seg(k, 3, origin=k)])
        rn.applied_input(k)
        assert rn.watchdog_reason is None, k
    assert rn.watchdog.last_heard == 27


def test_an_open_desync_is_closed_unresolved_at_the_end_and_only_once(setup):
    rn = setup.robot
    st = rn.sense(0, setup.plant.measure(0), [])
    assert st.gamma and isinstance(st.d_trigger, float) and st.d_trigger > 0
    assert rn.counters.sent == 1 and rn.counters.retransmissions == 0
    wrong = ReceiptMsg(MsgType.ESTIMATE, 0, 0, ADOPTED, 12345)
    rn.receive(0, [wrong])
    assert rn.in_desync
    rn.close_events(40)
    rn.close_events(41)
    assert rn.desync_events == [DesyncEvent("robot", 0, 40, False)]
    assert not rn.in_desync


def test_the_robot_counts_what_it_sends_and_which_are_retransmissions(setup):
    """delta_est = 0: an estimate at every step; without receipts each after the first is
    sent while an earlier one is unconfirmed (a retransmission)."""
    rn = setup.robot
    flags = []
    for k in range(6):
        st = rn.sense(k, setup.plant.measure(k), [])
        assert st.gamma and len(st.outbox) == 1
        flags.append(st.retransmission)
        rn.propagate(rn.applied_input(k))
    assert flags == [False] + [True] * 5
    assert rn.counters.sent == 6 and rn.counters.retransmissions == 5
    quiet = build_setup(load_task(TASK).with_overrides(duration_s=1.0, delta_est=1e9), 0)
    st = quiet.robot.sense(0, quiet.plant.measure(0), [])
    assert not st.gamma and not st.retransmission and st.outbox == ()
    assert quiet.robot.counters.sent == 0


def test_without_a_policy_the_watchdog_applies_the_safe_action_and_says_why(setup):
    rn = setup.robot
    assert rn.watchdog is not None and rn.safe_action is not None
    u = rn.applied_input(0)  # nothing received yet
    assert rn.watchdog_reason == "no_policy"
    np.testing.assert_array_equal(u, rn.safe_action(rn.p_hat.mean))
    rn.receive(0, [_seg(0, 5, r=0.5)])
    u = rn.applied_input(1)
    assert rn.watchdog_reason is None
    np.testing.assert_allclose(u, 0.5)  # F = 0: the policy's offset
    rn.applied_input(7)  # past its last step (no gap on the ideal link)
    assert rn.watchdog_reason == "policy_ended"
    rn.watchdog = None  # without a watchdog no step is the safe action's
    rn.applied_input(8)
    assert rn.watchdog_reason is None
