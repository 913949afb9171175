"""The transport's authentication of what arrives (``Transport._verify``), on the memory
transport with a key: a genuine message is taken, and everything else is refused before
it is parsed and counted under its reason: too short to carry a trailer, a kind this side
does not receive, a kind it does receive with a wrong MAC.

Written against the survivors of ``make mutation`` in ``evtele/transport/base.py``
(docs/MUTATION.md): no episode, no bus.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.security.keys import write_key_file
from evtele.security.secoc import TRAILER_BYTES
from evtele.security.session import LinkSecurity
from evtele.transport import create_transport
from evtele.wire import AckMsg, EstimateMsg, MsgType, PolicyMsg


@pytest.fixture
def secured(tmp_path):
    key = write_key_file(tmp_path / "link.key")
    t = create_transport("memory", fd=True)
    security = LinkSecurity.from_key_file(key, state_dir=tmp_path)  # both sides
    t.set_security(security)
    yield t
    t.close()
    security.close()


def _est() -> EstimateMsg:
    return EstimateMsg(3, np.arange(4.0), np.eye(4))


def test_a_genuine_message_is_taken_in_each_direction(secured):
    robot, operator = secured.endpoint("robot"), secured.endpoint("operator")
    robot.send(_est())
    assert operator.receive() == [_est()]
    pol = PolicyMsg(4, np.ones((2, 1, 4)), np.zeros((2, 1)))
    operator.send(pol)
    assert robot.receive() == [pol]
    assert secured.rejections.total == 0


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (bytes([1, MsgType.ESTIMATE]) + bytes(TRAILER_BYTES - 1), "malformed"),  # no room
        (bytes([1, 0x7F]) + bytes(TRAILER_BYTES), "auth_failed"),  # one byte more: no kind
        (bytes([1, MsgType.POLICY]) + bytes(40), "auth_failed"),  # the operator sends those
        (bytes([1, MsgType.ESTIMATE]) + bytes(80), None),  # its kind, a MAC of zeros
    ],
    ids=["short", "unknown-kind", "kind-it-sends", "bad-mac"],
)
def test_what_is_not_genuine_is_refused_and_counted_under_its_reason(secured, data, reason):
    operator = secured.endpoint("operator")
    assert len(data) == 2 + TRAILER_BYTES - 1 or len(data) > TRAILER_BYTES + 1
    secured.inject("operator", data)
    assert operator.receive() == []
    counts = secured.rejections.by_reason()
    assert sum(counts.values()) == 1, counts
    if reason is not None:
        assert counts == {reason: 1}


def test_an_ack_for_the_other_direction_or_for_nothing_is_refused_for_that():
    t = create_transport("memory")
    codec = t.codec
    t.inject("robot", codec.encode(AckMsg(MsgType.POLICY, 1)), ack=True)  # robots send estimates
    assert t.rejections.by_reason() == {"wrong_type": 1}
    t.inject("robot", codec.encode(AckMsg(MsgType.ESTIMATE, 9)), ack=True)  # none was sent
    assert t.rejections.by_reason() == {"wrong_type": 1, "unexpected_ack": 1}
    t.close()
