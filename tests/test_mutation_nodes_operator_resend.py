"""The operator's retransmissions of short segments on a segmented timed link whose
receipts never come: at most one segment whose steps are all past goes again per step
(its receipt only settles the record), and a one-step segment is never past (the robot
holds it as long as nothing newer is in force, so it never refuses it as expired).

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(``_resend_due``'s rule of what is past; docs/MUTATION.md, "Nodes and divergences, this
round"). The arm for 1 s (100 steps), the memory transport.
"""

from __future__ import annotations

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.wire import PolicyMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def _resends(S: int, n_steps: int = 130):
    task = load_task(TASK).with_overrides(duration_s=1.0)
    op = build_setup(task, 0, link=LinkSettings("timed", latency_s=0.02, segment_steps=S)).operator
    st = op.step(0, (), decide=True)
    segs = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert segs and all(m.horizon == S for m in segs[:-1])
    out = {}
    for k in range(1, n_steps):
        out[k] = [m for m in op.step(k).outbox if isinstance(m, PolicyMsg)]
    return op, out


def test_at_most_one_past_segment_goes_again_per_step():
    op, out = _resends(2)
    past_per_step = {
        k: [m.k0 for m in ms if m.horizon > 1 and m.k0 + m.horizon <= k] for k, ms in out.items()
    }
    assert max(len(v) for v in past_per_step.values()) == 1
    assert sum(len(v) for v in past_per_step.values()) > 10  # the rule, exercised often


def test_one_step_segments_are_never_past():
    """Segments of one step: each is in force until the next takes over, so every one that
    is due goes again, up to the cap of a step, not one past segment per step."""
    op, out = _resends(1, n_steps=90)
    assert max(len(ms) for ms in out.values()) == op.max_resends_per_step
    late = {k: [m for m in ms if m.k0 + m.horizon <= k] for k, ms in out.items()}
    assert max(len(v) for v in late.values()) >= 2  # several a step whose step is past
