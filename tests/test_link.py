"""The link between the nodes: ideal lockstep, and a timed, lossy CAN bus (protocol v2).

What is checked is what the code decides: when a message arrives, which one
wins the bus, what a lost frame costs, that the operator's predictor equals
the robot's copy at every settled step however the link behaves, and that a
desync is found by the nodes themselves.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from linear_fixtures import double_integrator_setup

from evtele.cli import main
from evtele.errors import ConfigError
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import GUARANTEE_VIOLATED_EXIT, build_setup, run_closed_loop, run_episode
from evtele.sim.task import load_task
from evtele.transport import create_transport
from evtele.transport.base import SeqWindow
from evtele.transport.link import LinkSettings, TimedLink
from evtele.wire import EstimateMsg, MsgType, PolicyMsg, ReceiptMsg

DATA = Path(__file__).parent / "data"


def _paper(**over):
    # protocol v1's full policies: the golden arrays and the bus times here are of that encoding
    over.setdefault("policy_encoding", "full")
    return load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml").with_overrides(**over)


def _digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    return hashlib.sha256(a.tobytes() + str(a.dtype).encode() + str(a.shape).encode()).hexdigest()


# ------------------------------------------------------------------ window
def test_sequence_window_accepts_new_and_overtaken_once_and_refuses_repeats() -> None:
    w = SeqWindow(size=64)
    assert w.check(65530) is None
    assert [w.check(s) for s in (65531, 65535, 0, 3)] == [None] * 4  # wraps modulo 2^16
    assert w.check(3) == "duplicate"
    assert w.check(1) is None  # overtaken on the way: accepted once
    assert w.check(1) == "duplicate"
    assert w.check(65531) == "duplicate"
    assert w.check((3 - 64) & 0xFFFF) == "stale"
    assert w.check(3 + 0x7FFF) is None  # ahead by 32767: new
    assert w.check(3) == "stale"


# -------------------------------------------------------------- bus model
def _timed(**kw) -> TimedLink:
    tr = create_transport("memory", **kw.pop("transport", {}))
    return TimedLink(tr, 0.01, LinkSettings("timed", **kw))


def _est(k: int = 0) -> EstimateMsg:
    return EstimateMsg(k, np.zeros(4), np.eye(4))


def _policy(k0: int, M: int, origin: int | None = None) -> PolicyMsg:
    return PolicyMsg(k0, np.zeros((M, 2, 4)), np.zeros((M, 2)), origin)


def test_a_message_arrives_after_its_bus_time_plus_latency() -> None:
    link = _timed(latency_s=0.02)
    link.submit("robot", [_est()], 0.0)
    assert link.collect("operator", 0.02) == []  # not before bus time + latency
    got = link.collect("operator", 0.05)
    assert len(got) == 1 and isinstance(got[0], EstimateMsg)
    bus = link.log.bus_time_s[0]
    assert link.log.frames[0] == 12  # FF + FC + 10 CFs for 72 bytes on classic CAN
    assert link.log.delivered_s[0] == pytest.approx(bus + 0.02)
    assert bus == pytest.approx(link.message_time_s(72))


def test_lower_identifier_wins_the_bus_frame_by_frame() -> None:
    link = _timed()
    link.submit("operator", [_policy(0, 200)], 0.0)  # 8 kB on 0x120: about 0.3 s
    link.submit("robot", [_est()], 0.001)  # 0x110 arrives while the policy is on the bus
    link.collect("operator", 0.01)
    t_est, t_pol = link.log.delivered_s[1], None
    assert t_est < 0.01  # the estimate did not wait for the policy
    link.collect("robot", 1.0)
    t_pol = link.log.delivered_s[0]
    assert t_pol > 0.25 and t_est < t_pol


def test_a_lost_first_frame_blocks_the_sender_for_n_bs(monkeypatch) -> None:
    link = _timed(n_bs_s=0.1)
    draws = iter([True] + [False] * 1000)
    monkeypatch.setattr(link, "_lost", lambda: next(draws))
    link.submit("robot", [_est(0), _est(1)], 0.0)
    link.collect("operator", 1.0)
    assert np.isnan(link.log.delivered_s[0])  # the first is lost
    # the second could only start after the sender's N_Bs timeout
    assert link.log.delivered_s[1] > 0.1
    assert link.stats(1.0)["messages_lost"] == 1 and link.frames_lost == 1


def test_a_segment_sent_again_while_its_copy_waits_is_not_queued_twice() -> None:
    link = _timed()
    big, seg = _policy(0, 200, origin=0), _policy(300, 5, origin=0)
    link.submit("operator", [big, seg], 0.0)  # seg waits behind 0.3 s of bus time
    link.submit("operator", [seg], 0.05)  # its resend finds it still queued
    assert link.coalesced == 1 and len(link.log.kind) == 2
    link.collect("robot", 1.0)
    link.submit("operator", [seg], 1.0)  # sent by now: a resend goes on the bus again
    link.collect("robot", 2.0)
    assert link.coalesced == 1 and link.log.kind.count("policy") == 3
    assert not np.isnan(link.log.delivered_s[-1])
    est = _est()
    link.submit("robot", [est, est], 2.0)  # estimates are never merged
    assert link.coalesced == 1 and link.log.kind.count("estimate") == 2
    link.collect("operator", 3.0)
    assert link.stats(3.0)["messages_coalesced"] == 1 and link.stats(3.0)["messages_lost"] == 0


def test_frame_loss_rate_and_burst_length_are_what_was_asked() -> None:
    for burst in (1.0, 20.0):
        link = _timed(loss=0.05, burst_length=burst, seed=3)
        draws = np.array([link._lost() for _ in range(200_000)])
        assert draws.mean() == pytest.approx(0.05, rel=0.1)
        edges = np.flatnonzero(np.diff(np.r_[0, draws.astype(int), 0]))
        runs = edges[1::2] - edges[::2]
        assert runs.mean() == pytest.approx(1 / 0.95 if burst == 1 else 20.0, rel=0.15)


def test_link_settings_refuse_bad_values_with_one_line() -> None:
    for kw in (
        {"loss": 1.0},
        {"loss": -0.1},
        {"latency_s": -1.0},
        {"jitter_s": float("nan")},
        {"burst_length": 0.5},
        {"seed": -1},
        {"segment_steps": -2},
    ):
        with pytest.raises(ConfigError) as err:
            LinkSettings("timed", **kw)
        assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="ideal link has no latency"):
        LinkSettings("ideal", latency_s=0.01)


# --------------------------------------------------------- ideal = protocol v1
def test_ideal_link_reproduces_the_v1_episodes_bit_for_bit() -> None:
    golden = json.loads((DATA / "v1_paper_arrays.json").read_text())["episodes"]
    task = _paper()
    for name, arrays in golden.items():
        transport, seed = name.split("_")
        t = task if transport == "memory" else task.with_overrides(duration_s=5.0)
        res = run_episode(t, int(seed), transport=transport, link=LinkSettings("ideal"))
        differ = [k for k, h in arrays.items() if _digest(res.arrays[k]) != h]
        assert not differ, (name, differ)


# ------------------------------------------------------------- timed, lossless
def test_the_ideal_links_lead_is_zero_for_every_size_so_the_operator_asks_none() -> None:
    """make_nodes gives the operator no lead function on the ideal link (it would size every
    new policy for a lead that is 0 whatever the size); on a timed link it does."""
    task = _paper(duration_s=0.2)
    ideal = build_setup(task, 0)
    assert ideal.robot is not None and ideal.operator.lead_steps is None
    from evtele.transport.link import make_link

    link = make_link(LinkSettings(), ideal.transport, ideal.ts_s)
    assert link.zero_lead
    for k in (0, 1, 7, 999, 10**6):
        for nbytes in (8, 100, 5000, 10**6):
            assert link.lead_steps("operator", nbytes, k, 1, 2) == 0
    timed = build_setup(task, 0, link=LinkSettings(kind="timed"))
    assert timed.operator.lead_steps is not None
    assert timed.operator.lead_steps(0, 5000) > 0


def test_timed_can_paper_scenario_first_policy_takes_bus_time_robot_waits_on_its_watchdog():
    res = run_episode(_paper(), 0, link=LinkSettings("timed"))
    a, s = res.arrays, res.summary
    pol = np.flatnonzero(a["msg_kind"] == 1)
    first = pol[0]
    assert a["msg_latency_s"][first] >= 2.5  # some 65 kB at 500 kbit/s
    lat, bus = a["msg_latency_s"], a["msg_bus_time_s"]
    assert np.all(lat[~np.isnan(lat)] >= bus[~np.isnan(lat)] - 1e-12)
    k_valid = a["k_valid_ctrl"][0]
    assert a["msg_delivered_step"][first] < k_valid  # it arrives before it is due
    # until then the robot has no policy: its watchdog applies the safe action (issue 11)
    assert np.all(a["watchdog"][:k_valid] == 1) and not np.any(a["watchdog"][k_valid:])
    assert s["fact1_settled_ok"] and s["fact2_ok"] and s["predictors_agree"]
    assert s["late_policies"] == 0 and s["messages_lost"] == 0
    assert s["latency_ctrl_s_max"] == pytest.approx(a["msg_latency_s"][first])


def test_late_estimates_are_repropagated_not_rejected():
    """20 ms latency: every estimate lands steps after it was taken."""
    task = _paper(duration_s=6.0, delta_est=1.0)
    res = run_episode(task, 1, link=LinkSettings("timed", latency_s=0.02, jitter_s=0.01))
    s, a = res.summary, res.arrays
    est = a["msg_kind"] == 0
    assert est.sum() >= 8
    assert np.all(a["msg_delivered_step"][est] > a["msg_sent_step"][est])  # all late
    rejected = s["rejected_by_node"]["operator"]
    assert not rejected.get("future_step") and not rejected.get("wrong_step")
    assert s["predictors_agree"] and s["predictor_mismatches"] == 0
    assert s["desync_events"] == 0  # the operator's rebuild is the robot's, to the bit
    assert s["fact1_settled_ok"] and s["settled_steps"] > task.n_steps // 2


# ------------------------------------------------------------------ lossy
@pytest.mark.slow
@pytest.mark.parametrize("loss,burst", [(0.10, 1.0), (0.05, 20.0)])
def test_lossy_link_episodes_complete_and_keep_the_guarantees(loss, burst):
    task = _paper(duration_s=6.0, delta_est=1.0)
    for seed in (0, 1):
        res = run_episode(
            task,
            seed,
            transport_options={"fd": True},
            link=LinkSettings("timed", latency_s=0.02, loss=loss, burst_length=burst, seed=seed),
        )
        s = res.summary
        assert s["n_est"] >= 5
        assert s["frames_lost"] > 0 and s["messages_lost"] > 0
        assert s["retransmissions"] > 0
        assert s["fact1_settled_ok"] and s["fact2_ok"]
        assert s["predictors_agree"]  # no desync the nodes did not find
        rejected = s["rejected_by_node"]["operator"]
        assert not rejected.get("future_step") and not rejected.get("wrong_step")
        assert s["n_ctrl"] >= 1 and np.isfinite(s["final_error"])


class _DelayedPolicyLink(TimedLink):
    """Timed, except that the first policy after ``hold_from`` arrives ``delay`` steps after
    its first step and the robot's first ``n_drop`` receipts for it (LATE) are lost."""

    def __init__(self, transport, ts_s, hold_from: int, delay: int, n_drop: int) -> None:
        super().__init__(transport, ts_s, LinkSettings("timed", latency_s=0.02))
        self.hold_from, self.delay, self.n_drop = hold_from, delay, n_drop
        self.held: list[tuple[float, PolicyMsg]] = []
        self.late_k0: int | None = None
        self.dropped = 0

    def submit(self, side, msgs, t_s):
        keep = []
        for m in msgs:
            if isinstance(m, PolicyMsg) and m.k0 >= self.hold_from and self.late_k0 is None:
                # it reaches the robot ``delay`` steps after it should have taken effect
                self.held.append(((m.k0 + self.delay) * self.ts_s, m))
                self.late_k0 = m.k0
                continue
            late_receipt = isinstance(m, ReceiptMsg) and m.step == self.late_k0 and m.status != 0
            if late_receipt and self.dropped < self.n_drop:
                self.dropped += 1  # never reaches the operator
                continue
            keep.append(m)
        due = [m for t, m in self.held if t <= t_s]
        self.held = [(t, m) for t, m in self.held if t > t_s]
        super().submit(side, keep, t_s)
        if due:
            super().submit("operator", due, t_s)


def test_a_desync_is_found_by_the_robot_through_the_digest_and_resolved():
    task = _paper(duration_s=4.0, delta_est=0.5, delta_ctrl=0.0, replan_period_s=0.5)
    setup = build_setup(task, 3, link=LinkSettings("timed", latency_s=0.02))
    link = _DelayedPolicyLink(setup.transport, task.ts_s, hold_from=50, delay=7, n_drop=2)
    setup.link = link
    setup.operator.receipt_timeout = 200  # the operator does not ask again in this episode
    res = run_closed_loop(setup)
    s = res.summary
    assert link.dropped == 2  # the late policy came, its receipt was lost
    assert s["late_policies"] >= 1
    assert setup.robot.counters.desyncs_detected >= 1  # found by the robot itself
    assert s["desync_unresolved"] == 0 and s["desync_events"] >= 1
    assert s["predictors_agree"] and s["fact1_settled_ok"]


class _DropPolicyReceiptsLink(TimedLink):
    """Timed and lossless, except that the robot's receipts of every other on-time policy
    segment (not near the end of the episode) never reach the operator."""

    def __init__(self, transport, ts_s, k_last: int) -> None:
        super().__init__(transport, ts_s, LinkSettings("timed", latency_s=0.02, segment_steps=10))
        self.k_last = k_last
        self.dropped: set[tuple[int, int]] = set()
        self.sent: dict[tuple[int, int], int] = {}
        self._seen: set[tuple[int, int]] = set()

    def submit(self, side, msgs, t_s):
        keep = []
        for m in msgs:
            if isinstance(m, PolicyMsg):
                key = (m.origin_step, m.k0)
                self.sent[key] = self.sent.get(key, 0) + 1
            if isinstance(m, ReceiptMsg) and m.acked == MsgType.POLICY and m.status == 0:
                key = (m.ref, m.step)
                if m.step < self.k_last and key not in self._seen:
                    self._seen.add(key)  # the first copy of every other receipt is lost
                    if len(self._seen) % 2:
                        self.dropped.add(key)
                        continue
            keep.append(m)
        super().submit(side, keep, t_s)


def test_a_later_receipt_covers_the_lost_receipts_of_earlier_segments():
    task = _paper(duration_s=3.0, delta_est=0.5, delta_ctrl=0.0, replan_period_s=0.5)
    setup = build_setup(task, 4, link=LinkSettings("timed", latency_s=0.02, segment_steps=10))
    K = int(round(task.duration_s / task.ts_s))
    link = _DropPolicyReceiptsLink(setup.transport, task.ts_s, K - 60)
    setup.link = link
    res = run_closed_loop(setup)
    assert len(link.dropped) >= 10
    op = setup.operator
    # every segment whose receipt was lost was confirmed by a later one: none went twice
    assert op.counters.receipts_covered >= len(link.dropped)
    assert all(link.sent[key] == 1 for key in link.dropped)
    assert op.counters.retransmissions == 0
    assert res.summary["predictors_agree"]


class _ExpiredSegmentLink(TimedLink):
    """Timed, lossless, segments of 10 steps; one segment of the first policy after step 50
    reaches the robot only 15 steps after its last step."""

    def __init__(self, transport, ts_s) -> None:
        super().__init__(transport, ts_s, LinkSettings("timed", latency_s=0.02, segment_steps=10))
        self.held: list[tuple[float, PolicyMsg]] = []
        self.key: tuple[int, int] | None = None

    def submit(self, side, msgs, t_s):
        keep = []
        for m in msgs:
            if (
                isinstance(m, PolicyMsg)
                and m.origin_step >= 50
                and self.key in (None, (m.origin_step, m.k0))
            ):
                if self.key is None and m.k0 > m.origin_step + 10:
                    self.key = (m.origin_step, m.k0)
                if self.key == (m.origin_step, m.k0):
                    self.held.append(((m.k0 + m.horizon + 15) * self.ts_s, m))
                    continue
            keep.append(m)
        due = [m for t, m in self.held if t <= t_s]
        self.held = [(t, m) for t, m in self.held if t > t_s]
        super().submit(side, keep, t_s)
        if due:
            super().submit("operator", due, t_s)


def test_a_segment_that_arrives_after_its_last_step_is_refused_and_the_operator_drops_it():
    task = _paper(duration_s=3.0, delta_est=0.5, delta_ctrl=0.0, replan_period_s=0.5)
    setup = build_setup(task, 5, link=LinkSettings("timed", latency_s=0.02, segment_steps=10))
    link = _ExpiredSegmentLink(setup.transport, task.ts_s)
    setup.link = link
    res = run_closed_loop(setup)
    assert link.key is not None
    rn, op = setup.robot, setup.operator
    assert rn.counters.expired_policies >= 1 and res.summary["expired_policies"] >= 1
    assert rn.timeline.find(*link.key) is None  # it never took effect on the robot
    assert op.timeline.find(*link.key) is None  # the operator took it out of its record
    assert link.key not in op._pending  # and stopped sending it
    assert op.counters.desyncs_detected >= 1  # its predictor had assumed it: found by itself
    assert res.summary["predictors_agree"] and res.summary["fact1_settled_ok"]


class _RecordingLink(TimedLink):
    """Timed and lossless, segments of 10 steps; records (step, k0) of every policy sent."""

    def __init__(self, transport, ts_s) -> None:
        super().__init__(transport, ts_s, LinkSettings("timed", latency_s=0.02, segment_steps=10))
        self.sent: list[tuple[int, int]] = []

    def submit(self, side, msgs, t_s):
        k = round(t_s / self.ts_s - 1 / 3)
        self.sent += [(k, m.k0) for m in msgs if isinstance(m, PolicyMsg)]
        super().submit(side, msgs, t_s)


def test_segments_further_ahead_than_the_robot_accepts_are_sent_later():
    import dataclasses

    task = _paper(duration_s=3.0, delta_est=0.5, delta_ctrl=0.0, replan_period_s=1.0)
    setup = build_setup(task, 6, link=LinkSettings("timed", latency_s=0.02, segment_steps=10))
    link = _RecordingLink(setup.transport, task.ts_s)
    setup.link = link
    limits = dataclasses.replace(setup.robot.limits, max_lead_steps=100)
    setup.robot.limits = setup.operator.limits = limits
    res = run_closed_loop(setup)
    assert max(k0 - k for k, k0 in link.sent) <= 100  # none beyond what the robot accepts
    assert max(k0 for _, k0 in link.sent) > 250  # yet the whole horizon went, step by step
    assert setup.robot.counters.rejected.get("implausible", 0) == 0
    assert setup.operator.counters.retransmissions == 0  # a held segment's send is its first
    # the robot waits on its watchdog only until the first policy (its lead + retry margin)
    wait = setup.operator.retry_margin + 5
    assert res.summary["predictors_agree"] and res.summary["watchdog_steps"] <= wait


def test_a_segment_held_past_its_end_keeps_its_last_row_for_the_gap_then_the_watchdog():
    from evtele.control.policies import AffinePolicy
    from evtele.control.safe import Watchdog

    pol = AffinePolicy(100, np.zeros((10, 1, 2)), np.zeros((10, 1)), None, None)
    dog = Watchdog(0.01, None, gap_steps=5)
    assert dog.check(99, pol) == "policy_not_started"
    assert dog.check(109, pol) is None
    assert dog.check(114, pol) is None  # held past its end: the next segment may be coming
    assert dog.check(115, pol) == "policy_ended"
    assert Watchdog(0.01).check(110, pol) == "policy_ended"  # no gap: ended at once


def test_kf_lqr_double_integrator_runs_unchanged_on_the_timed_link():
    setup = double_integrator_setup(
        LinkSettings("timed", latency_s=0.02, loss=0.05, seed=2),
        n_steps=600,
        replan_every=100,
        seed=2,
    )
    s = run_closed_loop(setup).summary
    assert s["n_est"] > 0 and s["n_ctrl"] >= 1
    assert s["fact1_settled_ok"] and s["predictors_agree"]
    assert s["final_error"] < 0.5 * s["start_goal_distance"]


# ------------------------------------------------------------------- CLI
@pytest.mark.parametrize(
    "flags,needle",
    [
        (["--loss", "1.5"], "--loss"),
        (["--latency", "-0.1"], "--latency"),
        (["--link", "ideal", "--latency", "0.1"], "ideal link"),
        (["--burst-length", "0"], "--burst-length"),
    ],
)
def test_bad_link_flags_are_one_line_errors(flags, needle, capsys, tmp_path):
    assert main(["run", "--duration", "0.5", "--out", str(tmp_path / "o"), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err
    assert not (tmp_path / "o").exists()


def test_run_exits_with_the_documented_code_when_a_guarantee_fails(monkeypatch, capsys):
    from evtele.triggers import EstimationTrigger

    monkeypatch.setattr(EstimationTrigger, "decide", lambda self, a, b: (False, 99.0))
    code = main(["run", "--duration", "1", "--delta-est", "0.5"])
    assert code == GUARANTEE_VIOLATED_EXIT == 3
    assert "FACT VIOLATION" in capsys.readouterr().err


# ------------------------------------------------- bounded desyncs (this round)
def _op_node(receipt_timeout: int = 10, segment_steps: int = 5):
    from evtele.estimation.belief import Gaussian
    from evtele.nodes.operator_node import OperatorNode

    b0 = Gaussian(np.zeros(4), np.eye(4))
    return OperatorNode(
        None,
        None,
        None,
        b0,
        u_min=-np.ones(2),
        u_max=np.ones(2),
        receipt_timeout=receipt_timeout,
        segment_steps=segment_steps,
    )


def _resends(op, k_from: int, k_to: int) -> dict[int, list[int]]:
    """k0 -> the steps at which the operator sent that segment again."""
    steps: dict[int, list[int]] = {}
    for k in range(k_from, k_to):
        out: list = []
        op._resend_due(k, out)
        for m in out:
            steps.setdefault(int(m.k0), []).append(k)
    return steps


def test_a_far_segment_backs_off_but_goes_again_before_its_first_step():
    from evtele.nodes.operator_node import _SentSegment

    op = _op_node(receipt_timeout=10)
    far = _policy(200, 5, origin=0)
    op._pending[(0, 200)] = _SentSegment(far, 0, 200, resend_at=20)
    steps = _resends(op, 0, 230)[200]
    assert steps[1] - steps[0] > 10  # far ahead: it backs off ...
    assert any(190 <= s < 200 for s in steps)  # ... but never past k0 - receipt_timeout
    later = [s for s in steps if s >= 190]
    assert np.all(np.diff(later) == 10)  # then, in force or past, every receipt_timeout


def test_a_past_segment_goes_again_every_timeout_and_before_far_ones():
    from evtele.nodes.operator_node import _SentSegment

    op = _op_node(receipt_timeout=10)
    op._pending[(0, 0)] = _SentSegment(_policy(0, 5, origin=0), 0, 0, resend_at=20)
    for i in range(9):  # more far-ahead segments due now than the operator resends per step
        k0 = 500 + 5 * i
        op._pending[(0, k0)] = _SentSegment(_policy(k0, 5, origin=0), 0, k0, resend_at=20)
    steps = _resends(op, 20, 120)
    assert steps[0][0] == 20  # it went at once, ahead of the far ones
    assert np.all(np.diff(steps[0]) == 10)  # and every receipt_timeout, no backoff


def test_a_past_segment_queues_ahead_of_far_segments_on_the_bus() -> None:
    link = _timed()
    far = [_policy(300 + 5 * i, 5, origin=0) for i in range(20)]
    past = _policy(50, 5, origin=0)  # its steps are all past at step 100
    link.submit("operator", [*far, past], 1.0)
    link.collect("robot", 5.0)
    dlv = link.log.delivered_s
    assert dlv[len(far)] < min(dlv[: len(far)][1:])  # only the one under way goes first


class _DropFirstSegmentLink(TimedLink):
    """Timed and lossless, segments of 10 steps; the first copy of the first segment of the
    first policy is lost."""

    def __init__(self, transport, ts_s) -> None:
        super().__init__(transport, ts_s, LinkSettings("timed", latency_s=0.02, segment_steps=10))
        self.key: tuple[int, int] | None = None
        self.copies = 0

    def submit(self, side, msgs, t_s):
        keep = []
        for m in msgs:
            if isinstance(m, PolicyMsg):
                if self.key is None:
                    self.key = (m.origin_step, m.k0)
                if (m.origin_step, m.k0) == self.key:
                    self.copies += 1
                    if self.copies == 1:
                        continue
            keep.append(m)
        super().submit(side, keep, t_s)


def test_a_lost_first_segment_goes_again_in_time_to_take_effect_at_its_first_step():
    task = _paper(duration_s=3.0, delta_est=0.5, delta_ctrl=0.0, replan_period_s=1.0)
    setup = build_setup(task, 7, link=LinkSettings("timed", latency_s=0.02, segment_steps=10))
    link = _DropFirstSegmentLink(setup.transport, task.ts_s)
    setup.link = link
    op, rn = setup.operator, setup.robot
    assert op.retry_margin == 2 * op.receipt_timeout
    res = run_closed_loop(setup)
    assert link.copies >= 2  # lost once, sent again
    seg = rn.timeline.find(*link.key)
    assert seg is not None and seg.k_sw == seg.k0  # ... and there before its first step
    assert rn.counters.late_policies == 0 and rn.counters.expired_policies == 0
    assert res.summary["desync_events"] == 0 and res.summary["predictors_agree"]
    # the first policy takes effect the retry margin after the link could deliver it
    first = res.arrays["k_valid_ctrl"][0] - res.arrays["ctrl_steps"][0]
    assert first >= op.retry_margin


def _robot_node(**kw):
    from evtele.estimation.belief import Gaussian
    from evtele.nodes.robot_node import RobotNode

    class _Quiet:  # an estimation trigger that never fires
        def decide(self, p_hat, p_check):
            return False, 0.0

    class _Same:  # an estimator whose update keeps the belief
        def update(self, b, y):
            return b

    b0 = Gaussian(np.zeros(4), np.eye(4))
    return RobotNode(_Same(), None, _Quiet(), b0, u_min=-np.ones(2), u_max=np.ones(2), **kw)


def test_on_a_desync_the_robot_repeats_its_refused_receipts_too():
    from evtele.estimation.belief import Gaussian
    from evtele.wire import ReceiptStatus

    rn = _robot_node()
    refused = ReceiptMsg(MsgType.POLICY, 10, 30, ReceiptStatus.REFUSED, 5)
    old = ReceiptMsg(MsgType.POLICY, 2, 12, ReceiptStatus.REFUSED, 0)  # before the estimate
    rn._receipts[(5, 10)], rn._receipts[(0, 2)] = refused, old
    rn._unconfirmed[20] = Gaussian(np.zeros(4), np.eye(4), 20)
    out: list = []
    rn._on_estimate_receipt(20, ReceiptMsg(MsgType.ESTIMATE, 20, 20, ReceiptStatus.ADOPTED, 1), out)
    assert rn.in_desync  # the digest 1 is not the robot's
    assert refused in out and old not in out


def test_in_a_desync_the_resync_estimate_is_repeated_until_acknowledged():
    from evtele.estimation.belief import Gaussian

    rn = _robot_node(retransmit_after=4)
    rn._desync_since = 0
    rn._unconfirmed[0] = Gaussian(np.zeros(4), np.eye(4), 0)
    sent = [k for k in range(1, 14) if rn.sense(k, np.zeros(2)).gamma]
    assert sent == [4, 8, 12]  # the trigger is quiet, yet the estimate goes again
    rn._desync_since = None
    assert not any(rn.sense(k, np.zeros(2)).gamma for k in range(13, 30))  # not otherwise


def test_the_robot_closes_the_final_approach_on_its_own_estimate():
    from evtele.control.policies import AffinePolicy
    from evtele.estimation.belief import Gaussian

    rn = _robot_node(estimated_from=50)
    F = np.ones((100, 2, 4))
    rn.timeline.add(0, 0, 0, AffinePolicy(0, F, np.zeros((100, 2)), None, None))
    rn.p_hat = Gaussian(np.full(4, 0.1), np.eye(4), 49)  # p_pending stays at zero
    assert np.all(rn.applied_input(49) == 0.0)  # law (19) on the pending copy
    assert np.allclose(rn.applied_input(50), 0.4)  # law (20) on x_hat from step 50 on
    task = _paper(duration_s=3.0)
    K = int(round(task.duration_s / task.ts_s))
    timed = build_setup(task, 0, link=LinkSettings("timed", latency_s=0.02))
    assert timed.robot.estimated_from == K - 200  # the last 2 s on a timed link
    assert build_setup(task, 0, link=LinkSettings("ideal")).robot.estimated_from is None


def test_a_held_segment_is_asked_for_again_only_after_it_could_have_arrived():
    from evtele.nodes.operator_node import _SentSegment

    op = _op_node(receipt_timeout=10)
    op.lead_steps = lambda k, nbytes: 30  # a busy channel: 30 steps to deliver
    op.encoded_size = lambda msg: 100
    seg = _SentSegment(_policy(400, 5, origin=0), 0, 400, resend_at=50, held=True)
    op._pending[(0, 400)] = seg
    steps = _resends(op, 0, 95)[400]
    assert steps == [50, 90]  # released at 50; again 30 + receipt_timeout steps later
    assert op.counters.retransmissions == 1
