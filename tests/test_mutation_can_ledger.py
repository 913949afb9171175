"""The transport base's bookkeeping without a bus (docs/MUTATION.md, "can, final round").

Direct calls on the memory transport and on :class:`SeqWindow`: the boundary of the
16-bit serial-number arithmetic, the size limit, what each send record says, a
delivered message whose ack was lost, and the reason a bad MAC is counted under.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.errors import TransportError
from evtele.security.keys import write_key_file
from evtele.security.secoc import REJECT_REASONS, TRAILER_BYTES
from evtele.security.session import LinkSecurity
from evtele.transport import create_transport
from evtele.transport.base import SeqWindow
from evtele.wire import EstimateMsg, MsgType, PolicyMsg


def _estimate(step: int = 0) -> EstimateMsg:
    return EstimateMsg(step, np.arange(4.0), np.eye(4))


@pytest.mark.parametrize("newest", [0, 0x7FFF, 0xFFFF])
def test_half_the_sequence_space_ahead_is_behind(newest):
    # ahead by 1 .. 32767 is new; ahead by 32768 is as far behind: stale
    window = SeqWindow()
    assert window.check(newest) is None
    assert window.check((newest + 0x8000) & 0xFFFF) == "stale"
    assert window.check((newest + 0x7FFF) & 0xFFFF) is None  # the furthest ahead that is new


def test_a_message_of_exactly_max_message_bytes_is_sent():
    size = create_transport("memory").codec.encoded_size(_estimate())
    with create_transport("memory", max_message_bytes=size) as link:
        assert link.endpoint("robot").send(_estimate()) == _estimate()
        assert link.endpoint("operator").receive() == [_estimate()]
    with (
        create_transport("memory", max_message_bytes=size - 1) as link,
        pytest.raises(TransportError, match=f"{size} bytes"),
    ):
        link.endpoint("robot").send(_estimate())


def test_each_send_record_carries_the_step_of_its_message():
    with create_transport("memory") as link:
        link.endpoint("robot").send(_estimate(step=17))
        link.endpoint("operator").send(PolicyMsg(23, np.zeros((3, 1, 4)), np.zeros((3, 1))))
        records = link.records
    assert [(r.what, r.step) for r in records] == [("estimate", 17), ("policy", 23)]


def test_a_delivered_message_whose_ack_is_lost_is_counted_as_ack_lost(monkeypatch):
    with create_transport("memory") as link:
        operator = link.endpoint("operator")
        monkeypatch.setattr(operator, "_transmit_ack", lambda data: None)  # the ack vanishes
        link.endpoint("robot").send(_estimate())
        link.sync()
        assert operator.receive() == [_estimate()]  # delivered, only its ack is missing
        assert link.stats()["rejected_by_reason"] == {"ack_lost": 1}
        link.sync()  # forgotten: not counted again
        assert link.rejections.by_reason() == {"ack_lost": 1}


def test_a_wrong_mac_is_counted_under_its_reason(tmp_path):
    key = write_key_file(tmp_path / "link.key")
    security = LinkSecurity.from_key_file(key, state_dir=tmp_path)
    with create_transport("memory", fd=True) as link:
        link.set_security(security)
        genuine = link._protect("robot", link.codec.encode(_estimate(), 0))
        forged = genuine[:-1] + bytes([genuine[-1] ^ 0x01])  # the last byte of its MAC
        assert len(forged) > TRAILER_BYTES and forged[1] == MsgType.ESTIMATE
        link.inject("operator", forged)
        counts = link.rejections.by_reason()
    security.close()
    assert link.endpoint("operator").receive() == []
    (reason,) = counts
    assert counts[reason] == 1 and reason in REJECT_REASONS
