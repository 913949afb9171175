"""Joint friction (a torque term the plant, and optionally the models, have) and the
control trigger's J_pi as an expectation over the predicted belief (issue 15)."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.control.dynamics import TrajectoryDynamics
from evtele.errors import ConfigError, RobotLoadError
from evtele.estimation.belief import Gaussian
from evtele.robot import SHIPPED_ROBOTS_DIR, JointFriction, load_robot
from evtele.sim.episode import build_setup, run_episode
from evtele.sim.task import load_task

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
FRICTION = JointFriction(np.array([0.01, 0.02]), np.array([0.005, 0.003]), 0.01)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_friction_jacobians_match_finite_differences(integrator) -> None:
    robot = load_robot("two_link_arm", integrator=integrator).with_options(friction=FRICTION)
    rng = np.random.default_rng(7)
    eps = 1e-7
    for _ in range(4):
        # velocities around the Coulomb term's smoothing scale, where its slope is steep
        x = rng.standard_normal(4) * np.array([1.0, 1.0, 0.02, 0.02])
        u = 0.05 * rng.standard_normal(2)
        x_next, Fx, Fu = robot.step_derivatives(x, u)
        np.testing.assert_allclose(x_next, robot.step(x, u), rtol=0, atol=1e-15)
        E4, E2 = np.eye(4), np.eye(2)
        Fx_fd = np.column_stack(
            [(robot.step(x + eps * e, u) - robot.step(x - eps * e, u)) / (2 * eps) for e in E4]
        )
        Fu_fd = np.column_stack(
            [(robot.step(x, u + eps * e) - robot.step(x, u - eps * e)) / (2 * eps) for e in E2]
        )
        np.testing.assert_allclose(Fx, Fx_fd, rtol=0, atol=1e-7)
        np.testing.assert_allclose(Fu, Fu_fd, rtol=0, atol=1e-7)


def test_friction_is_viscous_plus_smoothed_coulomb_and_opposes_motion() -> None:
    v = np.array([0.5, -0.5])
    tau = FRICTION.torque(v)
    np.testing.assert_allclose(tau, -FRICTION.viscous * v - FRICTION.coulomb * np.tanh(v / 0.01))
    assert np.all(tau * v < 0)
    assert np.all(FRICTION.torque(np.zeros(2)) == 0.0)
    robot = load_robot("two_link_arm")
    rf = robot.with_options(friction=FRICTION)
    x, u = np.array([0.1, 0.2, 0.3, -0.4]), np.array([0.01, 0.02])
    a_f = rf.acceleration(x[:2], x[2:], u)
    np.testing.assert_array_equal(a_f, robot.acceleration(x[:2], x[2:], u + FRICTION.torque(x[2:])))
    assert rf.with_options(friction=None).friction is None
    assert rf.with_options(ts_s=0.02).friction is FRICTION


def test_the_controllers_rollout_with_friction_is_the_models_step() -> None:
    robot = load_robot("two_link_arm").with_options(friction=FRICTION)
    td = TrajectoryDynamics(robot)
    assert not td.fast  # Pinocchio's ABA alone would drop the friction
    T = 30
    rng = np.random.default_rng(1)
    F, r = 0.01 * rng.standard_normal((T, 2, 4)), 0.01 * rng.standard_normal((T, 2))
    xs, us = np.zeros((T + 1, 4)), np.zeros((T, 2))
    x0 = np.array([0.0, 3.0, 0.1, -0.1])
    assert td.rollout(x0, F, r, xs, us)
    x = x0
    for t in range(T):
        u = F[t] @ x + r[t]
        x = robot.step(x, u)
        np.testing.assert_allclose(xs[t + 1], x, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    ("over", "msg"),
    [
        ({"friction.viscous": -0.1}, "friction.viscous: must be >= 0"),
        ({"friction.coulomb": [0.1, 0.2, 0.3]}, "friction.coulomb"),
        ({"friction.smoothing_velocity": 0.0}, "friction.smoothing_velocity: must be > 0"),
        ({"friction.in_model": 1}, "friction.in_model: must be true or false"),
        ({"control.j_pi": "mean"}, "control.j_pi: 'mean' is unknown"),
    ],
)
def test_bad_friction_and_j_pi_keys_name_the_key(over, msg) -> None:
    with pytest.raises(ConfigError, match=msg):
        load_task(TASK, overrides=over)


def test_bad_friction_values_are_refused_by_the_model() -> None:
    with pytest.raises(RobotLoadError, match="smoothing_velocity"):
        JointFriction(np.zeros(2), np.zeros(2), -1.0)
    with pytest.raises(RobotLoadError, match=">= 0"):
        JointFriction(np.zeros(2), -np.ones(2))


@pytest.mark.parametrize("in_model", [False, True])
def test_friction_goes_to_the_plant_and_only_if_asked_to_the_models(in_model) -> None:
    over = {"friction.viscous": 0.01, "friction.coulomb": 0.005, "friction.in_model": in_model}
    task = load_task(TASK, overrides={**over, "scenario.duration_s": 0.2})
    setup = build_setup(task, seed=0)
    try:
        plant_robot = setup.plant.dynamics.__self__
        assert plant_robot.friction is not None
        np.testing.assert_array_equal(plant_robot.friction.viscous, [0.01, 0.01])
        models = [
            setup.robot.estimator.robot,
            setup.operator.predictor.robot,
            setup.operator.controller.robot,
        ]
        assert all((m.friction is not None) == in_model for m in models)
    finally:
        setup.transport.close()
    res = run_episode(task, seed=0)
    assert res.summary["friction_in_model"] is in_model
    plain = run_episode(load_task(TASK, overrides={"scenario.duration_s": 0.2}), seed=0)
    assert "friction_viscous" not in plain.summary
    # the same noise, another plant: the true states part
    assert not np.array_equal(res.arrays["x_true"][-1], plain.arrays["x_true"][-1])


def test_sigma_points_carry_the_beliefs_mean_and_covariance() -> None:
    rng = np.random.default_rng(2)
    A = rng.standard_normal((4, 4))
    g = Gaussian(rng.standard_normal(4), A @ A.T + 0.1 * np.eye(4))
    pts = g.sigma_points()
    assert pts.shape == (8, 4)
    np.testing.assert_allclose(pts.mean(axis=0), g.mean, atol=1e-12)
    d = pts - g.mean
    np.testing.assert_allclose(d.T @ d / 8, g.cov, atol=1e-12)


def test_the_trigger_compares_expected_costs_with_j_pi_sigma_points() -> None:
    over = {"scenario.duration_s": 3.0, "triggers.delta_est": 2.0}
    nominal = run_episode(load_task(TASK, overrides=over), seed=0)
    expected = run_episode(load_task(TASK, overrides={**over, "control.j_pi": "sigma_points"}), 0)
    assert expected.summary["j_pi"] == "sigma_points" and "j_pi" not in nominal.summary
    # the first decision sends in both (d = inf); the later ones compare other numbers
    d_nom, d_exp = nominal.arrays["d_ctrl_trigger"], expected.arrays["d_ctrl_trigger"]
    assert len(d_nom) == 3 and np.isinf(d_nom[0]) and np.isinf(d_exp[0])
    assert np.all(np.isfinite(d_exp[1:])) and np.all(d_exp[1:] != d_nom[1:])
    np.testing.assert_array_equal(expected.arrays["J_new"][1:] != nominal.arrays["J_new"][1:], True)


@pytest.mark.parametrize(
    "viscous, coulomb",
    [
        ([-0.1, 0.0], [0.0, 0.0]),
        ([0.0, 0.0], [0.0, -0.1]),
        ([np.nan, 0.0], [0.0, 0.0]),
        ([0.0, 0.0], [np.inf, 0.0]),
    ],
)
def test_friction_refuses_negative_or_non_finite_coefficients(viscous, coulomb) -> None:
    with pytest.raises(RobotLoadError, match="finite and >= 0"):
        JointFriction(np.array(viscous), np.array(coulomb))
    JointFriction(np.abs(np.nan_to_num(viscous, posinf=1.0)), np.zeros(2))  # a good one is taken
