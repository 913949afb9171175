"""When a decided policy can take effect (``OperatorNode._plan``) and what a decision
records (``ControlDecision``): over a timed link a constant-gain policy (one row, eq. 8)
goes as one message that takes effect once it can have arrived, and holds from there on;
each decision reports its step, whether it sent, d_ctrl after it, J of what the robot
runs, the solver's iterations, and the operator counts what it sent.

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(docs/MUTATION.md). KF + LQR on the double integrator, and the arm: a few steps each,
the memory transport.
"""

from __future__ import annotations

import numpy as np
import pytest
from linear_fixtures import double_integrator_setup

from evtele.control.policies import AffinePolicy
from evtele.nodes.convert import policy_msg
from evtele.policy_codec import make_encoding
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.transport.link import LinkSettings
from evtele.wire import PolicyMsg


@pytest.mark.parametrize("latency_s", [None, 0.02, 0.05])
def test_a_constant_gain_policy_goes_as_one_message_from_when_it_can_arrive(latency_s):
    link = None if latency_s is None else LinkSettings("timed", latency_s=latency_s)
    s = double_integrator_setup(link)
    op = s.operator
    st = op.step(0, (), decide=True)
    dec = st.decision
    assert dec is not None and dec.gamma
    (msg,) = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert msg.horizon == 1 and msg.k0 == dec.k_valid
    if latency_s is None:
        assert dec.k_valid == 0
    else:  # it takes effect when it can be there: its frames plus the latency
        nbytes = op.encoded_size(msg)
        assert dec.k_valid == op.lead_steps(0, nbytes) >= round(latency_s / 0.01)
    gain = np.asarray(op.controller.F)
    np.testing.assert_allclose(msg.F[0], gain, rtol=1e-6)  # float32 on the wire
    # the operator's record holds it from k_valid on, for ever (a one-row policy)
    assert op.timeline.policy_at(dec.k_valid) is not None
    assert op.timeline.policy_at(dec.k_valid + 1000) is not None
    if dec.k_valid > 0:
        assert op.timeline.policy_at(dec.k_valid - 1) is None


def test_a_linear_operators_decisions_are_not_failed_replans_and_report_no_iterations():
    op = double_integrator_setup(LinkSettings("timed", latency_s=0.02)).operator
    first = op.step(0, (), decide=True).decision
    for k in range(1, 20):
        op.step(k)
    second = op.step(20, (), decide=True).decision
    for dec in (first, second):
        assert not dec.replan_failed and dec.iterations == 0
    assert first.gamma and first.k == 0 and second.k == 20
    assert op.counters.sent == 1 + second.gamma


ARM = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


@pytest.mark.parametrize("delta_ctrl", [0.0, 1e9])
def test_each_decision_records_what_it_did(delta_ctrl):
    """delta_ctrl = 0: every decision sends, and counts; 1e9: only the first (d = inf)."""
    task = load_task(ARM).with_overrides(
        duration_s=1.0, delta_ctrl=delta_ctrl, policy_encoding="full"
    )
    op = build_setup(task, 0).operator
    decisions = []
    for k in range(0, 16):
        st = op.step(k, (), decide=k % 5 == 0)
        if st.decision is not None:
            decisions.append(st.decision)
            sent_now = [m for m in st.outbox if isinstance(m, PolicyMsg) and m.k0 == k]
            # the ideal link: one whole policy, no segment header, its bytes counted
            assert len(sent_now) == st.decision.gamma
            for m in sent_now:
                assert m.origin is None and m.k0 == k
                assert st.decision.bytes_sent == op.encoded_size(m)
    assert [d.k for d in decisions] == [0, 5, 10, 15]
    sent = [d for d in decisions if d.gamma]
    assert op.counters.sent == len(sent) == (4 if delta_ctrl == 0.0 else 1)
    for d in decisions:
        assert d.iterations >= 1 and not d.replan_failed
        if d.gamma:  # pi~ is the policy sent: nothing left between them
            assert d.d_after == 0.0 and d.J_exec == d.J_new and d.k_valid == d.k
        else:
            assert d.d_after == d.d_trigger > 0.0 and d.k_valid == -1
            assert np.isfinite(d.J_exec) and d.J_exec != d.J_new


def _sent_size(op, encoding: str, k: int, a: int) -> int:
    """Bytes of the policy designed at ``k``, from step ``a`` on, written in ``encoding``."""
    res = op.controller.last_result
    new, xs = res.policy, np.asarray(res.xs)
    F, r = np.asarray(new.F), np.asarray(new.r)
    part = AffinePolicy(a, F[a - k :], r[a - k :], new.u_min, new.u_max)
    if encoding == "full":
        return op.encoded_size(policy_msg(part))
    ref = xs[a - k : a - k + part.horizon]
    return op.encoded_size(op.codec.preview(policy_msg(part, x_ref=ref), make_encoding(encoding)))


@pytest.mark.parametrize("encoding", ["full", "knots16", "knots8z"])
def test_a_whole_policy_takes_effect_after_the_lead_of_its_part_as_it_will_be_sent(encoding):
    """Whole policies on a timed link: the lead is that of the whole designed policy, then
    that of its part from there on, each sized as it goes on the wire (a compact one
    encoded around its nominal states), and the message sent starts at k_valid."""
    task = load_task(ARM).with_overrides(duration_s=1.0, policy_encoding=encoding)
    link = LinkSettings("timed", latency_s=0.02, segment_steps=0)
    op = build_setup(task, 0, link=link).operator
    seen = 0
    for k in range(0, 11):
        st = op.step(k, (), decide=k % 5 == 0)
        dec = st.decision
        if dec is None or not dec.gamma:
            continue
        new = op.controller.last_result.policy
        lead = op.lead_steps(k, _sent_size(op, encoding, k, k))
        assert 0 < lead < new.horizon
        assert dec.k_valid == k + op.lead_steps(k, _sent_size(op, encoding, k, k + lead)), k
        (msg,) = [m for m in st.outbox if isinstance(m, PolicyMsg)]
        assert msg.k0 == dec.k_valid and msg.encoding == encoding
        assert dec.bytes_sent == op.encoded_size(msg) == _sent_size(op, encoding, k, dec.k_valid)
        seen += 1
    assert seen >= 1
