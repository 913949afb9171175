"""The timed link's estimate of how long a message takes (``TimedLink.lead_s``), which
the operator's lead time and the robot's retransmission timer rest on, against the bus
it models: a message sent on a quiet lossless bus arrives within the estimate, and the
estimate is its docstring's sum (backlog + the message's frames, 25 % for arbitration,
latency and jitter).

Written against the survivors of ``make mutation`` in ``evtele/transport/link.py``
(docs/MUTATION.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.wire import PolicyMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def _link(**settings):
    task = load_task(TASK).with_overrides(duration_s=1.0)
    return build_setup(task, 0, link=LinkSettings("timed", **settings)).link


def _policy(M: int) -> PolicyMsg:
    return PolicyMsg(k0=0, F=np.full((M, 2, 4), 0.5), r=np.full((M, 2), 0.25))


def _frames_time(link, side, kind, nbytes) -> float:
    timing = link.transport.link_model.timing
    return sum(timing.frame_time_s(n) for _, n, _ in link.frames_of(side, kind, nbytes))


@pytest.mark.parametrize("M", [1, 20])
def test_on_a_quiet_bus_the_lead_is_the_messages_own_frames_with_margin_and_latency(M):
    link = _link(latency_s=0.004, jitter_s=0.001)
    msg = _policy(M)
    n = link.transport.wire_size(msg)
    own = _frames_time(link, "operator", "policy", n)
    assert link.message_time_s(n) == pytest.approx(own, rel=1e-12)
    assert link.lead_s("operator", n, 0.0) == pytest.approx(1.25 * own + 0.005, rel=1e-12)
    # the estimate holds: sent alone at t, the message is there within lead_s
    t0 = 0.0
    link.submit("operator", [msg], t0)
    lead = link.lead_s("operator", 8, t0)  # now the backlog is that message
    assert lead == pytest.approx(1.25 * (own + link.message_time_s(8)) + 0.005, rel=1e-12)
    got, t = [], t0
    while not got and t < 1.0:
        t += 1e-4
        got = link.collect("robot", t)
    assert got and t - t0 <= link.lead_s("robot", n, 10.0)  # robot side: quiet bus
    assert t - t0 >= own + 0.004 - 1e-4  # it cannot be faster than its frames and latency


def test_a_busy_channel_and_a_busy_bus_add_their_remaining_time():
    link = _link(latency_s=0.0, jitter_s=0.0)
    big = _policy(40)
    n = link.transport.wire_size(big)
    own = link.message_time_s(n)
    link.submit("operator", [big], 0.0)
    link.submit("operator", [_policy(39)], 0.0)
    n2 = link.transport.wire_size(_policy(39))
    queued = own + link.message_time_s(n2)
    assert link.lead_s("operator", 8, 0.0) == pytest.approx(
        1.25 * (queued + link.message_time_s(8)), rel=1e-12
    )
    # the robot's channel is empty but shares the bus: halfway through the first transfer
    # its message waits for the frame on the bus, not for the operator's queue
    t = own / 2
    link.collect("robot", t)
    robot_lead = link.lead_s("robot", 8, t)
    assert 1.25 * link.message_time_s(8) < robot_lead  # a frame is on the bus at t
    assert robot_lead <= 1.25 * (link.message_time_s(8) + 0.002)  # at most one frame waits
    op_lead = link.lead_s("operator", 8, t)
    assert op_lead < 1.25 * (queued + link.message_time_s(8))  # part of it is on the bus
    assert op_lead > 1.25 * (queued / 2 + link.message_time_s(8)) - 1e-9
    assert math.isfinite(op_lead)
