"""Shortcuts of the hot paths (issue 15): each gives the numbers of the plain path, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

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


def test_rollout_kernels_entry_point_only_for_the_exact_types() -> None:
    from evtele.control import _kernels as kern
    from evtele.control.dynamics import _entry

    T = 4
    xs, us = np.zeros((T + 1, 4)), np.zeros((T, 2))
    F, r = 0.1 * np.ones((T, 2, 4)), 0.1 * np.ones((T, 2))
    lohi = np.array([[-1.0, -1.0], [1.0, 1.0]])
    ddq = np.array([0.5, -0.25])
    args = (xs, us, F, r, lohi, 0.01, True, ddq)
    kern.euler_post(0, *args)  # compiled (or loaded) for these types
    fast = _entry(kern.euler_post, 0, *args)
    assert fast is not kern.euler_post
    xs2, us2 = xs.copy(), us.copy()
    fast(1, *args)
    kern.euler_post(1, xs2, us2, F, r, lohi, 0.01, True, ddq)
    np.testing.assert_array_equal(xs, xs2)
    np.testing.assert_array_equal(us, us2)
    # another layout or dtype: numba's own dispatch, which converts or compiles
    strided = np.zeros((T + 1, 8))[:, ::2]
    assert _entry(kern.euler_post, 0, strided, *args[1:]) is kern.euler_post
    assert _entry(kern.euler_post, 0, xs.astype(np.float32), *args[1:]) is kern.euler_post


@pytest.mark.parametrize("friction", [False, True])
def test_the_ekfs_fused_time_update_is_the_generic_one_bit_for_bit(friction) -> None:
    from evtele.estimation.base import Estimator
    from evtele.estimation.belief import Gaussian
    from evtele.estimation.ekf import ExtendedKalmanFilter
    from evtele.estimation.noise import PiecewiseNoise
    from evtele.robot import JointFriction

    robot = load_robot("two_link_arm")
    if friction:
        robot = robot.with_options(friction=JointFriction(np.full(2, 0.01), np.full(2, 0.005)))
    ekf = ExtendedKalmanFilter(robot, None, PiecewiseNoise(1e-6 * np.eye(4), [(3, 5, 50.0)]))
    assert ekf._fast is not friction
    rng = np.random.default_rng(5)
    for k in range(8):
        A = rng.standard_normal((4, 4))
        b = Gaussian(rng.standard_normal(4), 1e-3 * (A @ A.T) + 1e-6 * np.eye(4), k)
        u = 0.1 * rng.standard_normal(2)
        fast, plain = ekf.predict(b, u), Estimator.predict(ekf, b, u)
        assert fast.k == plain.k == k + 1
        assert fast.same_as(plain)
        assert not fast.mean.flags.writeable and not fast.cov.flags.writeable


def _smooth_policy_msg(M: int = 300, origin: int | None = None):
    from evtele.wire import PolicyMsg

    t = np.linspace(0.0, 1.0, M)[:, None]
    F = np.stack([np.sin(3 * t + j) * (1 + i) for i in range(2) for j in range(4)], axis=2)
    F = F.reshape(M, 2, 4) * 100.0
    r = np.hstack([np.cos(2 * t), 0.5 * t]) * 10.0
    x_ref = np.hstack([t, 1 - t, 0.1 * t, -0.1 * t])
    return PolicyMsg(7, F, r, origin=origin, x_ref=x_ref)


@pytest.mark.parametrize("origin", [None, 3])
def test_sized_preview_is_the_previews_size_and_numbers(origin) -> None:
    from evtele.policy_codec import AUTO_LADDER, FullEncoding, make_encoding
    from evtele.wire import Codec

    codec = Codec()
    msg = _smooth_policy_msg(origin=origin)
    for enc in [*(make_encoding(n) for n in AUTO_LADDER), FullEncoding()]:
        size, decode = codec.sized_preview(msg, enc)
        eager = codec.preview(msg, enc)
        lazy = decode()
        assert size == codec.encoded_size(eager), enc.name
        np.testing.assert_array_equal(lazy.F, eager.F)
        np.testing.assert_array_equal(lazy.r, eager.r)
        assert lazy.body == eager.body and lazy.encoding == eager.encoding


def test_auto_selects_the_same_with_lazy_and_eager_previews() -> None:
    from evtele.policy_codec import PolicySelector
    from evtele.wire import Codec

    class Eager:  # a codec without sized_preview: every candidate decoded up front
        def __init__(self) -> None:
            self.inner = Codec()

        def preview(self, msg, enc):
            return self.inner.preview(msg, enc)

        def encoded_size(self, msg) -> int:
            return self.inner.encoded_size(msg)

    msg = _smooth_policy_msg()
    # a cost that tells the candidates apart: the distance of their gains to the full ones
    for tol in (0.1, 0.3, 1.0, 3.0, 10.0, 100.0):  # from full to the smallest
        picks = []
        for codec in (Codec(), Eager()):
            seen: list[str] = []

            def cost(m, seen=seen) -> float:
                seen.append(m.encoding)
                return 1.0 + float(np.abs(m.F - msg.F).max())

            sel = PolicySelector("auto", tol).select(msg, codec, cost, 1.0)
            picks.append((sel.encoding, sel.J, sel.candidates, seen, sel.msg.body))
        assert picks[0] == picks[1], tol


def test_the_rollout_caches_free_a_robot_with_its_last_reference() -> None:
    """The per-robot rollout workspace and J_pi's memo must not keep a robot alive: a sweep
    worker builds a new robot (meshes included) for every episode, and a robot kept by a
    cache leaked about 57 MB per UR5 episode until the worker ran out of memory."""
    import gc
    import weakref

    from evtele.control.dynamics import trajectory_dynamics

    robot, cost, F, r = _setup()
    x = np.array([0.1, 0.2, 0.0, 0.0])
    assert np.isfinite(policy_cost(AffinePolicy(0, F, r), robot, cost, 0, x, 50))
    td = trajectory_dynamics(robot)
    assert trajectory_dynamics(robot) is td  # cached while the robot lives
    gone = weakref.ref(robot)
    del robot, td
    gc.collect()
    assert gone() is None, "a cache still holds the robot"
