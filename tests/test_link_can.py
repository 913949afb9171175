"""A hostile participant on the real (virtual) CAN bus costs messages, never the episode.

A third bus object joins the episode's channel and either answers every first
frame with flow control "overflow" (which kills that transfer at its sender),
or sends first frames that never finish at 10 per second (which keep a
receiver waiting for frames that never come). The episode must complete, say
what happened, and keep its guarantees at settled steps.
"""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import load_task
from evtele.transport import ids
from evtele.transport.link import LinkSettings

_FC_OF = {
    ids.EST_DATA: ids.EST_FC,
    ids.CTRL_DATA: ids.CTRL_FC,
    ids.EST_RCPT: ids.EST_RCPT_FC,
    ids.CTRL_RCPT: ids.CTRL_RCPT_FC,
}


class _Hostile(threading.Thread):
    def __init__(self, channel: str, mode: str) -> None:
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.mode = mode
        self.stop = threading.Event()
        self.sent = 0

    def _send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        self.sent += 1

    def run(self) -> None:
        next_ff = time.monotonic()
        while not self.stop.is_set():
            msg = self.bus.recv(timeout=0.005)
            if self.mode == "overflow" and msg is not None and msg.arbitration_id in _FC_OF:
                if msg.data and msg.data[0] >> 4 == 1:  # a first frame: refuse it
                    self._send(_FC_OF[msg.arbitration_id], bytes([0x32, 0, 0, 0xCC] + [0xCC] * 4))
            if self.mode == "unfinished" and time.monotonic() >= next_ff:
                next_ff += 0.1  # 10 first frames a second, never followed by the rest
                can_id = ids.EST_DATA if self.sent % 2 else ids.CTRL_DATA
                self._send(can_id, bytes([0x10, 0x40, 2, 1, 0, 0, 0, 4]))

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=2)
        self.bus.shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["overflow", "unfinished"])
def test_a_hostile_participant_costs_messages_but_never_the_episode(mode):
    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml").with_overrides(
        duration_s=2.0, delta_est=1.0
    )
    channel = f"hostile-{uuid.uuid4().hex[:6]}"
    hostile = _Hostile(channel, mode)
    hostile.start()
    t0 = time.monotonic()
    try:
        res = run_episode(
            task,
            0,
            transport="can",
            transport_options={"interface": "virtual", "channel": channel, "fd": True},
            link=LinkSettings("timed"),
        )
    finally:
        hostile.close()
    wall = time.monotonic() - t0
    s = res.summary
    assert hostile.sent > 0
    by_reason = s["rejected_by_reason"]
    if mode == "overflow":
        # transfers killed at their sender: the model delivered them, the bus did not
        assert s["messages_lost"] > 0
    else:
        assert any(r.startswith("isotp_") for r in by_reason), by_reason
    assert s["fact1_settled_ok"] and s["fact2_ok"] and s["predictors_agree"]
    assert s["n_est"] > 0 and s["n_ctrl"] >= 1
    assert wall < 120  # sync gives up on killed transfers at once, not after a timeout
