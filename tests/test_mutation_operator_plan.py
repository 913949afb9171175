"""When a decided policy can take effect (``OperatorNode._plan``): over a timed link a
constant-gain policy (one row, eq. 8) goes as one message that takes effect once it can
have arrived, and holds from there on.

Written against the survivors of ``make mutation`` in ``evtele/nodes/operator_node.py``
(docs/MUTATION.md). KF + LQR on the double integrator, a few steps, the memory transport.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.sim.linear import build_linear_setup, double_integrator
from evtele.transport.link import LinkSettings
from evtele.wire import PolicyMsg


def _setup(link: LinkSettings | None):
    return build_linear_setup(
        double_integrator(0.01),
        x0=np.array([1.0, 0.0]),
        x_goal=np.zeros(2),
        n_steps=40,
        replan_every=20,
        process_std=1e-3,
        measurement_std=0.01,
        C=np.array([[1.0, 0.0]]),
        Q_lqr=np.diag([10.0, 1.0]),
        R_lqr=np.array([[0.1]]),
        delta_est=1.0,
        delta_ctrl=1e-6,
        seed=0,
        link=link,
    )


@pytest.mark.parametrize("latency_s", [None, 0.02, 0.05])
def test_a_constant_gain_policy_goes_as_one_message_from_when_it_can_arrive(latency_s):
    link = None if latency_s is None else LinkSettings("timed", latency_s=latency_s)
    s = _setup(link)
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
