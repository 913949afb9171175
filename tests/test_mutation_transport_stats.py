"""The transport's summary of an exchange, kind by kind: estimates, policies and receipts
each counted as messages and as payload bytes on their own side, under the summary.json
keys, with the float format and the source of the bus times.

Written against the survivors of ``make mutation`` in ``evtele/transport/base.py``
(docs/MUTATION.md): the memory transport, no episode.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.transport import create_transport
from evtele.wire import EstimateMsg, MsgType, PolicyMsg, ReceiptMsg, ReceiptStatus


@pytest.mark.parametrize("float_format", ["float32", "float64"])
def test_each_kind_is_counted_as_messages_and_payload_on_its_own(float_format):
    t = create_transport("memory", float_format=float_format)
    est = EstimateMsg(0, np.zeros(4), np.eye(4))
    pol = PolicyMsg(1, np.zeros((3, 2, 4)), np.zeros((3, 2)))
    rec = ReceiptMsg(MsgType.POLICY, 1, 1, ReceiptStatus.ADOPTED, 0)
    robot, operator = t.endpoint("robot"), t.endpoint("operator")
    robot.send(est)
    robot.send(est)
    operator.send(pol)
    robot.send(rec)
    s = t.stats(1.0)
    assert s["float_format"] == float_format
    assert (s["messages_est"], s["messages_ctrl"], s["messages_receipt"]) == (2, 1, 1)
    assert s["payload_bytes_est"] == 2 * t.wire_size(est)
    assert s["payload_bytes_ctrl"] == t.wire_size(pol)
    assert t.wire_size(est) != t.wire_size(pol) != t.wire_size(rec)
    assert s["bus_time_source"] == t.bus_time_source
    assert isinstance(s["bus_time_source"], str) and s["bus_time_source"]


@pytest.mark.parametrize("fd", [False, True])
def test_the_summary_names_the_bus_it_modelled(fd):
    t = create_transport("memory", fd=fd)
    timing = t.link_model.timing
    s = t.stats(2.0)
    assert (s["transport"], s["fd"], s["episode_duration_s"]) == ("memory", fd, 2.0)
    assert s["bitrate"] == timing.bitrate > 0 and s["acks"] is t.acks
    assert s["data_bitrate"] == (timing.data_bitrate if fd else None)
