"""What the nodes' conversions between the maths and the wire decide (docs/MUTATION.md).

Written against mutants of ``evtele/nodes/`` that only whole episodes noticed (each
such survivor costs every episode test); these call the functions directly.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from evtele.control.policies import AffinePolicy
from evtele.estimation.belief import Gaussian
from evtele.nodes.base import NodeCounters
from evtele.nodes.convert import (
    affine_arrays,
    belief_from_msg,
    belief_from_msg_checked,
    estimate_msg,
    policy_from_msg,
    policy_from_wire,
    policy_msg,
)
from evtele.security.plausibility import Plausibility
from evtele.wire import EstimateMsg, PolicyMsg

U_MIN, U_MAX = np.array([-2.0]), np.array([3.0])


def _limits(**kw):
    base = dict(
        max_gain=10.0,
        max_offset=10.0,
        x_lo=(-1.0, -1.0),
        x_hi=(1.0, 1.0),
        max_std=(2.0, 2.0),
        max_lead_steps=5,
    )
    return Plausibility(**{**base, **kw})


def test_an_estimate_message_carries_the_belief_and_back():
    b = Gaussian(np.array([0.25, -0.5]), np.array([[1.0, 0.1], [0.1, 2.0]]), 9)
    msg = estimate_msg(b)
    assert msg.step == 9
    np.testing.assert_array_equal(msg.mean, b.mean)
    np.testing.assert_array_equal(msg.cov, b.cov)
    back = belief_from_msg(msg)
    assert back.k == 9 and type(back.k) is int
    np.testing.assert_array_equal(back.mean, b.mean)
    np.testing.assert_array_equal(back.cov, b.cov)


def test_the_operator_takes_an_estimate_of_this_or_an_earlier_step():
    c = NodeCounters()
    msg = EstimateMsg(4, np.array([0.1, 0.2]), np.diag([0.5, 0.25]))
    for k in (4, 10):
        got = belief_from_msg_checked(msg, 2, k, c)
        assert got is not None and got.k == 4
        np.testing.assert_array_equal(got.mean, msg.mean)
        np.testing.assert_array_equal(got.cov, msg.cov)
    assert belief_from_msg_checked(msg, 2, 4, c, _limits()) is not None  # plausible
    assert c.n_rejected == 0 and c.received == 0  # counting what is adopted is the node's


@pytest.mark.parametrize(
    "msg,n,k,limits,reason",
    [
        ("not a message", 2, 5, None, "unexpected_type"),
        (PolicyMsg(0, np.zeros((1, 1, 2)), np.zeros((1, 1))), 2, 5, None, "unexpected_type"),
        (EstimateMsg(1, np.zeros(3), np.eye(3)), 2, 5, None, "wrong_dimension"),
        (EstimateMsg(6, np.zeros(2), np.eye(2)), 2, 5, None, "future_step"),
        (EstimateMsg(1, np.array([np.nan, 0.0]), np.eye(2)), 2, 5, None, "non_finite"),
        (EstimateMsg(1, np.zeros(2), np.diag([1.0, np.inf])), 2, 5, None, "non_finite"),
        (EstimateMsg(1, np.zeros(2), np.diag([1.0, -1.0])), 2, 5, None, "covariance_not_pd"),
        (EstimateMsg(1, np.zeros(2), np.diag([1.0, 0.0])), 2, 5, None, "covariance_not_pd"),
        (EstimateMsg(1, np.array([0.0, 1.5]), np.eye(2)), 2, 5, _limits(), "implausible"),
        (EstimateMsg(1, np.zeros(2), 9.0 * np.eye(2)), 2, 5, _limits(), "implausible"),
    ],
)
def test_an_unusable_estimate_is_counted_under_its_reason(msg, n, k, limits, reason):
    c = NodeCounters()
    assert belief_from_msg_checked(msg, n, k, c, limits) is None
    assert dict(c.rejected) == {reason: 1}


def test_a_policy_message_is_the_affine_policy_and_back():
    F = np.arange(12.0).reshape(3, 2, 2)
    r = np.arange(6.0).reshape(3, 2)
    pol = AffinePolicy(5, F, r)
    x_ref = np.ones((4, 2))
    msg = policy_msg(pol, origin=2, x_ref=x_ref)
    assert (msg.k0, msg.origin, type(msg.k0)) == (5, 2, int)
    np.testing.assert_array_equal(msg.F, F)
    np.testing.assert_array_equal(msg.r, r)
    np.testing.assert_array_equal(msg.x_ref, x_ref[:3])
    assert policy_msg(pol).origin is None and policy_msg(pol).x_ref is None
    assert policy_msg(pol, x_ref=np.ones((2, 2))).x_ref is None  # shorter than the horizon
    assert policy_msg(pol, x_ref=np.ones(6)).x_ref is None  # not [M, nx]
    assert policy_msg(pol, x_ref=np.ones((3, 2))).x_ref is not None  # exactly M rows
    lo, hi = np.array([-2.0, -1.0]), np.array([3.0, 4.0])
    back = policy_from_wire(msg, lo, hi)
    assert isinstance(back, AffinePolicy) and back.k0 == 5 and type(back.k0) is int
    np.testing.assert_array_equal(back.F, F)
    np.testing.assert_array_equal(back.r, r)
    np.testing.assert_array_equal(back.u_min, lo)
    np.testing.assert_array_equal(back.u_max, hi)


def test_affine_arrays_of_a_constant_gain_and_of_a_policy_without_offsets():
    K = np.array([[1.0, 2.0]])
    F, r = affine_arrays(SimpleNamespace(F=K, r=None, k0=0))
    assert F.shape == (1, 1, 2) and F.dtype == np.float64
    np.testing.assert_array_equal(F[0], K)
    np.testing.assert_array_equal(r, np.zeros((1, 1)))
    F, r = affine_arrays(SimpleNamespace(F=K, r=np.array([0.5]), k0=0))
    np.testing.assert_array_equal(r, [[0.5]])
    F, r = affine_arrays(SimpleNamespace(F=K, k0=0))  # no r at all
    np.testing.assert_array_equal(r, np.zeros((1, 1)))
    F3 = np.ones((4, 1, 2))
    F, r = affine_arrays(SimpleNamespace(F=F3, r=np.full((4, 1), 2.0), k0=0))
    assert F.shape == (4, 1, 2) and r.shape == (4, 1)


def test_the_robot_takes_a_policy_that_fits_and_starts_now_or_later():
    c = NodeCounters()
    msg = PolicyMsg(7, np.full((3, 1, 2), 0.5), np.full((3, 1), 0.25))
    for k in (2, 7, 9):
        got = policy_from_msg(msg, 2, 1, U_MIN, U_MAX, k, c, _limits())
        assert isinstance(got, AffinePolicy) and got.k0 == 7
        np.testing.assert_array_equal(got.F, msg.F)
        np.testing.assert_array_equal(got.u_max, U_MAX)
    assert policy_from_msg(msg, 2, 1, U_MIN, U_MAX, 100, c) is not None  # no limits
    assert c.n_rejected == 0


@pytest.mark.parametrize(
    "msg,k,limits,reason",
    [
        (EstimateMsg(1, np.zeros(2), np.eye(2)), 5, None, "unexpected_type"),
        (PolicyMsg(0, np.zeros((2, 1, 3)), np.zeros((2, 1))), 5, None, "wrong_dimension"),
        (PolicyMsg(0, np.zeros((2, 2, 2)), np.zeros((2, 2))), 5, None, "wrong_dimension"),
        (PolicyMsg(0, np.full((2, 1, 2), np.nan), np.zeros((2, 1))), 5, None, "non_finite"),
        (PolicyMsg(0, np.zeros((2, 1, 2)), np.full((2, 1), np.inf)), 5, None, "non_finite"),
        (PolicyMsg(0, np.full((2, 1, 2), 11.0), np.zeros((2, 1))), 1, _limits(), "implausible"),
        (PolicyMsg(0, np.zeros((2, 1, 2)), np.full((2, 1), -11.0)), 1, _limits(), "implausible"),
        (PolicyMsg(20, np.zeros((2, 1, 2)), np.zeros((2, 1))), 1, _limits(), "implausible"),
        (PolicyMsg(0, np.zeros((2, 1, 2)), np.zeros((2, 1))), 2, _limits(), "implausible"),
    ],
)
def test_an_unusable_policy_is_counted_under_its_reason(msg, k, limits, reason):
    c = NodeCounters()
    assert policy_from_msg(msg, 2, 1, U_MIN, U_MAX, k, c, limits) is None
    assert dict(c.rejected) == {reason: 1}


# ------------------------------------------------------------ the policy timeline
def _reference_segment_at(segments, k):
    """The rule of evtele/nodes/timeline.py, by brute force: among the segments in force
    by ``k``, the newest origin; of that origin, the segment that starts last."""
    live = [s for s in segments if s.k_sw <= k]
    if not live:
        return None
    origin = max(s.origin for s in live)
    ours = [s for s in live if s.origin == origin]
    return max(ours, key=lambda s: (s.k0, s.k_sw))


def _policy(k0, M, tag):
    # u = F x + r with a distinct r per segment and step: which row ran is visible
    F = np.full((M, 1, 2), 0.01 * tag)
    r = (1000.0 * tag + np.arange(M, dtype=float))[:, None]
    return AffinePolicy(k0, F, r)


def test_the_timeline_runs_the_segment_the_rule_names_at_every_step():
    from evtele.nodes.timeline import PolicyTimeline, TimelinePolicy

    rng = np.random.default_rng(11)
    for _ in range(30):
        tl = PolicyTimeline(1)
        assert tl.segment_at(0) is None and tl.newest_origin is None and len(tl) == 0
        np.testing.assert_array_equal(tl.input(3, np.ones(2)), [0.0])
        added = {}
        for tag in range(1, int(rng.integers(1, 9))):
            origin = int(rng.integers(0, 4)) * 10
            k0 = origin + int(rng.integers(0, 10))
            if (origin, k0) in added:
                continue
            k_sw = k0 + int(rng.integers(0, 4))
            seg = tl.add(origin, k0, k_sw, _policy(k0, int(rng.integers(1, 6)), tag))
            assert (seg.origin, seg.k0, seg.k_sw) == (origin, k0, k_sw) and tl.last is seg
            added[(origin, k0)] = seg
            if rng.random() < 0.3:  # a receipt moves or removes a segment
                o, k = list(added)[int(rng.integers(0, len(added)))]
                old = added.pop((o, k))
                new_sw = None if rng.random() < 0.5 else old.k_sw + int(rng.integers(0, 3))
                changed = tl.correct(o, k, new_sw)
                if new_sw is None:
                    assert changed == old.k_sw
                else:
                    assert changed == (None if new_sw == old.k_sw else min(old.k_sw, new_sw))
                    added[(o, k)] = tl.find(o, k)
                    assert added[(o, k)].k_sw == new_sw
        segs = list(added.values())
        assert len(tl) == len(segs) and set(tl.segments) == set(segs)
        assert tl.newest_origin == (max(s.origin for s in segs) if segs else None)
        copy = tl.copy()
        for k in range(0, 45):
            want = _reference_segment_at(segs, k)
            assert tl.segment_at(k) == want, k
            assert copy.segment_at(k) == want
            x = np.array([1.0, -2.0])
            u = tl.input(k, x)
            np.testing.assert_array_equal(u, [0.0] if want is None else want.policy(k, x))
            assert tl.policy_at(k) is (None if want is None else want.policy)
            assert tl.single_from(k) == all(s.k_sw <= k for s in segs)
        for o in {s.origin for s in segs} | {99}:
            mine = [s for s in segs if s.origin == o]
            assert tl.segments_of(o) == tuple(sorted(mine, key=lambda s: (s.k_sw, s.k0)))
        assert tl.switch_steps(3, 30) == sorted({s.k_sw for s in segs if 3 < s.k_sw < 30})
        assert tl.find(99, 0) is None and tl.find(0, 99) is None
        assert tl.correct(99, 0, 5) is None and tl.correct(0, 999, 5) is None
        # as one policy from step 2 on: the same inputs, row by row and at once
        tp = TimelinePolicy(tl, 2, 40, np.array([-1e9]), np.array([1e9]))
        assert (tp.k0, tp.horizon, tp.nu) == (2, 38, 1)
        F_out, r_out = np.full((38, 1, 2), np.nan), np.full((38, 1), np.nan)
        tp.affine_rows(2, 38, 2, F_out, r_out)
        for i in range(38):
            F_i, r_i = tp.affine_terms(i)
            np.testing.assert_array_equal(r_out[i], r_i)
            np.testing.assert_array_equal(F_out[i], 0.0 if F_i is None else F_i)
            x = np.array([0.5, 0.25])
            np.testing.assert_allclose(tp(2 + i, x), F_out[i] @ x + r_out[i], rtol=1e-12)
    # removing the last segment of an origin forgets the origin
    tl = PolicyTimeline(1)
    tl.add(5, 5, 5, _policy(5, 2, 1))
    tl.add(9, 9, 9, _policy(9, 2, 2))
    assert tl.correct(9, 9, None) == 9 and tl.newest_origin == 5 and tl.segments_of(9) == ()
    assert tl.segment_at(20).origin == 5
    assert TimelinePolicy(tl, 7, 7, np.array([-1.0]), np.array([1.0])).horizon == 1


@pytest.mark.parametrize("look_first", [False, True], ids=["cold", "cached"])
def test_of_two_segments_with_the_same_start_the_later_switch_is_in_force(look_first):
    from evtele.nodes.timeline import PolicyTimeline

    tl = PolicyTimeline(1)
    a = tl.add(0, 5, 5, _policy(5, 3, 1))
    if look_first:  # the running best is kept and extended by an append
        assert tl.segment_at(6) is a
    b = tl.add(0, 5, 7, _policy(5, 3, 2))  # the same segment again, switching later
    assert tl.segment_at(6) is a
    assert tl.segment_at(7) is b and tl.segment_at(30) is b
    c = tl.add(0, 4, 8, _policy(4, 3, 3))  # an earlier start switching later: not in force
    assert tl.segment_at(9) is b and c in tl.segments
