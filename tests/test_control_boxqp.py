"""Box QP of control-limited DDP: ProxSuite result vs KKT and an independent projected Newton."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control import BoxQP, kkt_residual
from evtele.errors import DimensionError, SolverError


def projected_newton(H, g, lo, hi, iters=200):
    """Reference box-QP solver written for this test (Bertsekas' projected Newton).

    Each step fixes the controls at a bound whose gradient points outwards,
    takes the Newton step on the others and backtracks along the projection arc.
    """
    x = np.clip(np.zeros_like(g), lo, hi)
    f = lambda z: 0.5 * z @ H @ z + g @ z  # noqa: E731
    for _ in range(iters):
        grad = H @ x + g
        clamped = ((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0))
        free = ~clamped
        if np.max(np.abs(grad[free]), initial=0.0) < 1e-14:
            break
        d = np.zeros_like(x)
        d[free] = -np.linalg.solve(H[np.ix_(free, free)], grad[free])
        step, fx = 1.0, f(x)
        while step > 1e-20:
            xn = np.clip(x + step * d, lo, hi)
            if f(xn) <= fx + 1e-4 * grad @ (xn - x):
                break
            step *= 0.5
        if np.array_equal(xn, x):
            break
        x = xn
    return x


def _random_qp(rng, n):
    A = rng.standard_normal((n, n))
    H = A @ A.T * 10 ** rng.uniform(-3, 3) + 10 ** rng.uniform(-4, 0) * np.eye(n)
    g = rng.standard_normal(n) * 10 ** rng.uniform(-1, 3)
    lo = -rng.uniform(0.0, 2.0, n) * 10 ** rng.uniform(-1, 2)
    hi = rng.uniform(0.0, 2.0, n) * 10 ** rng.uniform(-1, 2)
    lo[rng.random(n) < 0.2] = -np.inf
    hi[rng.random(n) < 0.2] = np.inf
    return H, g, lo, hi


@pytest.mark.parametrize("n", [1, 2, 6, 7])
def test_box_qp_is_optimal_against_kkt_and_projected_newton(n: int) -> None:
    rng = np.random.default_rng(n)
    qp = BoxQP(n)
    assert qp._qp.settings.check_duality_gap  # the pitfall: SOLVED is not enough by default
    n_active = 0
    for _ in range(60):
        H, g, lo, hi = _random_qp(rng, n)
        res = qp.solve(H, g, lo, hi)
        assert np.all(res.x >= lo) and np.all(res.x <= hi)
        scale = np.sqrt(np.diag(H))
        s = max(1.0, np.max(np.abs(g / scale)))
        Hs, gs = H / np.outer(scale, scale) / s, g / scale / s
        assert kkt_residual(Hs, gs, lo * scale, hi * scale, res.x * scale) < 1e-9
        ref = projected_newton(H, g, lo, hi)

        def f(z, H=H, g=g):
            return 0.5 * z @ H @ z + g @ z

        assert f(res.x) <= f(ref) + 1e-10 * (1 + abs(f(ref)))
        np.testing.assert_allclose(res.x, ref, atol=1e-7 * (1 + np.abs(ref).max()))
        n_active += int(res.clamped.sum())
        # clamped controls are exactly on a bound, with the gradient pointing out
        grad = H @ res.x + g
        for i in np.flatnonzero(res.clamped):
            assert (res.x[i] == lo[i] and grad[i] > 0) or (res.x[i] == hi[i] and grad[i] < 0)
    assert n_active > 0


def test_free_gain_is_zero_on_clamped_rows() -> None:
    qp = BoxQP(3)
    H = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 3.0]])
    Qux = np.arange(12.0).reshape(3, 4)
    res = qp.solve(H, np.array([-10.0, 0.1, 0.2]), -np.ones(3), np.ones(3))
    assert res.clamped.tolist() == [True, False, False]
    K = np.empty((3, 4))
    qp.free_gain(H, Qux, res.clamped, K)
    np.testing.assert_array_equal(K[0], 0.0)
    np.testing.assert_allclose(K[1:], -np.linalg.solve(H[1:, 1:], Qux[1:]), rtol=1e-12)


def test_box_qp_refuses_bad_inputs() -> None:
    qp = BoxQP(2)
    with pytest.raises(DimensionError, match="H"):
        qp.solve(np.eye(3), np.zeros(2), -np.ones(2), np.ones(2))
    with pytest.raises(SolverError, match="bounds"):
        qp.solve(np.eye(2), np.zeros(2), np.ones(2), -np.ones(2))
    with pytest.raises(SolverError, match="positive"):
        qp.solve(-np.eye(2), np.zeros(2), -np.ones(2), np.ones(2))
    with pytest.raises(DimensionError, match="n="):
        BoxQP(0)
