"""The memo of ``policy_cost``: a hit is the number a rollout gives, any change is a miss."""

from __future__ import annotations

import numpy as np

from evtele.control import AffinePolicy, QuadraticCost, policy_cost
from evtele.control import policies as pol
from evtele.robot import load_robot


def _setup():
    robot = load_robot("two_link_arm")
    cost = QuadraticCost(Q=np.zeros(4), R=1e-4 * np.ones(2), Qf=np.ones(4), x_ref=np.ones(4))
    rng = np.random.default_rng(3)
    F = 0.1 * rng.standard_normal((50, 2, 4))
    r = 0.1 * rng.standard_normal((50, 2))
    return robot, cost, F, r


def _fresh(policy, robot, cost, k, x, k_end) -> float:
    pol._COST_MEMO.clear()
    return policy_cost(policy, robot, cost, k, x, k_end)


def test_a_repeated_cost_is_the_rollouts_number_and_any_change_misses() -> None:
    robot, cost, F, r = _setup()
    x = np.array([0.1, 0.2, 0.0, 0.0])
    p = AffinePolicy(0, F, r)
    J = _fresh(p, robot, cost, 0, x, 50)
    assert policy_cost(AffinePolicy(0, F.copy(), r.copy()), robot, cost, 0, x, 50) == J
    # one gain, the offset, of the state, another start or end: new rollouts
    F2 = F.copy()
    F2[30, 1, 2] += 0.5
    r2 = r.copy()
    r2[49, 0] += 1.0
    x2 = x.copy()
    x2[3] = 1e-3
    cases = [
        (AffinePolicy(0, F2, r), 0, x, 50),
        (AffinePolicy(0, F, r2), 0, x, 50),
        (p, 0, x2, 50),
        (p, 1, x, 50),
        (p, 0, x, 40),
    ]
    for policy, k, xx, k_end in cases:
        got = policy_cost(policy, robot, cost, k, xx, k_end)
        assert got == _fresh(policy, robot, cost, k, xx, k_end)
        assert got != J
    other = QuadraticCost(Q=np.zeros(4), R=np.ones(2), Qf=np.ones(4), x_ref=np.ones(4))
    assert policy_cost(p, robot, other, 0, x, 50) == _fresh(p, robot, other, 0, x, 50) != J
