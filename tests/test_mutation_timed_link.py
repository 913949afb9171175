"""The timed link driven by hand on the memory transport: the frames of a message, the
figures of ``Link.stats``, the sender queues' order, what a lost frame costs, the loss
model's statistics, and the checks of ``LinkSettings``.

Each test builds a link and submits a few messages (no episode), so that a mutant of
``evtele/transport/link.py`` is judged in milliseconds. Written against the survivors of
``make mutation`` in that module (docs/MUTATION.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from evtele.errors import ConfigError
from evtele.transport import create_transport, ids
from evtele.transport.link import PHASES, IdealLink, LinkSettings, TimedLink
from evtele.transport.segmentation import IsoTpProfile
from evtele.wire import EstimateMsg, MsgType, PolicyMsg, ReceiptMsg

TS = 0.01

#: A generous bound for tests that take milliseconds (their bus loop is run by hand): a
#: mutant that makes a loop endless (``TimedLink._advance``, ``frames_of``) fails here in
#: seconds instead of hanging until mutmut's own timeout. The two slower
#: tests (0.3 to 0.9 s each under mutmut) have a bound of their own.
pytestmark = pytest.mark.timeout(5)


def _timed(transport: dict | None = None, **kw) -> TimedLink:
    return TimedLink(
        create_transport("memory", **(transport or {})), TS, LinkSettings("timed", **kw)
    )


def _est(k: int = 0) -> EstimateMsg:
    return EstimateMsg(k, np.zeros(4), np.eye(4))


def _policy(k0: int, M: int, origin: int | None = None) -> PolicyMsg:
    return PolicyMsg(k0, np.zeros((M, 2, 4)), np.zeros((M, 2)), origin)


def _receipt(step: int) -> ReceiptMsg:
    """The robot's receipt of a policy."""
    return ReceiptMsg(MsgType.POLICY, step, step)


def _est_receipt(step: int) -> ReceiptMsg:
    """The operator's receipt of an estimate."""
    return ReceiptMsg(MsgType.ESTIMATE, step, step)


def _script(link: TimedLink, monkeypatch, lost_frames: set[int]) -> None:
    """Lose exactly the frames whose index (0-based, in bus order, acks included) is listed."""
    count = iter(range(10**9))
    monkeypatch.setattr(link, "_lost", lambda: next(count) in lost_frames)


def _order(got) -> list[tuple[str, int]]:
    return [("p", m.k0) if isinstance(m, PolicyMsg) else ("e", m.step) for m in got]


# ----------------------------------------------------------------------- frames
@pytest.mark.timeout(120)
@pytest.mark.parametrize("fd", [False, True])
@pytest.mark.parametrize("blocksize", [0, 3, 4])
def test_the_frames_of_a_message_are_its_iso_tp_frames_and_flow_control(fd, blocksize):
    link = _timed({"fd": fd, "blocksize": blocksize})
    prof = IsoTpProfile(fd=fd, blocksize=blocksize)
    sizes = [*range(1, 200), 300, *range(4090, 4160)]
    for side, kind, data_id, fc_id in (
        ("robot", "estimate", ids.EST_DATA, ids.EST_FC),
        ("operator", "policy", ids.CTRL_DATA, ids.CTRL_FC),
        ("operator", "receipt", ids.EST_RCPT, ids.EST_RCPT_FC),
        ("robot", "receipt", ids.CTRL_RCPT, ids.CTRL_RCPT_FC),
    ):
        for n in sizes if kind == "policy" else sizes[:70]:
            frames = link.frames_of(side, kind, n)
            data = [(i, length) for i, length, role in frames if role != "FC"]
            # the sender's frames are the segmenter's, in order, padded to their lengths
            assert [length for _, length in data] == [len(f) for f in prof.segment(bytes(n))]
            assert all(i == data_id for i, _ in data)
            fcs = [j for j, (i, length, role) in enumerate(frames) if role == "FC"]
            assert all(frames[j][:2] == (fc_id, 8) for j in fcs)
            assert len(fcs) == prof.frame_lengths(n)[1] if n > prof.sf_max else not fcs
            assert len(frames) == prof.frame_count(n) == link.frames_per_message(n)
            if n > prof.sf_max:  # FF, FC, then an FC after every block with more to come
                assert [r for _, _, r in frames[:2]] == ["FF", "FC"]
                cfs_before = [sum(r == "CF" for _, _, r in frames[:j]) for j in fcs[1:]]
                assert cfs_before == [blocksize * (b + 1) for b in range(len(fcs) - 1)]
            else:
                assert [r for _, _, r in frames] == ["SF"]


# ------------------------------------------------------------------------ stats
def test_stats_of_an_idle_link_are_zero_and_a_zero_duration_has_no_load():
    link = _timed()
    s = link.stats(0.0)
    assert s["link"] == "timed"
    for key in (
        "latency_est_s_mean",
        "latency_est_s_max",
        "latency_ctrl_s_mean",
        "latency_ctrl_s_max",
        "max_bus_time_ctrl_msg_s",
        "link_bus_time_s",
        "link_bus_load",
    ):
        assert s[key] == 0.0, key
    assert s["messages_lost"] == s["frames_lost"] == s["frames_link"] == 0
    assert s["messages_lost_by_kind"] == {"estimate": 0, "policy": 0, "receipt": 0}
    link.submit("robot", [_est()], 0.0)
    link.collect("operator", 1.0)
    assert link.stats(0.0)["link_bus_load"] == 0.0  # no division by a zero duration


def test_stats_count_what_was_sent_lost_and_how_long_it_took(monkeypatch):
    """Messages far apart (each alone on the bus): an estimate's latency is its frames plus
    the link's latency; lost frames lose exactly the messages they belong to."""
    lat = 0.003
    link = _timed(latency_s=lat, loss=0.5)  # loss > 0: the scripted draws decide
    n_est, n_p1, n_p2 = (
        link.transport.wire_size(m) for m in (_est(), _policy(0, 3), _policy(0, 9))
    )
    t_est, t_p1, t_p2 = (link.message_time_s(n) for n in (n_est, n_p1, n_p2))
    # frames in bus order: est0 and est1 (their frames + an ack each), est2 (its first frame,
    # lost), p1 (its frames + an ack), the receipt, p2, p3 (the first frame of each, lost)
    f_est, f_p1 = link.frames_per_message(n_est), link.frames_per_message(n_p1)
    lost_est_ff = 2 * (f_est + 1)
    lost_receipt = lost_est_ff + 1 + f_p1 + 1
    lost_p2_ff = lost_receipt + 1
    lost_p2b_ff = lost_p2_ff + 1
    _script(link, monkeypatch, {lost_est_ff, lost_receipt, lost_p2_ff, lost_p2b_ff})
    got = {"robot": [], "operator": []}
    plan = [
        (0.0, "robot", _est(0)),
        (0.5, "robot", _est(1)),
        (1.0, "robot", _est(2)),
        (1.5, "operator", _policy(150, 3)),
        (2.0, "robot", _receipt(150)),
        (2.5, "operator", _policy(250, 9)),
        (3.0, "operator", _policy(300, 9)),
    ]
    for t, side, msg in plan:
        got["robot"] += link.collect("robot", t)
        got["operator"] += link.collect("operator", t)
        link.submit(side, [msg], t)
    got["robot"] += link.collect("robot", 4.0)
    got["operator"] += link.collect("operator", 4.0)
    assert _order(got["operator"]) == [("e", 0), ("e", 1)]
    assert _order(got["robot"]) == [("p", 150)]
    s = link.stats(4.0)
    assert s["latency_est_s_mean"] == pytest.approx(t_est + lat, rel=1e-12)
    assert s["latency_est_s_max"] == pytest.approx(t_est + lat, rel=1e-12)
    assert s["latency_ctrl_s_mean"] == pytest.approx(t_p1 + lat, rel=1e-12)
    assert s["latency_ctrl_s_max"] == pytest.approx(t_p1 + lat, rel=1e-12)
    # the lost policies took one frame each on the bus; the delivered one all of its frames
    assert s["max_bus_time_ctrl_msg_s"] == pytest.approx(t_p1, rel=1e-12)
    assert s["messages_lost"] == 4 and s["messages_destroyed"] == 0
    assert s["messages_lost_by_kind"] == {"estimate": 1, "policy": 2, "receipt": 1}
    assert s["frames_lost"] == 4
    ff = link._time_of(8)  # classic CAN: every frame is 8 bytes
    bus = 2 * t_est + ff + t_p1 + ff + ff + ff
    assert s["link_bus_time_s"] == pytest.approx(bus, rel=1e-12)
    assert s["link_bus_load"] == pytest.approx(bus / 0.5 / 8, rel=1e-12)  # over 4 s
    # every frame sent, plus one link-layer ack per delivered message
    assert s["frames_link"] == 2 * f_est + f_p1 + 4 + 3
    assert link.frames_sent == s["frames_link"]
    assert link.stats(0.5)["link_bus_load"] == pytest.approx(bus / 0.5, rel=1e-12)


def test_without_acks_no_ack_frames_and_the_log_rows_say_who_sent_what():
    link = _timed({"acks": False})
    n, n_r = link.transport.wire_size(_est()), link.transport.wire_size(_est_receipt(0))
    link.submit("robot", [_est(0), _est(1)], 0.0)
    link.submit("operator", [_est_receipt(0)], 0.0)
    link.collect("operator", 1.0)
    link.collect("robot", 1.0)
    assert link.frames_sent == 2 * link.frames_per_message(n) + link.frames_per_message(n_r)
    assert link.stats(1.0)["frames_link"] == link.frames_sent
    assert link.log.side == ["robot", "robot", "operator"]
    assert link.log.kind == ["estimate", "estimate", "receipt"]
    assert link.log.frames == [link.frames_per_message(n)] * 2 + [link.frames_per_message(n_r)]
    with_acks = _timed()
    with_acks.submit("robot", [_est(0)], 0.0)
    with_acks.collect("operator", 1.0)
    assert with_acks.frames_sent == link.frames_per_message(n) + 1  # the operator's ack
    ideal = IdealLink(create_transport("memory"), TS)
    ideal.submit("robot", [_est(0)], 0.0)
    ideal.submit("operator", [_est_receipt(0)], 0.1)
    assert ideal.log.side == ["robot", "operator"] and ideal.log.frames == [0, 0]
    assert ideal.log.sent_s == ideal.log.delivered_s == [0.0, 0.1]
    assert ideal.stats(1.0)["frames_lost"] == 0 and ideal.stats(1.0)["link_bus_time_s"] == 0.0


# ----------------------------------------------------------------- queue order
def test_estimates_go_first_in_first_out_across_deliveries():
    link = _timed()
    link.submit("robot", [_est(k) for k in range(4)], 0.0)
    t_one = link.message_time_s(link.transport.wire_size(_est()))
    got = link.collect("operator", 2.2 * t_one)  # two delivered, the rest queued
    assert _order(got) == [("e", 0), ("e", 1)]
    link.submit("robot", [_est(4), _est(5)], 2.2 * t_one)
    got += link.collect("operator", 1.0)
    assert _order(got) == [("e", k) for k in range(6)]


def test_a_policy_queue_serves_the_steps_needed_first_and_never_interrupts_a_transfer():
    link = _timed()
    # submitted together: nothing under way, the earlier k0 overtakes
    link.submit("operator", [_policy(20, 40), _policy(5, 1)], 0.0)
    got = link.collect("robot", 1.0)
    assert _order(got) == [("p", 5), ("p", 20)]
    # a transfer under way (its first frame sent) is finished first
    link.submit("operator", [_policy(120, 40), _policy(130, 1)], 1.0)
    link.collect("robot", 1.0 + 1e-6)
    link.submit("operator", [_policy(105, 1)], 1.0 + 1e-6)
    got = link.collect("robot", 2.0)
    assert _order(got) == [("p", 120), ("p", 105), ("p", 130)]


def test_a_segment_whose_steps_are_past_goes_after_the_one_in_force_before_later_ones():
    link = _timed()
    k = 29  # 29 * 0.01 / 0.01 is 28.999999999999996 in floats: the step is still 29
    t = k * TS
    link.submit("operator", [_policy(100, 40)], t - 0.001)  # under way: keeps the bus
    link.collect("robot", t - 0.001 + 1e-6)
    expired, expired_late = _policy(24, 5), _policy(20, 5)  # ends at 29; ended at 25
    link.submit("operator", [_policy(31, 5), _policy(29, 5), expired, _policy(30, 1)], t)
    link.submit("operator", [expired_late], t)
    got = link.collect("robot", t + 2.0)
    assert _order(got) == [("p", 100), ("p", 29), ("p", 24), ("p", 20), ("p", 30), ("p", 31)]


def test_a_resend_is_coalesced_only_with_a_queued_copy_and_others_still_go():
    link = _timed()
    big, seg, other = _policy(0, 200, origin=0), _policy(300, 5, origin=0), _policy(301, 5)
    link.submit("operator", [big, seg], 0.0)
    link.submit("operator", [seg, other], 0.05)  # seg's copy waits: only other is queued
    link.submit("operator", [seg], 0.06)
    assert link.coalesced == 2 and link.stats(0.1)["messages_coalesced"] == 2
    got = link.collect("robot", 2.0)
    assert _order(got) == [("p", 0), ("p", 300), ("p", 301)]
    est = _est()
    link.submit("robot", [est, est], 2.0)  # estimates are never merged ...
    link.submit("robot", [est], 2.0)  # ... not even with a copy waiting in the queue
    assert len(link.collect("operator", 3.0)) == 3 and link.coalesced == 2


# -------------------------------------------------------------------- timing
def test_frames_submitted_at_the_same_instant_compete_whoever_collected_first():
    link = _timed()
    t = 0.5
    link.submit("robot", [_est(0)], t)  # 0x110 ...
    link.collect("operator", t)  # ... must not be on the bus before t
    link.submit("operator", [_est_receipt(0)], t)  # 0x113: loses arbitration to 0x110 frames
    link.submit("operator", [_policy(50, 1)], t)  # 0x120
    assert link.stats(1.0)["link_bus_time_s"] == 0.0  # nothing has started yet
    link.collect("robot", 1.0)
    link.collect("operator", 1.0)
    delivered = link.log.delivered_s
    assert delivered[0] < delivered[1] < delivered[2]


def test_a_message_is_collected_at_the_instant_it_arrives():
    link = _timed(latency_s=0.004)
    link.submit("robot", [_est(0)], 0.0)
    link.collect("operator", 0.001)
    # the bus ran only up to 0.001: step it until the estimate's arrival time is known
    t = 0.001
    while math.isnan(link.log.delivered_s[0]):
        t += 1e-4
        assert not link.collect("operator", t)
    arrive = link.log.delivered_s[0]
    assert arrive > t
    assert len(link.collect("operator", arrive)) == 1


def test_a_frame_due_at_the_instant_of_a_collect_competes_with_what_is_sent_then():
    """No latency: the policy arrives as its last frame ends, at t; the robot's link-layer
    ack is due then too, and must lose to the estimate the robot sends at t (0x110 beats
    0x122), not be put on the bus by the collect at t."""
    link = _timed()
    link.submit("operator", [_policy(0, 1)], 0.0)
    step = 1e-4
    while math.isnan(link.log.delivered_s[0]):  # until its last frame has started
        step += 1e-4
        assert not link.collect("robot", step)
    t = link.log.delivered_s[0]
    assert t > step
    assert len(link.collect("robot", t)) == 1
    link.submit("robot", [_est(0)], t)
    link.collect("operator", 1.0)
    n = link.transport.wire_size(_est())
    assert link.log.delivered_s[1] == pytest.approx(t + link.message_time_s(n), rel=1e-12)


def test_jitter_is_drawn_in_its_window_and_the_draws_follow_the_seed():
    def arrivals(seed: int) -> np.ndarray:
        link = _timed(latency_s=0.001, jitter_s=0.002, seed=seed)
        for i in range(20):
            link.submit("robot", [_est(i)], 0.1 * i)
        link.collect("operator", 3.0)
        return np.array(link.log.delivered_s) - np.array(link.log.sent_s)

    base = _timed().message_time_s(_timed().transport.wire_size(_est())) + 0.001
    a, b, c = arrivals(7), arrivals(7), arrivals(8)
    extra = a - base
    assert np.all(extra >= -1e-12) and np.all(extra <= 0.002 + 1e-12)
    assert extra.std() > 0.0002  # drawn, not a constant
    assert np.array_equal(a, b) and not np.array_equal(a, c)


# --------------------------------------------------------------- lost frames
def _blocked_start(link: TimedLink, side: str) -> float:
    """When the next message of ``side`` could start (its lead on an idle bus, less its own
    frames and the margin)."""
    return link.lead_s(side, 1, 0.0) / 1.25 - link.message_time_s(1)


@pytest.mark.parametrize(
    ("lost", "delivered", "blocked", "frames_sent"),
    [
        # frame index lost: 0 = SF/FF, 1 = first FC, 2 = first CF
        ("sf", False, False, 1),
        ("ff", False, True, 1),
        ("fc", False, True, 2),
        ("cf", False, False, None),  # blocksize 0: the rest of the message still goes
        ("cf-block", False, True, 2 + 3),  # blocksize 3: the rest of its block, then N_Bs
        ("cf-block-end", False, True, 2 + 3),  # the block's last CF: its FC is the next frame
    ],
)
def test_what_a_lost_frame_costs_its_message_and_its_sender(
    monkeypatch, lost, delivered, blocked, frames_sent
):
    n_bs = 0.1
    link = _timed({"blocksize": 3 if lost.startswith("cf-block") else 0}, n_bs_s=n_bs, loss=0.5)
    msg = _est(0) if lost == "sf" else _policy(0, 5)
    if lost == "sf":
        msg = _receipt(0)
    side = "robot" if lost == "sf" else "operator"
    _script(
        link,
        monkeypatch,
        {{"sf": 0, "ff": 0, "fc": 1, "cf": 2, "cf-block": 2, "cf-block-end": 4}[lost]},
    )
    n = link.transport.wire_size(msg)
    link.submit(side, [msg], 0.0)
    frame = link._time_of(8)
    link.collect("robot" if side == "operator" else "operator", 3 * frame - 1e-9)
    if lost in ("cf", "cf-block"):
        # just after the lost CF: lead_s sees what is left of the (shortened) transfer
        left = (frames_sent or link.frames_per_message(n)) - 3
        busy = link._bus_free_s - 3 * frame + 1e-9
        assert link.lead_s(side, 1, 3 * frame - 1e-9) == pytest.approx(
            1.25 * (max(busy, 0.0) + left * frame + link.message_time_s(1)), rel=1e-9
        )
    link.collect("robot", 1.0)
    link.collect("operator", 1.0)
    assert math.isnan(link.log.delivered_s[0]) != delivered
    sent = frames_sent if frames_sent is not None else link.frames_per_message(n)
    assert link.frames_sent == sent
    assert link.log.bus_time_s[0] == pytest.approx(sent * frame, rel=1e-12)
    end = sent * frame
    # when the sender may start again: at once, or after its N_Bs timeout
    assert link.lead_s(side, 1, end) / 1.25 == pytest.approx(
        (n_bs if blocked else 0.0) + link.message_time_s(1), rel=1e-9
    )
    assert link.stats(1.0)["messages_lost"] == 1


# ---------------------------------------------------------------- loss model
@pytest.mark.timeout(120)
@pytest.mark.parametrize(("loss", "burst"), [(0.2, 1.0), (0.2, 2.0), (0.1, 3.0)])
def test_the_loss_rate_and_burst_length_are_what_was_asked(loss, burst):
    link = _timed(loss=loss, burst_length=burst, seed=11)
    draws = np.array([link._lost() for _ in range(40_000)])
    assert draws.mean() == pytest.approx(loss, rel=0.08)
    edges = np.flatnonzero(np.diff(np.r_[0, draws.astype(int), 0]))
    runs = edges[1::2] - edges[::2]
    expected = 1.0 / (1.0 - loss) if burst == 1.0 else burst
    assert runs.mean() == pytest.approx(expected, rel=0.08)
    assert not any(_timed(loss=0.0, burst_length=burst)._lost() for _ in range(1000))


def test_a_bursty_link_starts_in_the_good_state():
    first = [_timed(loss=0.01, burst_length=10.0, seed=s)._lost() for s in range(300)]
    assert sum(first) <= 5  # the chance to enter the bad state is 0.1 %


# ------------------------------------------------------------------ settings
@pytest.mark.parametrize(
    "kw",
    [
        {"seed": True},
        {"seed": 1.5},
        {"segment_steps": True},
        {"segment_steps": 2.5},
        {"kind": "ideal", "jitter_s": 0.01},
        {"kind": "ideal", "loss": 0.1},
    ],
)
def test_link_settings_refuse(kw):
    kw = dict(kw)  # the parameter is shared by every run of the test in a process
    kind = kw.pop("kind", "timed")
    with pytest.raises(ConfigError):
        LinkSettings(kind, **kw)


def test_link_settings_accept_whole_policies_and_seed_zero():
    assert LinkSettings("timed", segment_steps=0, seed=0).segment_steps == 0
    assert LinkSettings("timed", segment_steps=1).segment_steps == 1


def test_on_the_ideal_link_a_message_is_there_by_any_later_phase_of_its_step():
    link = IdealLink(create_transport("memory"), TS)
    for k in range(0, 400, 7):
        for phase in range(3):
            for deadline in range(3):
                want = 0 if deadline >= phase else 1
                assert link.lead_steps("operator", 100, k, phase, deadline) == want, (k, phase)
    assert PHASES[0] == 0.0
