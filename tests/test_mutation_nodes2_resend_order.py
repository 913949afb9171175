"""The order of the operator's retransmissions within one step, on a segmented timed link
whose receipts never come: the segments in force or about to be (``k0 <= k +
receipt_timeout``) first, then the one segment whose steps are all past, then the
segments further ahead (``OperatorNode._resend_due``'s docstring). The order decides
which go when more are due than the cap of a step.

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(docs/MUTATION.md, "nodes2, second pass"). The arm for 1 s (100 steps), 2-step segments,
the memory transport.
"""

from __future__ import annotations

from itertools import pairwise

import pytest

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.wire import PolicyMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


@pytest.fixture(scope="module")
def kinds_per_step() -> dict[int, list[str]]:
    """Each step's policy messages as kinds: "soon", "past" or "ahead"."""
    task = load_task(TASK).with_overrides(duration_s=1.0)
    link = LinkSettings("timed", latency_s=0.02, segment_steps=2)
    op = build_setup(task, 0, link=link).operator
    T = op.receipt_timeout
    op.step(0, (), decide=True)
    kinds = {}
    for k in range(1, 90):
        msgs = [m for m in op.step(k).outbox if isinstance(m, PolicyMsg)]
        kinds[k] = [
            "past"
            if m.horizon > 1 and m.k0 + m.horizon <= k
            else ("soon" if m.k0 <= k + T else "ahead")
            for m in msgs
        ]
    return kinds


def test_segments_due_soon_go_before_a_past_one_and_those_ahead_after_it(kinds_per_step):
    rank = {"soon": 0, "past": 1, "ahead": 2}
    for k, kinds in kinds_per_step.items():
        assert [rank[x] for x in kinds] == sorted(rank[x] for x in kinds), (k, kinds)
    # both boundaries exercised: a segment that starts exactly receipt_timeout steps
    # ahead counts as soon, and a past one is followed by segments further ahead
    pairs = {(a, b) for kinds in kinds_per_step.values() for a, b in pairwise(kinds)}
    assert ("soon", "past") in pairs
    assert ("past", "ahead") in pairs
