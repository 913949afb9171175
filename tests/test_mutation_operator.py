"""The operator's control decision (eq. 16, 17) on what the robot will run, asserted
against a statement of it built from public pieces (the timeline, the controller's J).

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(docs/MUTATION.md): the trigger with ``j_pi = "sigma_points"``, compact policies sent as
segments over a timed link, and a second decision on a timeline that already holds a
policy. Short horizons (1 s episodes, a dozen steps), the memory transport.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control.policies import AffinePolicy
from evtele.estimation.belief import Gaussian
from evtele.nodes.convert import estimate_msg, policy_from_wire, policy_msg
from evtele.nodes.timeline import TimelinePolicy
from evtele.policy_codec import PolicySelector, make_encoding
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.wire import Codec, MsgType, PolicyMsg, ReceiptMsg, ReceiptStatus

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
SEGMENTS = LinkSettings("timed", latency_s=0.02, segment_steps=10)


def _operator(link: LinkSettings | None = None, **over):
    task = load_task(TASK).with_overrides(duration_s=1.0, **over)
    return build_setup(task, 0, link=link).operator


def _J(op, policy, k, x) -> float:
    return float(op.controller.cost_of(policy, k, np.asarray(x)))


def _runs(op, timeline, k) -> TimelinePolicy:
    """What ``timeline`` makes the robot run from ``k`` on."""
    return TimelinePolicy(timeline, k, op.k_end, op.u_min, op.u_max)


def _designed_tails(op, k: int, k_valid: int, S: int) -> list[AffinePolicy]:
    """The designed policy of the decision at ``k`` from ``k_valid`` on, cut every S steps."""
    new = op.controller.last_result.policy
    F, r = np.asarray(new.F), np.asarray(new.r)
    assert new.k0 == k
    end = new.k0 + F.shape[0]
    return [
        AffinePolicy(a, F[a - k : a - k + S], r[a - k : a - k + S], new.u_min, new.u_max)
        for a in range(k_valid, end, S)
    ]


# ------------------------------------------------------------ j_pi = "sigma_points"
@pytest.mark.parametrize("encoding", ["full", "knots16"])
def test_with_sigma_points_the_trigger_compares_expected_costs_over_the_predicted_belief(
    encoding,
):
    """``j_pi = "sigma_points"``: J_new and J_old are means of J over the 2 nx sigma points
    of the predicted belief, and d_ctrl (17) is their difference, not the nominal one; J_new
    is that of the policy as it would be sent (compact: decoded)."""
    op = _operator(j_pi="sigma_points", policy_encoding=encoding)
    assert op.j_pi == "sigma_points"
    assert op.step(0, (), decide=True).decision.gamma  # the first decision sends
    for k in range(1, 5):
        op.step(k)
    old = op.policy
    st = op.step(5, (), decide=True)
    dec = st.decision
    assert dec is not None and not dec.gamma  # the belief barely moved: nothing sent
    new = op.controller.last_result.policy
    if encoding != "full":  # what the robot would run: the decoded compact message
        xs = np.asarray(op.controller.last_result.xs)[: new.horizon]
        sent = Codec().preview(policy_msg(new, x_ref=xs), make_encoding(encoding))
        new = policy_from_wire(sent, op.u_min, op.u_max)
    pts = st.p_check.sigma_points()
    assert pts.shape == (8, 4)

    def E(policy) -> float:
        return float(np.mean([_J(op, policy, 5, x) for x in pts]))

    assert dec.J_new == pytest.approx(E(new), rel=1e-12)
    assert dec.J_exec == pytest.approx(E(old), rel=1e-12)
    assert dec.d_trigger == pytest.approx(abs(E(new) - E(old)), rel=1e-6, abs=1e-18)
    assert dec.d_after == dec.d_trigger
    # not the nominal costs (the rollouts from the mean)
    mean = st.p_check.mean
    assert dec.J_exec != pytest.approx(_J(op, old, 5, mean), rel=1e-9)
    assert dec.J_new != pytest.approx(_J(op, new, 5, mean), rel=1e-9)


# ------------------------------------------------------------ compact segments, timed link
@pytest.mark.parametrize(
    "encoding,S", [("knots16", 10), ("knots8z", 10), ("knots16", 1), ("full", 1)]
)
def test_compact_segments_are_the_designed_tails_encoded_around_their_nominal_states(encoding, S):
    """On a timed link with S-step segments, the first decision sends the designed
    policy from k_valid on, cut every S steps, each segment encoded with the chosen
    preset around the nominal states it was designed on, as one decision (origin 0)."""
    op = _operator(LinkSettings("timed", latency_s=0.02, segment_steps=S), policy_encoding=encoding)
    assert op.segment_steps == S and op.lead_steps is not None
    x0 = np.array(op.p_check.mean)
    st = op.step(0, (), decide=True)
    dec = st.decision
    assert dec is not None and dec.gamma and dec.k_valid > 0 and dec.encoding == encoding
    sent = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    xs = np.asarray(op.controller.last_result.xs)
    tails = _designed_tails(op, 0, dec.k_valid, S)
    assert [(m.k0, m.horizon, m.origin) for m in sent] == [(t.k0, t.horizon, 0) for t in tails]
    assert len(sent) > 2
    enc, codec = make_encoding(encoding), Codec()
    assert dec.bytes_sent == sum(op.encoded_size(m) for m in sent)
    for m, t in zip(sent, tails, strict=True):
        want = codec.preview(policy_msg(t, origin=0, x_ref=xs[t.k0 : t.k0 + t.horizon]), enc)
        assert m.encoding == encoding and m.body == want.body
        np.testing.assert_array_equal(m.F, want.F)
        np.testing.assert_array_equal(m.r, want.r)
    # the operator holds the decoded segments, and J_exec is what they make the robot run
    for m in sent:
        held = op.timeline.segment_at(m.k0).policy
        np.testing.assert_array_equal(held.F, policy_from_wire(m, op.u_min, op.u_max).F)
    assert dec.J_exec == pytest.approx(_J(op, _runs(op, op.timeline, 0), 0, x0), rel=1e-12)


WHOLE = LinkSettings("timed", latency_s=0.02)  # lossless: whole policies, no segments

# On WHOLE, a later decision's what-if must record the candidate as the operator will: a
# whole policy under its own k0 (PolicyMsg.origin_step). Under the decision step k, the
# policy in force (origin = its k0 > k when the lead exceeds the replanning period)
# outranked it, the candidate never took effect in the what-if, and d_ctrl was 0 at every
# decision after the first (found by these tests, fixed in OperatorNode.decide/_compact).


@pytest.mark.parametrize(
    "link,encoding,u_max",
    [
        (SEGMENTS, "knots16", None),
        (SEGMENTS, "auto", None),
        # the full policy from k_valid on, inputs at their limits
        (SEGMENTS, "full", (1.0, 1.0)),
        (WHOLE, "full", (1.0, 1.0)),
        (WHOLE, "knots16", None),
    ],
    ids=[
        "segments-knots16",
        "segments-auto",
        "segments-full-saturated",
        "whole-full-saturated",
        "whole-knots16",
    ],
)
def test_a_later_decision_compares_the_candidate_with_what_the_robot_runs(link, encoding, u_max):
    """At decisions after the first (the timeline already holds a policy), d_ctrl (17) is
    |J(what the robot runs once the new parts are in) - J(what it runs now)|: with
    delta_ctrl = 0 every decision sends, so the first is J_exec."""
    op = _operator(link, policy_encoding=encoding, delta_ctrl=0.0, u_max=u_max)
    checked = 0
    for k in range(16):
        before = op.timeline.copy()
        st = op.step(k, (), decide=k % 5 == 0)
        dec = st.decision
        if dec is None or k == 0:
            continue
        assert dec.gamma and dec.k_valid > k
        x = st.p_check.mean
        J_old = _J(op, _runs(op, before, k), k, x)
        J_now = _J(op, _runs(op, op.timeline, k), k, x)
        assert dec.J_exec == pytest.approx(J_now, rel=1e-12)
        # the full candidate is the designed policy, the robot runs its float32 image
        rel = 1e-6 if encoding == "full" else 1e-9
        assert dec.d_trigger == pytest.approx(abs(J_now - J_old), rel=rel)
        assert dec.d_trigger > 0
        checked += 1
    assert checked == 3


class _Spy:
    """A PolicySelector that records what the operator asks it (its public protocol)."""

    def __init__(self, inner: PolicySelector) -> None:
        self.inner = inner
        self.calls: list = []

    @property
    def is_full(self) -> bool:
        return self.inner.is_full

    @property
    def encoding(self) -> str:
        return self.inner.encoding

    def select(self, msg, codec, cost, J_full):
        sel = self.inner.select(msg, codec, cost, J_full)
        # the cost of the pick, and of the full part itself as the robot would decode it
        full = PolicyMsg(msg.k0, msg.F, msg.r, msg.origin)
        self.calls.append((msg, J_full, sel.msg, cost(sel.msg), cost(full), sel.encoding))
        return sel


_SATURATED = {"policy_encoding": "auto", "u_max": (1.0, 1.0)}


@pytest.mark.parametrize(
    "link,over,decisions",
    [
        (SEGMENTS, {"policy_encoding": "knots16"}, (0, 5, 10)),
        # whole policies that take effect after the decision, inputs at their limits: the
        # first decision (an empty timeline), then later ones
        (WHOLE, _SATURATED, (0,)),
        (WHOLE, _SATURATED, (0, 5, 10)),
    ],
    ids=["segments", "whole-saturated-first", "whole-saturated"],
)
def test_the_selector_is_asked_each_part_with_the_cost_of_the_robots_whole_run(
    link, over, decisions
):
    """For part i the selector gets the full part (with its nominal states) and a cost
    whose value for a candidate is J of the run with the parts chosen before it, the
    candidate, and the full parts after it, on the timeline already there (none at the
    first decision); J_full is J of the run with every part full."""
    op = _operator(link, delta_ctrl=0.0, **over)
    spy = _Spy(op.selector)
    op.selector = spy
    S = op.segment_steps or 10**6
    checked = 0
    for k in range(max(decisions) + 1):
        before = op.timeline.copy()
        spy.calls.clear()
        st = op.step(k, (), decide=k in decisions)
        dec = st.decision
        if dec is None:
            continue
        x = st.p_check.mean
        xs = np.asarray(op.controller.last_result.xs)
        tails = _designed_tails(op, k, dec.k_valid, S)
        assert dec.k_valid >= k and len(spy.calls) == len(tails)
        assert (dec.k_valid > k) == (link is not None)

        def J_with(parts, k=k, before=before, x=x) -> float:
            trial = before.copy()
            for p in parts:
                # under the origin the operator records it with (PolicyMsg.origin_step)
                trial.add(k if op.segment_steps else p.k0, p.k0, p.k0, p)
            return _J(op, _runs(op, trial, k), k, x)

        J_full = J_with(tails)
        chosen = [policy_from_wire(c[2], op.u_min, op.u_max) for c in spy.calls]
        origin = k if op.segment_steps else None
        for i, (msg, J_full_given, _, J_picked, J_full_part, _) in enumerate(spy.calls):
            t = tails[i]
            assert (msg.k0, msg.horizon, msg.origin) == (t.k0, t.horizon, origin)
            np.testing.assert_array_equal(msg.F, t.F)
            np.testing.assert_array_equal(msg.x_ref, xs[t.k0 - k : t.k0 - k + t.horizon])
            assert J_full_given == pytest.approx(J_full, rel=1e-12)
            assert J_picked == pytest.approx(J_with([*chosen[: i + 1], *tails[i + 1 :]]), rel=1e-12)
            # a candidate is run with the robot's input limits, as the robot decodes it
            full_i = policy_from_wire(policy_msg(t), op.u_min, op.u_max)
            J_i_full = J_with([*chosen[:i], full_i, *tails[i + 1 :]])
            assert J_full_part == pytest.approx(J_i_full, rel=1e-12)
        assert dec.J_exec == pytest.approx(J_with(chosen), rel=1e-12)
        assert dec.encoding == ",".join(dict.fromkeys(c[5] for c in spy.calls))
        checked += 1
    assert checked == len(decisions)


# ------------------------------------------------------------ policy receipts
def _segmented_after_first_decision():
    """A segmented operator after its first decision: segments of origin 0 at 37, 47, ..."""
    op = _operator(SEGMENTS, policy_encoding="knots16")
    st = op.step(0, (), decide=True)
    k0s = [int(m.k0) for m in st.outbox if isinstance(m, PolicyMsg)]
    assert k0s[:3] == [37, 47, 57] and len(k0s) == 7
    return op, k0s


def _receipt(k0, at=None, status=ReceiptStatus.ADOPTED, cover=0, origin=0):
    return ReceiptMsg(MsgType.POLICY, k0, k0 if at is None else at, status, origin, cover)


def test_a_cumulative_receipt_confirms_the_segments_it_covers_and_no_more():
    op, k0s = _segmented_after_first_decision()
    c = op.counters
    assert op.policy_in_flight(37) and not op.policy_in_flight(36)
    op.step(1, [_receipt(57, cover=20)])  # 57, and 37 and 47 through its cover
    assert (c.receipts, c.receipts_covered, c.n_rejected) == (1, 2, 0)
    assert not op.policy_in_flight(66) and op.policy_in_flight(67)  # 67 on: not confirmed
    op.step(2, [_receipt(67, cover=5)])  # covers nothing (57 is 10 steps before)
    assert (c.receipts, c.receipts_covered, c.n_rejected) == (2, 2, 0)
    assert not op.policy_in_flight(76) and op.policy_in_flight(77)
    op.step(3, [_receipt(67)])  # a repeated receipt confirms nothing: rejected
    assert c.receipts == 2 and c.rejected == {"unexpected_receipt": 1}
    op.step(4, [_receipt(87, cover=10, origin=9)])  # another origin's cover: nothing
    assert c.receipts == 2 and c.rejected == {"unexpected_receipt": 2}
    op.step(5, [_receipt(77)])
    op.step(6, [_receipt(77, cover=10)])  # 77 again, and 67 is confirmed already
    assert c.rejected == {"unexpected_receipt": 3}
    assert (c.receipts, c.receipts_covered) == (3, 2)
    assert c.desyncs_detected == 0 and not op.desync_events


def test_a_receipt_that_only_covers_earlier_segments_is_not_an_unexpected_one():
    op, _ = _segmented_after_first_decision()
    c = op.counters
    op.step(1, [_receipt(47)])
    op.step(2, [_receipt(47, cover=10)])  # 47 again, but it covers 37: that counts
    assert (c.receipts, c.receipts_covered, c.n_rejected) == (1, 1, 0)
    assert not op.policy_in_flight(56) and op.policy_in_flight(57)


def test_a_refused_segment_leaves_the_operators_timeline():
    op, _ = _segmented_after_first_decision()
    held = op.timeline.segment_at(47).policy
    op.step(1, [_receipt(47, at=47, status=ReceiptStatus.REFUSED)])
    assert op.counters.receipts == 1
    assert op.timeline.segment_at(47) is None or op.timeline.segment_at(47).policy is not held
    np.testing.assert_array_equal(op.timeline.segment_at(57).policy.F.shape, (10, 2, 4))


def test_a_late_switch_found_before_its_step_is_no_desync():
    """The robot switched at 39, not 37, and says so at step 10: the operator corrects
    its record; its predictor has not used step 37's input yet, so no desync."""
    op, _ = _segmented_after_first_decision()
    op.step(1, [_receipt(37, at=39, status=ReceiptStatus.LATE)])
    assert op.counters.receipts == 1 and op.counters.desyncs_detected == 0
    assert op.timeline.segment_at(38) is None or op.timeline.segment_at(38).k0 != 37
    assert op.timeline.segment_at(39).k0 == 37


def _run_to(op, k_from, k_to):
    for k in range(k_from, k_to):
        op.step(k)


def test_a_late_switch_found_after_it_is_a_desync_until_now():
    """Told at 41 that segment 37 took effect at 39: the predictor ran on the wrong
    input from 37 on, so the operator rebuilds it (the rebuilt one differs) and counts a
    desync from 37 to 41."""
    op, _ = _segmented_after_first_decision()
    _run_to(op, 1, 41)
    before = op.p_check
    st = op.step(41, [_receipt(37, at=39, status=ReceiptStatus.LATE)])
    assert op.counters.desyncs_detected == 1
    ev = op.desync_events[-1]
    assert (ev.side, ev.start, ev.end) == ("operator", 37, 41)
    # the predictor at 41 was rebuilt with no input from the policy at 37 and 38
    assert not np.array_equal(st.p_check.mean, before.mean)


def test_a_late_switch_a_newer_estimate_made_irrelevant_ends_with_that_estimate():
    """Told at 41 that segment 37 took effect at 38, after adopting an estimate of step
    39: the rebuilt predictor is the same, and the desync ended at 39."""
    op, _ = _segmented_after_first_decision()
    _run_to(op, 1, 39)
    est = Gaussian(np.array(op.p_check.mean) + 0.01, np.array(op.p_check.cov), 39)
    assert op.step(39).adopted == 0
    st = op.step(40, [estimate_msg(est)])
    assert op.counters.received == 1 and st.adopted == 1
    op.step(41, [_receipt(37, at=38, status=ReceiptStatus.LATE)])
    assert op.counters.desyncs_detected == 1
    ev = op.desync_events[-1]
    assert (ev.start, ev.end) == (37, 39)
    # a second one is counted too
    _run_to(op, 42, 50)
    op.step(50, [_receipt(47, at=49, status=ReceiptStatus.LATE)])
    assert op.counters.desyncs_detected == 2 and len(op.desync_events) == 2
    assert (op.desync_events[-1].start, op.desync_events[-1].end) == (47, 50)


def test_an_operator_without_its_links_codec_encodes_with_the_default_one():
    """A node built without ``codec`` (an operator outside an episode) still sends compact
    policies: the default Codec's, the same bytes as the link's float32 codec."""
    op = _operator(SEGMENTS, policy_encoding="knots16")
    bare = _operator(SEGMENTS, policy_encoding="knots16")
    bare.codec = None
    sent = [m for m in op.step(0, (), decide=True).outbox if isinstance(m, PolicyMsg)]
    bare_sent = [m for m in bare.step(0, (), decide=True).outbox if isinstance(m, PolicyMsg)]
    assert [m.body for m in bare_sent] == [m.body for m in sent] and len(sent) == 7


# ------------------------------------------------------------ the decision's record
def test_a_decision_reports_the_solvers_iterations():
    op = _operator(policy_encoding="full")
    dec = op.step(0, (), decide=True).decision
    assert dec.iterations == op.controller.last_result.iterations > 1
    assert not dec.replan_failed and dec.k_valid == 0 and dec.encoding == "full"


@pytest.mark.parametrize("link", [None, SEGMENTS], ids=["ideal", "segments"])
def test_a_failed_replan_keeps_the_robots_policy_and_sends_nothing(monkeypatch, link):
    """Every recovery step of the replan at 5 fails: the operator keeps the policy the
    robot has, sends nothing, and reports J of what the robot runs as J_new and J_exec."""
    from evtele.control.ilqg import ILQGSolver
    from evtele.errors import SolverError

    op = _operator(link, policy_encoding="full")
    op.step(0, (), decide=True)
    for k in range(1, 5):
        op.step(k)
    n_parts = len(op.timeline)
    before = op.timeline.copy()

    def fail(self, *a, **kw):
        raise SolverError("injected failure")

    monkeypatch.setattr(ILQGSolver, "solve", fail)
    st = op.step(5, (), decide=True)
    dec = st.decision
    assert dec.replan_failed and op.controller.last_result.replan_failed
    assert dec.k == 5 and dec.gamma is False and dec.bytes_sent == 0 and dec.k_valid == -1
    assert not [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert len(op.timeline) == n_parts
    J = _J(op, _runs(op, before, 5), 5, st.p_check.mean)
    assert dec.J_new == dec.J_exec == pytest.approx(J, rel=1e-12)
    assert (dec.d_trigger, dec.d_after) == (0.0, 0.0)
    assert dec.iterations == int(op.controller.last_result.iterations)


def test_a_failed_first_design_sends_the_controllers_fallback(monkeypatch):
    """With no policy on the robot yet, a failed design is not kept back: the operator
    sends the controller's fallback (a gravity-holding policy) so the robot has one."""
    from evtele.control.ilqg import ILQGSolver
    from evtele.errors import SolverError

    def fail(self, *a, **kw):
        raise SolverError("injected failure")

    monkeypatch.setattr(ILQGSolver, "solve", fail)
    op = _operator(policy_encoding="full")
    st = op.step(0, (), decide=True)
    dec = st.decision
    assert dec.replan_failed and dec.gamma and dec.bytes_sent > 0
    (msg,) = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert len(op.timeline) == 1 and msg.k0 == 0


@pytest.mark.parametrize("link", [WHOLE, SEGMENTS], ids=["whole", "segments"])
def test_a_policy_that_could_only_take_effect_after_the_horizon_is_not_sent(link):
    """Near the end the link's lead carries k_valid past the horizon: nothing to send, even
    with delta_ctrl = 0; the decision reports J of what the robot runs."""
    op = _operator(link, policy_encoding="full", delta_ctrl=0.0)
    op.step(0, (), decide=True)
    k = op.k_end - 3
    _run_to(op, 1, k)
    before = op.timeline.copy()
    st = op.step(k, (), decide=True)
    dec = st.decision
    assert dec.gamma is False and dec.bytes_sent == 0 and dec.k_valid == -1
    assert not [m for m in st.outbox if isinstance(m, PolicyMsg)]
    J_old = _J(op, _runs(op, before, k), k, st.p_check.mean)
    assert dec.J_exec == pytest.approx(J_old, rel=1e-12)
    assert dec.J_new == pytest.approx(J_old, rel=1e-12) and dec.d_trigger == 0.0
