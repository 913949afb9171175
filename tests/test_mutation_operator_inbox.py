"""What the operator does with its inbox (``OperatorNode.receive``, eq. 11): the newest
valid estimate of a batch is adopted, whatever comes before or after it; every other
message is counted under its reason; plausibility limits apply to estimates.

The operator is built for a 1 s episode of the arm over the ideal link; messages are fed
to its ``step`` by hand. Written against the survivors of ``make mutation`` in
``evtele/nodes/operator_node.py`` (docs/MUTATION.md).
"""

from __future__ import annotations

import math

import numpy as np

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.security.plausibility import Plausibility
from evtele.sim.episode import build_setup
from evtele.sim.task import load_task
from evtele.wire import EstimateMsg, MsgType, PolicyMsg, ReceiptMsg

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def _operator():
    task = load_task(TASK).with_overrides(duration_s=1.0)
    return build_setup(task, 0).operator


def _est(k: int, x: float = 0.1, n: int = 4) -> EstimateMsg:
    return EstimateMsg(k, np.full(n, x), 0.01 * np.eye(n))


def _adopted(st) -> list[tuple[int, int]]:
    return [(m.step, m.at) for m in st.outbox if isinstance(m, ReceiptMsg)]


def test_the_newest_estimate_of_a_batch_is_adopted_whatever_is_refused_around_it():
    op = _operator()
    junk = [
        PolicyMsg(0, np.zeros((1, 2, 4)), np.zeros((1, 2))),  # not for the operator
        _est(1, n=3),  # wrong dimension
        _est(9),  # from the future
    ]
    st = op.step(5, [*junk, _est(3, 0.2), _est(2), *junk, _est(1)])
    assert _adopted(st) == [(3, 5)]
    assert op.counters.rejected == {
        "unexpected_type": 2,
        "wrong_dimension": 2,
        "future_step": 2,
        "stale": 2,  # 2 and 1 are older than 3 in the same batch
    }
    assert op.counters.received == 1
    # the predictor went on from the adopted estimate (x = 0.2), not from an older one
    assert np.all(np.abs(op.p_check.mean - 0.2) < 0.1)
    # an estimate of the step already adopted is stale too; a newer one is adopted
    st = op.step(6, [_est(3, 0.3)])
    assert _adopted(st) == [] and op.counters.rejected["stale"] == 3
    st = op.step(7, [_est(4, 0.3), _est(6, 0.4)])
    assert _adopted(st) == [(6, 7)] and op.counters.received == 2
    assert op.counters.rejected["stale"] == 3  # 4 came first: superseded, not stale


def test_plausibility_limits_refuse_an_estimate_outside_them():
    op = _operator()
    inf = math.inf
    op.limits = Plausibility(
        max_gain=inf, max_offset=inf, x_lo=(-1.0,) * 4, x_hi=(1.0,) * 4, max_std=(inf,) * 4
    )
    st = op.step(2, [_est(1, 5.0)])
    assert _adopted(st) == [] and op.counters.rejected == {"implausible": 1}
    st = op.step(3, [_est(2, 0.5)])
    assert _adopted(st) == [(2, 3)]


def test_receipts_of_policies_are_taken_before_the_estimates_that_follow_them():
    op = _operator()
    op.step(0, (), decide=True)
    receipt = ReceiptMsg(MsgType.POLICY, 0, 0, ref=0)
    st = op.step(1, [receipt, _est(1)])
    assert _adopted(st) == [(1, 1)]
    assert op.counters.receipts == 1 and op.counters.n_rejected == 0
