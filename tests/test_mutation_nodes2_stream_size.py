"""A segmented policy stream is planned with the bytes its segments take as sent, their
origin included: a link that carries exactly the stream's bytes at once takes the policy
(from the retry margin on), one that carries a byte less cannot deliver it in time.

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(``_plan``'s and ``_wire_size``'s segment size without its origin; docs/MUTATION.md,
"nodes2, second pass"). The arm for 1 s (100 steps), a node built on the callbacks.
"""

from __future__ import annotations

import pytest

from evtele.nodes.operator_node import OperatorNode
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.wire import PolicyMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
S, T = 10, 5


@pytest.fixture(scope="module")
def parts():
    return build_setup(load_task(TASK).with_overrides(duration_s=1.0), 0).operator


def _decide(o: OperatorNode, cap: int):
    op = OperatorNode(
        o.predictor,
        o.controller,
        o.trigger,
        o.p_check,
        u_min=o.u_min,
        u_max=o.u_max,
        receipt_timeout=T,
        segment_steps=S,
        encoded_size=o.encoded_size,
        lead_steps=lambda k, n: 0 if n <= cap else 10**6,
    )
    return op.step(0, decide=True)


def test_the_stream_is_sized_with_each_segments_origin(parts):
    st = _decide(parts, 10**9)  # a link without a size limit: the segments as sent
    segs = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert len(segs) > 2 and all(m.origin == 0 and m.horizon == S for m in segs)
    one = parts.encoded_size(segs[0])
    assert {parts.encoded_size(m) for m in segs} == {one}
    # the plan sizes the whole horizon's segments from the decision step (the lead is the
    # worst of them); those before the retry margin are not sent
    horizon = parts.controller.design(0, parts.p_check.mean).horizon
    assert horizon % S == 0 and len(segs) == horizon // S - 2 * T // S
    stream = one * (horizon // S)
    st = _decide(parts, stream)
    d = st.decision
    assert d is not None and d.gamma and d.k_valid == 2 * T
    sent = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert [(m.k0, parts.encoded_size(m)) for m in sent] == [(m.k0, one) for m in segs]
    d = _decide(parts, stream - 1).decision
    assert d is not None and not d.gamma and d.k_valid == -1 and d.bytes_sent == 0
