"""Costs of eq. (9): the paper's numbers, vectorised == per step, derivatives, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control import QuadraticCost, StageDerivatives, paper_arm_cost
from evtele.errors import ConfigError, DimensionError

XG = np.array([np.pi / 2, 0.0, 0.0, 0.0])


def test_paper_cost_has_no_half_and_no_dt() -> None:
    c = paper_arm_cost(XG)
    u = np.array([3.0, -4.0])
    assert c.stage(0, np.zeros(4), u) == pytest.approx(1e-4 * 25.0, rel=1e-15)
    x = XG + np.array([1.0, 2.0, 3.0, 4.0])
    assert c.terminal(0, x) == pytest.approx(1e4 * (1 + 4) + 1e3 * (9 + 16), rel=1e-15)
    x0 = np.array([0.0, np.pi, 0.0, 0.0])
    assert c.terminal(2000, x0) == pytest.approx(1e4 * ((np.pi / 2) ** 2 + np.pi**2))


@pytest.mark.parametrize("dense", [False, True])
def test_vectorised_evaluation_equals_per_step(dense: bool) -> None:
    rng = np.random.default_rng(0)
    if dense:
        A = rng.standard_normal((4, 4))
        Q, Qf, R = A @ A.T, np.eye(4) * 3, np.array([[2.0, 0.5], [0.5, 1.0]])
    else:
        Q, Qf, R = [1.0, 2.0, 3.0, 4.0], [5.0, 6, 7, 8], [0.1, 0.2]
    c = QuadraticCost(Q=Q, R=R, Qf=Qf, x_ref=XG, u_ref=[0.3, -0.1])
    T = 17
    xs, us = rng.standard_normal((T + 1, 4)), rng.standard_normal((T, 2))
    per = np.array([c.stage(t, xs[t], us[t]) for t in range(T)])
    np.testing.assert_allclose(c.stage_batch(0, xs[:T], us), per, rtol=1e-13)
    assert c.total(0, xs, us) == pytest.approx(per.sum() + c.terminal(T, xs[T]), rel=1e-13)
    d = StageDerivatives.zeros(T + 5, 4, 2).head(T)
    c.derivatives_batch(0, xs, us, d)
    for t in range(T):
        for got, want in zip(
            (d.lx[t], d.lu[t], d.lxx[t], d.luu[t], d.lux[t]),
            c.stage_derivatives(t, xs[t], us[t]),
            strict=True,
        ):
            np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
    vx, vxx = c.terminal_derivatives(T, xs[T])
    np.testing.assert_allclose(d.vx, vx, rtol=1e-13)
    np.testing.assert_allclose(d.vxx, vxx)


def test_derivatives_match_finite_differences() -> None:
    rng = np.random.default_rng(1)
    A = rng.standard_normal((4, 4))
    c = QuadraticCost(Q=A @ A.T, R=[0.5, 2.0], Qf=[1.0, 2, 3, 4], x_ref=XG)
    x, u = rng.standard_normal(4), rng.standard_normal(2)
    lx, lu, lxx, luu, _ = c.stage_derivatives(0, x, u)
    e = 1e-6
    fd_x = np.array(
        [(c.stage(0, x + e * v, u) - c.stage(0, x - e * v, u)) / (2 * e) for v in np.eye(4)]
    )
    fd_u = np.array(
        [(c.stage(0, x, u + e * v) - c.stage(0, x, u - e * v)) / (2 * e) for v in np.eye(2)]
    )
    np.testing.assert_allclose(lx, fd_x, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(lu, fd_u, rtol=1e-6, atol=1e-8)
    fd_xx = np.array(
        [
            (c.stage_derivatives(0, x + e * v, u)[0] - c.stage_derivatives(0, x - e * v, u)[0])
            / (2 * e)
            for v in np.eye(4)
        ]
    )
    np.testing.assert_allclose(lxx, fd_xx, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(luu, np.diag([1.0, 4.0]))
    vx, _ = c.terminal_derivatives(0, x)
    fd_t = np.array(
        [(c.terminal(0, x + e * v) - c.terminal(0, x - e * v)) / (2 * e) for v in np.eye(4)]
    )
    np.testing.assert_allclose(vx, fd_t, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize(
    ("kwargs", "error", "name"),
    [
        ({"Q": [1, -1, 1, 1]}, ConfigError, "Q"),
        ({"R": [1.0, -1e-3]}, ConfigError, "R"),
        ({"Qf": -1.0}, ConfigError, "Qf"),
        ({"Qf": np.array([[1.0, 2.0], [2.0, 1.0]])}, DimensionError, "Qf"),
        (
            {"Q": np.array([[1.0, 0, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])},
            ConfigError,
            "Q",
        ),
        ({"Q": np.diag([1.0, 1.0, 1.0, -1.0]) + 0.0}, ConfigError, "Q"),
        ({"R": [1.0, 2.0, 3.0], "u_ref": [0.0, 0.0]}, DimensionError, "R"),
        ({"x_ref": np.zeros((2, 2))}, DimensionError, "x_ref"),
        ({"Q": [np.nan, 1, 1, 1]}, ConfigError, "Q"),
    ],
)
def test_bad_weights_name_the_input(kwargs, error, name) -> None:
    args = {"Q": 0.0, "R": [1.0, 1.0], "Qf": 1.0, "x_ref": XG}
    args.update(kwargs)
    with pytest.raises(error, match=name) as info:
        QuadraticCost(**args)
    assert "\n" not in str(info.value)


def test_paper_cost_refuses_bad_inputs() -> None:
    with pytest.raises(ConfigError, match="u_weight"):
        paper_arm_cost(XG, u_weight=-1.0)
    with pytest.raises(DimensionError, match="x_goal"):
        paper_arm_cost(np.zeros(3))
