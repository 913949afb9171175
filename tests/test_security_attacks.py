"""A third participant on the virtual CAN bus attacks authenticated episodes.

The attacker joins the episode's named virtual channel, records every
genuine frame, and injects: replays of genuine messages from earlier in the
same episode and from another episode; forged messages with a correct CRC
and a wrong or missing MAC; messages that pre-empt the next sequence number
and freshness value; policies with huge gains signed with the wrong key.

Injections between genuine transfers (from the per-step callback, when the
ideal link has delivered everything) must leave the episode's arrays equal
to the clean run's, bit for bit, and none of them may be accepted. Frames
injected into a genuine transfer destroy it: the Facts must still hold and
each destroyed transfer is counted. The tests inject well over 100,000
frames in all (``FRAMES`` records the count).
"""

from __future__ import annotations

import struct
import threading
from collections import Counter
from pathlib import Path

import can
import numpy as np
import pytest

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.security.keys import write_key_file
from evtele.security.secoc import TRAILER_BYTES
from evtele.security.session import LinkSecurity
from evtele.sim.episode import build_setup, run_closed_loop
from evtele.sim.task import NoiseWindow, load_task
from evtele.transport import ids
from evtele.transport.link import LinkSettings
from evtele.transport.segmentation import IsoTpProfile, Reassembler
from evtele.wire import Codec, EstimateMsg, PolicyMsg

FRAMES: Counter[str] = Counter()  # injected frames, per test
PROFILE = IsoTpProfile(fd=False)
CODEC = Codec("float32")
DATA_IDS = {ids.EST_DATA, ids.CTRL_DATA, ids.EST_RCPT, ids.CTRL_RCPT}


def _task():
    t = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    return t.with_overrides(
        duration_s=2.0,
        replan_period_s=0.5,
        delta_est=2.0,
        noise_windows=(NoiseWindow(0.5, 1.5, 50.0, True),),
        # full policies: their replays are the thousands of frames these tests inject
        # (compact ones, the task's default since issue 12, are a few hundred bytes)
        policy_encoding="full",
    )


class Attacker:
    """A node on the named virtual channel: records genuine messages, injects frames."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(
            interface="virtual",
            channel=channel,
            receive_own_messages=False,
            rx_queue_size=0,
            ignore_config=True,
        )
        self._asm = {i: Reassembler() for i in DATA_IDS}
        self.messages: list[tuple[int, bytes]] = []  # (can id, complete payload)
        self.recording = True
        self._lock = threading.Lock()
        self.notifier = can.Notifier(self.bus, [self._on_frame], timeout=0.05)
        self.test = "?"
        self.on_genuine_ff = None  # called with the can id of every genuine first frame

    def _on_frame(self, msg: can.Message) -> None:
        a = self._asm.get(msg.arbitration_id)
        if a is None:
            return
        data = bytes(msg.data)
        if data and data[0] >> 4 == 1 and self.on_genuine_ff is not None:
            self.on_genuine_ff(msg.arbitration_id)
        if not self.recording:
            return
        try:
            payload = a.feed(data)
        except Exception:
            return
        if payload is not None:
            with self._lock:
                self.messages.append((msg.arbitration_id, bytes(payload)))

    def captured(self, can_id: int) -> list[bytes]:
        with self._lock:
            return [p for i, p in self.messages if i == can_id]

    def send_payload(self, can_id: int, payload: bytes) -> int:
        frames = PROFILE.segment(payload)
        for f in frames:
            self.bus.send(can.Message(arbitration_id=can_id, data=f, is_extended_id=False))
        FRAMES[self.test] += len(frames)
        return len(frames)

    def send_frame(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        FRAMES[self.test] += 1

    def close(self) -> None:
        self.notifier.stop(timeout=1.0)
        self.bus.shutdown()


def _episode(task, key: Path, state: Path, channel: str, on_step=None, attacker=None):
    setup = build_setup(
        task,
        seed=3,
        transport="can",
        transport_options={"interface": "virtual", "channel": channel},
        link=LinkSettings(kind="ideal"),
        key_file=key,
        state_dir=state,
    )
    try:
        if on_step is not None:
            res = run_closed_loop(setup, on_step=lambda *a: on_step(setup, *a))
        else:
            res = run_closed_loop(setup)
        setup.transport.wait_quiet(timeout_s=10.0)
        res.summary.update(setup.transport.stats(episode_duration_s=task.duration_s))
    finally:
        setup.transport.close()
        setup.security.close()
    return res


def _forged_estimate(step: int, seq: int, trailer: bytes | None) -> bytes:
    msg = EstimateMsg(step=step, mean=np.array([9.0, -9.0, 1e8, 0.0]), cov=np.eye(4))
    inner = CODEC.encode(msg, seq)  # a correct CRC
    return inner if trailer is None else inner + trailer


def _huge_policy(k0: int, seq: int) -> bytes:
    return CODEC.encode(PolicyMsg(k0=k0, F=np.full((20, 2, 4), 1e30), r=np.zeros((20, 2))), seq)


def _same_arrays(a: dict, b: dict) -> list[str]:
    # NaN equal to NaN where the dtype has one (policy_encoding holds strings)
    return [
        k
        for k in a
        if not np.array_equal(a[k], b[k], equal_nan=np.asarray(a[k]).dtype.kind in "fc")
    ]


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    return write_key_file(d / "pair.key"), write_key_file(d / "attacker.key"), d


@pytest.fixture(scope="module")
def clean_and_attacked(keys):
    """A clean authenticated episode, then the same one under attack between transfers."""
    key, wrong_key, d = keys
    task = _task()
    clean_ch = "evt-clean-1"
    recorder = Attacker(clean_ch)  # only listens: these messages are replayed later
    recorder.test = "record"
    try:
        clean = _episode(task, key, d / "state", clean_ch)
    finally:
        recorder.close()
    other_episode = list(recorder.messages)
    assert other_episode, "the recorder heard no genuine message"

    evil = LinkSecurity.from_key_file(wrong_key, state_dir=d / "evil")
    channel = "evt-attack-1"
    att = Attacker(channel)
    att.test = "between_transfers"
    log: Counter[str] = Counter()

    def inject(setup, k, *_):
        tr = setup.transport
        if k % 5 == 3:
            # 1. replays of genuine messages of this episode (policies: thousands of frames)
            for can_id in (ids.EST_DATA, ids.CTRL_DATA, ids.EST_RCPT, ids.CTRL_RCPT):
                for payload in att.captured(can_id)[-2:]:
                    att.send_payload(can_id, payload)
                    log["replay_same"] += 1
            # 2. replays from the other episode
            for can_id, payload in other_episode[:6]:
                att.send_payload(can_id, payload)
                log["replay_other"] += 1
            # 3. correct CRC, wrong or missing MAC; 4. seq/freshness pre-emption
            seq = int(k) & 0xFFFF
            for trailer in (None, bytes(TRAILER_BYTES), b"\xff" * TRAILER_BYTES):
                att.send_payload(ids.EST_DATA, _forged_estimate(k, seq, trailer))
                log["forged_est"] += 1
            for ahead in (1, 2, 1000):
                fv_low = struct.pack("<I", (k * 7 + ahead) & 0xFFFFFFFF)
                for s in range(seq, seq + 3):
                    payload = _forged_estimate(k, s, fv_low + b"\x5a" * 8)
                    att.send_payload(ids.EST_DATA, payload)
                    log["preempt"] += 1
            # 5. huge gains signed with the wrong key, on every policy identifier
            pol = evil.side("operator").protect(_huge_policy(k, (seq + 1) & 0xFFFF), "policy")
            att.send_payload(ids.CTRL_DATA, pol)
            log["huge_wrong_key"] += 1
            # wait until the robot and operator have read and rejected all of it
            assert tr.wait_quiet(quiet_s=0.03, timeout_s=30.0)

    try:
        attacked = _episode(task, key, d / "state", channel, on_step=inject)
    finally:
        att.close()
        evil.close()
    return clean, attacked, log


def test_injections_between_transfers_change_nothing(clean_and_attacked) -> None:
    clean, attacked, log = clean_and_attacked
    a, c = attacked.summary, clean.summary
    assert _same_arrays(clean.arrays, attacked.arrays) == []
    assert a["fact1_ok"] and a["fact2_ok"]
    # nothing injected was accepted: the receivers accepted exactly what the clean run did
    for key in ("accepted_est", "accepted_ctrl", "n_est", "n_ctrl"):
        assert a[key] == c[key], key
    assert a["accepted_est"] <= a["n_est"] and a["accepted_ctrl"] <= a["n_ctrl"]
    assert a["accepted_ctrl"] >= 1 and a["watchdog_steps"] == c["watchdog_steps"]
    # every injected message was rejected and counted under its reason
    rej = a["rejected_by_reason"]
    forged = log["forged_est"] + log["preempt"] + log["huge_wrong_key"]
    assert rej.get("auth_failed", 0) >= forged
    replays = log["replay_same"] + log["replay_other"]
    # on a loaded machine a receiver may time out inside a long injected replay
    # (N_Cr): then it is dropped by ISO-TP, before authentication
    cut = sum(rej.get(r, 0) for r in ("isotp_timeout", "isotp_interrupted", "isotp_sequence"))
    assert rej.get("replayed", 0) + rej.get("stale", 0) + cut >= replays
    assert rej.get("replayed", 0) + rej.get("stale", 0) >= 0.9 * replays
    assert rej.get("replayed", 0) > 0
    assert c["rejected"] == 0
    assert FRAMES["between_transfers"] > 90_000, FRAMES


def test_destroyed_transfers_are_counted_and_the_facts_hold(keys) -> None:
    """A forged first frame cuts into every genuine policy and estimate transfer."""
    key, _, d = keys
    task = _task()
    channel = "evt-attack-2"
    att = Attacker(channel)
    att.test = "during_transfers"
    att.recording = False
    cut = Counter()
    budget = {"n": 6}

    def on_ff(can_id: int) -> None:  # on the attacker's notifier thread
        if can_id in (ids.CTRL_DATA, ids.EST_DATA) and budget["n"] > 0:
            budget["n"] -= 1
            # a new single frame on the same identifier aborts the transfer in progress
            att.send_frame(can_id, bytes([0x07]) + bytes(7))
            cut[can_id] += 1

    att.on_genuine_ff = on_ff
    try:
        res = _episode(task, key, d / "state2", channel)
    finally:
        att.close()
    s = res.summary
    assert sum(cut.values()) > 0
    assert s["fact1_settled_ok"] and s["fact2_ok"] and s["predictors_agree"], s.get("violation")
    rej = s["rejected_by_reason"]
    print(
        "cut transfers:",
        dict(cut),
        "destroyed:",
        s["messages_destroyed"],
        "rejected:",
        rej,
        "sent_ctrl:",
        s["sent_ctrl"],
        "n_ctrl:",
        s["n_ctrl"],
        "accepted_ctrl:",
        s["accepted_ctrl"],
    )
    # every destroyed transfer is counted once as destroyed and once by ISO-TP; a forged
    # frame that reaches the receiver after the genuine transfer's last frame (the attacker
    # reacts to the first frame, and nothing orders its frame before the sender's) destroys
    # nothing and is rejected as garbage instead (seen in CI: 4 of 6 landed inside)
    destroyed = s["messages_destroyed"]
    assert destroyed == rej.get("isotp_interrupted", 0), rej
    assert 1 <= destroyed <= sum(cut.values()), (destroyed, dict(cut))
    assert s["rejected"] >= sum(cut.values()), rej
    # recovered: every policy decided was accepted in the end; no cut estimate was
    # accepted, each was followed by another one
    assert s["accepted_ctrl"] == s["n_ctrl"] >= 1
    if destroyed == sum(cut.values()):
        assert s["sent_est"] >= s["accepted_est"] + cut[ids.EST_DATA]


def test_an_implausible_genuine_policy_is_rejected(keys) -> None:
    """Genuine policies, signed with the right key, whose gains exceed max_gain.

    The robot rejects each as ``implausible`` and stays on the watchdog's safe
    action, which holds the arm (no gravity: u = -M(q) v / tau).
    """
    import dataclasses

    from evtele.control.safe import safe_action
    from evtele.sim.episode import run_episode

    key, _, d = keys
    task = _task()
    strict = dataclasses.replace(task, security={**task.security, "max_gain": 1.0})
    res = run_episode(strict, 3, key_file=key, state_dir=d / "strict")
    s, a = res.summary, res.arrays
    assert s["authenticated"] and s["rejected"] >= 1
    assert s["rejected_by_node"]["robot"].get("implausible", 0) >= 1
    assert s["accepted_ctrl"] == 0
    assert s["watchdog_steps"] == s["n_steps"] and np.all(a["watchdog"] == 1)
    robot = task.load_robot()
    for k in (0, 57, s["n_steps"] - 1):
        assert np.array_equal(a["u"][k], safe_action(robot, a["x_hat"][k]))
    # the same task with the default limits accepts the same policies
    ok = run_episode(task, 3, key_file=key, state_dir=d / "strict")
    assert ok.summary["accepted_ctrl"] >= 1 and ok.summary["watchdog_steps"] == 0
    assert ok.summary["rejected_by_node"]["robot"].get("implausible", 0) == 0


def test_at_least_100000_frames_were_injected() -> None:
    print("injected frames:", dict(FRAMES))
    assert sum(FRAMES.values()) >= 100_000, FRAMES
