"""The operator's retransmissions (``OperatorNode._resend_due``) on a segmented timed link
whose receipts never come: every segment goes again, as the same message, on the rule of
its docstring -- a segment in force, about to be, or all past every ``receipt_timeout``
steps; one further ahead backing off (2, 3, ... 8 timeouts) but never into its own steps;
at most ``max_resends_per_step`` a step, each counted as a retransmission.

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(docs/MUTATION.md). The arm for 3 s (300 steps, 27 segments), the memory transport.
"""

from __future__ import annotations

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.wire import PolicyMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def test_unconfirmed_segments_go_again_every_timeout_or_back_off_when_far():
    task = load_task(TASK).with_overrides(duration_s=3.0)
    op = build_setup(task, 0, link=LinkSettings("timed", latency_s=0.02, segment_steps=10)).operator
    T = op.receipt_timeout
    st = op.step(0, (), decide=True)
    segs = {m.k0: m for m in st.outbox if isinstance(m, PolicyMsg)}
    assert len(segs) > 20 and op.counters.retransmissions == 0
    sends: dict[int, list[int]] = {k0: [] for k0 in segs}
    for k in range(1, 300):
        out = [m for m in op.step(k).outbox if isinstance(m, PolicyMsg)]
        assert len(out) <= op.max_resends_per_step
        past_now = [m for m in out if m.horizon > 1 and m.k0 + m.horizon <= k]
        assert len(past_now) <= 1  # at most one segment whose steps are all past, per step
        for m in out:
            assert m is segs[m.k0]  # the same segment, not a new one
            sends[m.k0].append(k)
    checked = {"urgent": 0, "far": 0, "capped": 0}
    for k0, ks in sends.items():
        h = segs[k0].horizon
        assert ks, k0  # every segment went again
        for n, (a, b) in enumerate(zip(ks, ks[1:], strict=False), start=1):
            urgent = k0 <= a + T or (h > 1 and k0 + h <= a)
            backoff = T * min(8, 1 + n)
            want = T if urgent else min(backoff, max(1, k0 - T - a))
            assert b - a == want, (k0, n, a, b)
            checked["urgent" if urgent else "capped" if want < backoff else "far"] += 1
    assert min(checked.values()) > 0, checked  # each branch of the rule was seen
    assert max(len(ks) for ks in sends.values()) > 8  # past the largest backoff
    assert op.counters.retransmissions == sum(len(ks) for ks in sends.values())
