"""Decisions of the CAN transport that `make mutation` found unpinned (docs/MUTATION.md).

Runs a CAN bus (python-can's virtual interface), so under ``make mutation`` these run
only for the mutants of ``evtele/transport/`` (tests/conftest.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.transport import create_transport
from evtele.transport.canlog import read_can_log
from evtele.wire import EstimateMsg


def _estimate(step: int) -> EstimateMsg:
    return EstimateMsg(step, np.arange(4.0) + step, np.eye(4))


def test_write_artifacts_copies_the_whole_log_into_a_new_folder(tmp_path):
    sent = [_estimate(k) for k in range(3)]
    with create_transport("can") as link:
        for msg in sent:
            link.endpoint("robot").send(msg)
        link.sync(timeout_s=10)
        out = tmp_path / "a" / "b"  # parents that do not exist yet
        assert link.write_artifacts(out) == [out / "can.log"]
        assert read_can_log(out / "can.log") == sent  # flushed before it was copied
        assert link.write_artifacts(out) == [out / "can.log"]  # again, into the same folder
    assert sorted(p.name for p in out.iterdir()) == ["can.log"]


def test_write_artifacts_leaves_a_live_log_where_it_is(tmp_path):
    live = tmp_path / "live" / "can.log"
    with create_transport("can", log_path=live) as link:
        link.endpoint("robot").send(_estimate(0))
        link.sync(timeout_s=10)
        assert link.write_artifacts(live.parent) == [live]  # not copied onto itself
        assert read_can_log(live) == [_estimate(0)]


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_sync_returns_once_a_multi_frame_message_is_through(fd):
    with create_transport("can", fd=fd) as link:
        big = EstimateMsg(7, np.arange(12.0), np.eye(12))
        link.endpoint("robot").send(big)
        link.sync(timeout_s=10)
        assert link.endpoint("operator").receive() == [big]
