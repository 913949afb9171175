"""The transport's own accounting and its authentication switch, on the memory transport:
an idle transport counts nothing, one estimate counts its frames (the link model's) on the
estimate side only; with a key, every message grows by the MAC trailer and classic CAN
turns the link-layer acks off (an authenticated ack does not fit one classic frame).

Written against the survivors of ``make mutation`` in ``evtele/transport/base.py``
(docs/MUTATION.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.security.keys import write_key_file
from evtele.security.session import LinkSecurity
from evtele.transport import create_transport
from evtele.wire import EstimateMsg


def _est() -> EstimateMsg:
    return EstimateMsg(0, np.zeros(4), np.eye(4))


def test_an_idle_transport_counts_nothing_and_one_estimate_counts_on_its_side():
    t = create_transport("memory")
    s = t.stats(1.0)
    for key in ("frames_est", "frames_ctrl", "frames_other", "messages_est"):
        assert s[key] == 0, key
    for key in ("bus_time_est_s", "bus_time_ctrl_s", "bus_time_other_s", "bus_load"):
        assert s[key] == 0.0, key
    t.endpoint("robot").send(_est())
    s = t.stats(1.0)
    n = t.wire_size(_est())
    assert s["frames_est"] == t.link_model.profile.frame_count(n) + 1  # and the operator's ack
    assert (s["frames_ctrl"], s["frames_other"], s["bus_time_other_s"]) == (0, 0, 0.0)
    assert s["messages_est"] == 1 and s["bus_time_est_s"] > 0


@pytest.fixture
def security(tmp_path):
    key = write_key_file(tmp_path / "link.key")
    return LinkSecurity.from_key_file(key, state_dir=tmp_path, sides=())


@pytest.mark.parametrize(("fd", "acks_after"), [(False, False), (True, True)])
def test_a_key_adds_its_trailer_and_turns_off_the_acks_only_on_classic_can(
    security, fd, acks_after
):
    t = create_transport("memory", fd=fd)
    plain = t.wire_size(_est())
    assert plain == t.codec.encoded_size(_est()) and t.link_model.acks
    t.set_security(security)
    assert t.security is security and t.auth_overhead == security.overhead_bytes > 0
    assert t.wire_size(_est()) == plain + security.overhead_bytes
    assert t.link_model.acks is acks_after and t.acks is acks_after
    off = create_transport("memory", fd=fd, acks=False)
    off.set_security(security)
    assert off.link_model.acks is False


def test_no_key_changes_nothing():
    t = create_transport("memory")
    t.set_security(None)
    assert t.security is None and t.link_model.acks and t.auth_overhead == 0
