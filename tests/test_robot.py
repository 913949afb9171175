"""The robot model: dynamics (1) and measurements (2) against independent references.

- Jacobians of f and of the end-effector measurement vs. central finite differences,
  for every listed robot and both integrators (a conformance suite).
- The paper's arm vs. the closed-form two-link planar model with Table I parameters.
- Integrators: semi-implicit Euler formula, RK4 convergence order.
- Loading: joint counts, effort limits and their override.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from evtele.errors import DimensionError, RobotLoadError
from evtele.robot import (
    EndEffectorPositionMeasurement,
    JointPositionMeasurement,
    RobotModel,
    load_robot,
)

ROBOTS = ("two_link_arm", "double_pendulum", "ur5", "panda")
INTEGRATORS = ("euler", "rk4")

# Table I; centre of mass at mid-link, inertia about the centre of mass (z axis).
M1, I1, L1 = 3.1, 0.4, 0.31
M2, I2, L2 = 1.8, 0.032, 0.34
LC1, LC2 = L1 / 2, L2 / 2


# ----------------------------------------------------------------- helpers
def central_difference(fun, z: np.ndarray, rel_step: float = 1e-5) -> np.ndarray:
    """``d fun / d z`` by central differences, ``[len(fun(z)), len(z)]``."""
    cols = []
    for i in range(z.size):
        h = rel_step * max(1.0, abs(z[i]))
        e = np.zeros_like(z)
        e[i] = h
        cols.append((fun(z + e) - fun(z - e)) / (2.0 * h))
    return np.stack(cols, axis=1)


def assert_jacobian_close(J: np.ndarray, J_fd: np.ndarray, what: str) -> None:
    """Element-wise agreement to 1e-6 relative to the Jacobian's largest entry."""
    scale = max(1.0, float(np.abs(J_fd).max()))
    err = float(np.abs(J - J_fd).max()) / scale
    assert err <= 1e-6, f"{what}: max deviation from finite differences {err:.2e} (relative)"


def random_state_and_torque(robot: RobotModel, rng: np.random.Generator):
    q = rng.uniform(-1.5, 1.5, robot.nq)
    v = rng.uniform(-1.0, 1.0, robot.nv)
    # a third of the torque limit where there is one, a few N m otherwise
    scale = np.where(np.isfinite(robot.u_max), robot.u_max / 3.0, 3.0)
    u = rng.uniform(-1.0, 1.0, robot.nu) * scale
    return np.concatenate([q, v]), u


def closed_form_mass_matrix(q: np.ndarray) -> np.ndarray:
    c2 = np.cos(q[1])
    m11 = I1 + I2 + M1 * LC1**2 + M2 * (L1**2 + LC2**2 + 2.0 * L1 * LC2 * c2)
    m12 = I2 + M2 * (LC2**2 + L1 * LC2 * c2)
    m22 = I2 + M2 * LC2**2
    return np.array([[m11, m12], [m12, m22]])


def closed_form_coriolis(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``C(q, qdot) qdot`` of the planar two-link arm (no gravity in the plane)."""
    h = M2 * L1 * LC2 * np.sin(q[1])
    return np.array([-h * (2.0 * v[0] * v[1] + v[1] ** 2), h * v[0] ** 2])


def closed_form_acceleration(q, v, tau):
    return np.linalg.solve(closed_form_mass_matrix(q), tau - closed_form_coriolis(q, v))


# ---------------------------------------------------- Jacobian conformance
@pytest.mark.parametrize("integrator", INTEGRATORS)
@pytest.mark.parametrize("name", ROBOTS)
def test_step_jacobians_match_finite_differences(robot_loader, rng, name, integrator):
    robot = robot_loader(name, integrator)
    for _ in range(3):
        x, u = random_state_and_torque(robot, rng)
        x_next, Fx, Fu = robot.step_derivatives(x, u)
        assert Fx.shape == (robot.nx, robot.nx) and Fu.shape == (robot.nx, robot.nu)
        np.testing.assert_allclose(x_next, robot.step(x, u), rtol=1e-12, atol=1e-12)
        Fx_fd = central_difference(lambda z, u=u: robot.step(z, u), x)
        Fu_fd = central_difference(lambda w, x=x: robot.step(x, w), u)
        assert_jacobian_close(Fx, Fx_fd, f"{name}/{integrator} df/dx")
        assert_jacobian_close(Fu, Fu_fd, f"{name}/{integrator} df/du")


@pytest.mark.parametrize("name", ROBOTS)
def test_end_effector_measurement_jacobian_matches_finite_differences(robot_loader, rng, name):
    robot = robot_loader(name)
    meas = EndEffectorPositionMeasurement(robot)
    for _ in range(3):
        x, _u = random_state_and_torque(robot, rng)
        H = meas.jacobian(x)
        assert H.shape == (3, robot.nx) and meas.ny == 3
        np.testing.assert_array_equal(meas.h(x), robot.ee_position(x[: robot.nq]))
        assert_jacobian_close(H, central_difference(meas.h, x), f"{name} dh_ee/dx")


@pytest.mark.parametrize("name", ROBOTS)
def test_joint_position_measurement_is_q(robot_loader, rng, name):
    robot = robot_loader(name)
    meas = JointPositionMeasurement(robot)
    x, _u = random_state_and_torque(robot, rng)
    np.testing.assert_array_equal(meas.h(x), x[: robot.nq])
    expected_H = np.hstack([np.eye(robot.nq), np.zeros((robot.nq, robot.nv))])
    np.testing.assert_array_equal(meas.jacobian(x), expected_H)


# ------------------------------------------------ the paper's arm, Table I
def test_arm_mass_matrix_matches_closed_form(arm, rng):
    for q in [np.zeros(2), np.array([0.0, np.pi]), *rng.uniform(-np.pi, np.pi, (5, 2))]:
        np.testing.assert_allclose(arm.mass_matrix(q), closed_form_mass_matrix(q), rtol=1e-12)


def test_arm_forward_dynamics_matches_closed_form(arm, rng):
    for _ in range(10):
        q, v = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-3.0, 3.0, 2)
        tau = rng.uniform(-5.0, 5.0, 2)
        np.testing.assert_allclose(
            arm.acceleration(q, v, tau), closed_form_acceleration(q, v, tau), rtol=1e-10, atol=1e-12
        )


def test_arm_has_no_gravity_torque(arm, rng):
    # Horizontal plane: gravity is along the joint axes.
    for q in rng.uniform(-np.pi, np.pi, (5, 2)):
        np.testing.assert_allclose(arm.gravity_torque(q), 0.0, atol=1e-12)
        np.testing.assert_allclose(arm.acceleration(q, np.zeros(2), np.zeros(2)), 0.0, atol=1e-12)


def test_arm_end_effector_is_planar_forward_kinematics(arm, rng):
    for q in rng.uniform(-np.pi, np.pi, (5, 2)):
        expected = [
            L1 * np.cos(q[0]) + L2 * np.cos(q[0] + q[1]),
            L1 * np.sin(q[0]) + L2 * np.sin(q[0] + q[1]),
            0.0,
        ]
        np.testing.assert_allclose(arm.ee_position(q), expected, atol=1e-12)


def test_semi_implicit_euler_step(arm, rng):
    dt = arm.ts_s
    for _ in range(5):
        q, v = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-3.0, 3.0, 2)
        tau = rng.uniform(-5.0, 5.0, 2)
        v_next = v + closed_form_acceleration(q, v, tau) * dt
        q_next = q + v_next * dt  # the *new* velocity: semi-implicit
        x_next = arm.step(np.concatenate([q, v]), tau)
        np.testing.assert_allclose(x_next, np.concatenate([q_next, v_next]), rtol=1e-12)


def _error_after(robot: RobotModel, dt: float, x0, u, x_ref, horizon_s: float) -> float:
    stepper = robot.with_options(ts_s=dt)
    x = x0
    for _ in range(round(horizon_s / dt)):
        x = stepper.step(x, u)
    return float(np.linalg.norm(x - x_ref))


@pytest.mark.parametrize(("integrator", "order"), [("rk4", 4), ("euler", 1)])
def test_integrator_convergence_order(arm, integrator, order):
    """Halving dt divides the global error at a fixed time by 2**order."""
    robot = arm.with_options(integrator=integrator)
    # Moderate velocities, so that dt = 0.02 s is already in the asymptotic regime.
    x0, u, horizon_s = np.array([0.3, 1.0, 0.5, -0.5]), np.array([0.5, -0.2]), 1.0
    x_ref = x0
    fine = arm.with_options(integrator="rk4", ts_s=horizon_s / 6400)
    for _ in range(6400):
        x_ref = fine.step(x_ref, u)
    errors = [_error_after(robot, dt, x0, u, x_ref, horizon_s) for dt in (0.02, 0.01, 0.005)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    expected = 2.0**order
    assert all(0.8 * expected < r < 1.2 * expected for r in ratios), (
        f"{integrator}: error ratios {ratios} when halving dt, expected about {expected}"
    )


# ----------------------------------------------------------------- loading
def test_panda_is_reduced_to_seven_arm_joints(robot_loader):
    panda = robot_loader("panda")
    assert (panda.nq, panda.nv, panda.nx, panda.nu) == (7, 7, 14, 7)
    joint_names = list(panda.model.names)[1:]
    assert joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    assert np.all(np.isfinite(panda.ee_position(panda.neutral_state()[:7])))


@pytest.mark.parametrize(("name", "n"), [("two_link_arm", 2), ("double_pendulum", 2), ("ur5", 6)])
def test_robot_sizes(robot_loader, name, n):
    robot = robot_loader(name)
    assert (robot.nq, robot.nv, robot.nx, robot.nu) == (n, n, 2 * n, n)
    x0 = robot.neutral_state()
    assert x0.shape == (2 * n,) and np.all(x0[n:] == 0)
    assert robot.step(x0, np.zeros(n)).shape == (2 * n,)


@pytest.mark.parametrize("name", ["two_link_arm", "double_pendulum"])
def test_zero_urdf_effort_means_no_torque_limit(robot_loader, name):
    robot = robot_loader(name)
    assert np.all(np.isinf(robot.u_max)) and not robot.has_torque_limits
    np.testing.assert_array_equal(robot.u_min, -robot.u_max)


def test_ur5_torque_limits_come_from_the_urdf(robot_loader):
    ur5 = robot_loader("ur5")
    np.testing.assert_array_equal(ur5.u_max, [150, 150, 150, 28, 28, 28])
    assert ur5.has_torque_limits
    np.testing.assert_array_equal(ur5.clip_torque(np.full(6, 1e3)), ur5.u_max)
    np.testing.assert_array_equal(ur5.clip_torque(np.full(6, -1e3)), ur5.u_min)


def test_u_max_override():
    arm = load_robot("two_link_arm", u_max=[5.0, 3.0])
    np.testing.assert_array_equal(arm.u_max, [5.0, 3.0])
    np.testing.assert_array_equal(arm.u_min, [-5.0, -3.0])
    np.testing.assert_array_equal(arm.clip_torque(np.array([9.0, -9.0])), [5.0, -3.0])
    with pytest.raises(ValueError):
        arm.u_max[0] = 1.0  # read-only: the limits are part of the model


@pytest.mark.parametrize("bad", [[5.0], [5.0, 3.0, 1.0]])
def test_u_max_of_wrong_length_raises_dimension_error(arm, bad):
    with pytest.raises(DimensionError, match="u_max"):
        load_robot("two_link_arm", u_max=bad)
    with pytest.raises(DimensionError, match="u_max"):
        arm.with_options(u_max=np.array(bad))


def test_non_positive_u_max_is_rejected():
    with pytest.raises(RobotLoadError, match="u_max"):
        load_robot("two_link_arm", u_max=[5.0, 0.0])


def test_other_options_keep_the_model(arm):
    other = arm.with_options(ts_s=0.002, integrator="rk4")
    assert other.model is arm.model and (other.ts_s, other.integrator) == (0.002, "rk4")
    assert (arm.ts_s, arm.integrator) == (0.01, "euler")


def test_pinocchio_data_is_per_thread(arm):
    seen = {}

    def grab(key):
        seen[key] = arm.data

    t = threading.Thread(target=grab, args=("other",))
    t.start()
    t.join()
    grab("main")
    assert seen["main"] is not seen["other"]
    assert arm.data is seen["main"]
