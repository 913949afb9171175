"""Estimator E (eq. 3): Gaussian beliefs, the KF against independent references, the
Joseph form under stress, time-varying noise, and the EKF's consistency on the arm.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from evtele.errors import ConfigError, DimensionError, EvteleError
from evtele.estimation import (
    ConstantNoise,
    ExtendedKalmanFilter,
    Gaussian,
    KalmanFilter,
    PiecewiseNoise,
    joseph_update,
)
from evtele.robot import JointPositionMeasurement

# The paper's noise (Sec. IV): process STD 2e-4 on each state, joint-angle STD 0.01.
PROCESS_STD = 2e-4
MEASUREMENT_STD = 0.01
Q_PAPER = PROCESS_STD**2 * np.eye(4)
R_PAPER = MEASUREMENT_STD**2 * np.eye(2)
# The paper's reaching task: from (0, pi) to (pi/2, 0).
X_START = np.array([0.0, np.pi, 0.0, 0.0])
Q_GOAL = np.array([np.pi / 2, 0.0])


def pd_torque(x_hat: np.ndarray) -> np.ndarray:
    """A smooth stand-in for the operator's policy: PD toward the goal, on the estimate."""
    return 2.0 * (Q_GOAL - x_hat[:2]) - 1.0 * x_hat[2:]


def random_linear_model(rng: np.random.Generator, nx: int = 4, nu: int = 1, ny: int = 2):
    A = rng.standard_normal((nx, nx))
    A *= 1.1 / np.max(np.abs(np.linalg.eigvals(A)))  # one mode slightly unstable
    B = rng.standard_normal((nx, nu))
    C = rng.standard_normal((ny, nx))
    G = rng.standard_normal((nx, nx))
    H = rng.standard_normal((ny, ny))
    Q = 0.1 * G @ G.T + 0.01 * np.eye(nx)
    R = 0.1 * H @ H.T + 0.05 * np.eye(ny)
    return A, B, C, Q, R


def assert_spd(cov: np.ndarray, where: str) -> None:
    assert np.array_equal(cov, cov.T), f"covariance not exactly symmetric {where}"
    lam_min = np.linalg.eigvalsh(cov).min()
    assert lam_min > 0.0, f"covariance not positive definite {where}: min eigenvalue {lam_min:.3e}"


# ----------------------------------------------------------------- Gaussian
def test_gaussian_arrays_are_read_only_copies():
    mean, cov = np.array([1.0, 2.0]), np.array([[2.0, 0.5], [0.5, 1.0]])
    g = Gaussian(mean, cov, k=3)
    with pytest.raises(ValueError):
        g.mean[0] = 0.0
    with pytest.raises(ValueError):
        g.cov[0, 0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.mean = np.zeros(2)  # type: ignore[misc]
    mean[0] = 99.0  # the belief owns its data
    cov[0, 0] = 99.0
    assert g.mean[0] == 1.0 and g.cov[0, 0] == 2.0
    assert (g.n, g.k) == (2, 3)


def test_gaussian_cov_is_stored_exactly_symmetric():
    g = Gaussian(np.zeros(2), np.array([[1.0, 0.3], [0.3 + 1e-12, 1.0]]))
    assert np.array_equal(g.cov, g.cov.T)


@pytest.mark.parametrize(
    ("mean", "cov"),
    [
        (np.zeros(3), np.eye(2)),
        (np.zeros(2), np.zeros((2, 3))),
        (np.zeros((2, 1)), np.eye(2)),
        (np.zeros(2), np.zeros(2)),
    ],
    ids=["cov-too-small", "cov-not-square", "mean-not-vector", "cov-is-vector"],
)
def test_gaussian_with_mismatched_shapes_raises_dimension_error(mean, cov):
    with pytest.raises(DimensionError) as info:
        Gaussian(mean, cov)
    assert isinstance(info.value, EvteleError) and "\n" not in str(info.value)


def test_step_bookkeeping(rng):
    A, B, C, Q, R = random_linear_model(rng)
    kf = KalmanFilter(A, B, C, Q, R)
    b = Gaussian(np.zeros(4), np.eye(4), k=7)
    u, y = np.array([0.3]), np.array([0.1, -0.2])
    assert kf.predict(b, u).k == 8  # time update k -> k+1
    assert kf.update(b, y).k == 7  # measurement update stays at k
    assert kf.step(b, u, y).same_as(kf.update(kf.predict(b, u), y))


# ------------------------------------------------- KF vs independent references
def test_kf_step_equals_textbook_kalman_filter(rng):
    A, B, C, Q, R = random_linear_model(rng)
    kf = KalmanFilter(A, B, C, Q, R)
    L = rng.standard_normal((4, 4))
    x, P = rng.standard_normal(4), L @ L.T + 0.1 * np.eye(4)
    u, y = rng.standard_normal(1), rng.standard_normal(2)

    x_pred = A @ x + B @ u
    P_pred = A @ P @ A.T + Q
    K = P_pred @ C.T @ np.linalg.inv(C @ P_pred @ C.T + R)
    x_post = x_pred + K @ (y - C @ x_pred)
    P_post = (np.eye(4) - K @ C) @ P_pred

    prior = kf.predict(Gaussian(x, P, 0), u)
    np.testing.assert_allclose(prior.mean, x_pred, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(prior.cov, P_pred, rtol=1e-12, atol=1e-14)
    post = kf.update(prior, y)
    np.testing.assert_allclose(post.mean, x_post, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(post.cov, P_post, rtol=1e-10, atol=1e-12)


def test_kf_trajectory_equals_textbook_kalman_filter(rng):
    A, B, C, Q, R = random_linear_model(rng)
    kf = KalmanFilter(A, B, C, Q, R)
    belief = Gaussian(np.zeros(4), np.eye(4), 0)
    x, P = np.zeros(4), np.eye(4)
    for _ in range(50):
        u, y = rng.standard_normal(1), rng.standard_normal(2)
        belief = kf.step(belief, u, y)
        x, P = A @ x + B @ u, A @ P @ A.T + Q
        K = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        x, P = x + K @ (y - C @ x), (np.eye(4) - K @ C) @ P
    np.testing.assert_allclose(belief.mean, x, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(belief.cov, P, rtol=1e-8, atol=1e-10)


def test_kf_steady_state_covariance_solves_the_filtering_dare(rng):
    A, B, C, Q, R = random_linear_model(rng)
    P_dare = solve_discrete_are(A.T, C.T, Q, R)  # a-priori covariance P_{k+1|k}
    kf = KalmanFilter(A, B, C, Q, R)
    belief = Gaussian(np.zeros(4), 10.0 * np.eye(4), 0)
    for _ in range(400):
        prior = kf.predict(belief, np.zeros(1))
        belief = kf.update(prior, np.zeros(2))
    np.testing.assert_allclose(prior.cov, P_dare, rtol=1e-9, atol=1e-12)
    P_post = P_dare - P_dare @ C.T @ np.linalg.solve(C @ P_dare @ C.T + R, C @ P_dare)
    np.testing.assert_allclose(belief.cov, P_post, rtol=1e-9, atol=1e-12)


def test_kf_rejects_mismatched_matrices(rng):
    A, B, C, Q, R = random_linear_model(rng)
    with pytest.raises(DimensionError):
        KalmanFilter(A[:, :3], B, C, Q, R)
    with pytest.raises(DimensionError):
        KalmanFilter(A, B[:3], C, Q, R)
    with pytest.raises(DimensionError):
        KalmanFilter(A, B, C[:, :3], Q, R)
    with pytest.raises(DimensionError):
        KalmanFilter(A, B, C, Q[:3, :3], R)


# --------------------------------------------- Joseph form keeps P SPD
def test_joseph_update_equals_standard_form_when_exact(rng):
    L = rng.standard_normal((4, 4))
    P, H, R = L @ L.T + np.eye(4), rng.standard_normal((2, 4)), 0.1 * np.eye(2)
    mean, innov = rng.standard_normal(4), rng.standard_normal(2)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    m_new, P_new = joseph_update(mean, P, innov, H, R)
    np.testing.assert_allclose(m_new, mean + K @ innov, rtol=1e-12)
    np.testing.assert_allclose(P_new, (np.eye(4) - K @ H) @ P, rtol=1e-10, atol=1e-12)


def test_ekf_covariance_stays_spd_over_a_long_run_from_a_tiny_start(arm):
    rng = np.random.default_rng(7)
    ekf = ExtendedKalmanFilter(arm, JointPositionMeasurement(arm), Q_PAPER, R_PAPER)
    x = X_START.copy()
    belief = Gaussian(X_START, 1e-12 * np.eye(4), 0)
    assert_spd(belief.cov, "at k=0")
    for k in range(2500):
        u = pd_torque(belief.mean)
        x = arm.step(x, u) + PROCESS_STD * rng.standard_normal(4)
        prior = ekf.predict(belief, u)
        assert_spd(prior.cov, f"after predict to k={k + 1}")
        belief = ekf.update(prior, x[:2] + MEASUREMENT_STD * rng.standard_normal(2))
        assert_spd(belief.cov, f"after update at k={k + 1}")


def test_kf_covariance_stays_spd_with_precise_sensors_and_tiny_noise():
    # A double integrator whose position is measured far more precisely than it is
    # known a priori, and almost no process noise: the regime where the textbook
    # (I - K C) P update loses symmetry.
    dt = 0.01
    A = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    B = np.vstack([np.zeros((2, 2)), dt * np.eye(2)])
    C = np.hstack([np.eye(2), np.zeros((2, 2))])
    kf = KalmanFilter(A, B, C, 1e-14 * np.eye(4), 1e-10 * np.eye(2))
    rng = np.random.default_rng(3)
    for P0 in (1e-12, 1e4):
        belief = Gaussian(np.zeros(4), P0 * np.eye(4), 0)
        for k in range(3000):
            prior = kf.predict(belief, np.zeros(2))
            assert_spd(prior.cov, f"after predict to k={k + 1} (P0={P0:g} I)")
            belief = kf.update(prior, 1e-5 * rng.standard_normal(2))
            assert_spd(belief.cov, f"after update at k={k + 1} (P0={P0:g} I)")


# -------------------------------------------------------- time-varying noise
def paper_noise_schedule(ts_s: float = 0.01) -> PiecewiseNoise:
    """Process noise 50 times larger (in STD) between 6 s and 12 s, Sec. IV-C."""
    return PiecewiseNoise(Q_PAPER, [(round(6.0 / ts_s), round(12.0 / ts_s), 50.0)])


def test_piecewise_noise_is_50x_std_between_6_and_12_seconds():
    ts_s = 0.01
    noise = paper_noise_schedule(ts_s)
    for t_s in (0.0, 5.99, 12.0, 19.99):
        k = round(t_s / ts_s)
        np.testing.assert_array_equal(noise.cov(k), Q_PAPER, err_msg=f"t={t_s} s")
        np.testing.assert_allclose(noise.std(k), PROCESS_STD, rtol=1e-14)
    for t_s in (6.0, 9.0, 11.99):
        k = round(t_s / ts_s)
        np.testing.assert_allclose(noise.cov(k), 2500.0 * Q_PAPER, rtol=1e-14, err_msg=f"t={t_s}")
        np.testing.assert_allclose(noise.std(k), 50.0 * PROCESS_STD, rtol=1e-14)
    with pytest.raises(ValueError):
        noise.cov(700)[0, 0] = 0.0  # shared between callers: read-only


def test_filters_apply_the_noise_of_the_step_they_predict_from(arm):
    noise = paper_noise_schedule(arm.ts_s)
    ekf = ExtendedKalmanFilter(arm, JointPositionMeasurement(arm), noise, R_PAPER)
    kf = KalmanFilter(np.eye(4), np.zeros((4, 2)), np.eye(2, 4), noise, R_PAPER)
    for k, factor in [(0, 1.0), (599, 1.0), (600, 2500.0), (1199, 2500.0), (1200, 1.0)]:
        zero_cov = Gaussian(X_START, np.zeros((4, 4)), k)
        # P_{k+1|k} = F 0 F' + Q_k: the process noise v_k of the transition k -> k+1
        for f in (ekf, kf):
            np.testing.assert_allclose(
                f.predict(zero_cov, np.zeros(2)).cov, factor * Q_PAPER, rtol=1e-14, atol=0
            )


def test_noise_covariances_are_validated():
    with pytest.raises(ConfigError):
        ConstantNoise(np.diag([1.0, -1.0]))
    with pytest.raises(DimensionError):
        ConstantNoise(np.zeros((2, 3)))
    with pytest.raises(ConfigError):
        PiecewiseNoise(np.eye(2), [(10, 5, 2.0)])


def test_pure_predictor_refuses_measurements(arm):
    predictor = ExtendedKalmanFilter(arm, None, Q_PAPER)
    belief = Gaussian(X_START, Q_PAPER, 0)
    assert predictor.predict(belief, np.zeros(2)).k == 1
    with pytest.raises(ConfigError, match="predict"):
        predictor.update(belief, np.zeros(2))


# ------------------------------------------------------ EKF consistency, Sec. IV-A
@pytest.mark.slow
def test_ekf_keeps_the_true_state_within_three_sigma(arm):
    """20 seeds x 2000 steps of the paper's arm and noise; each state component is
    inside its +-3 sigma band (sqrt of the diagonal of P_{k|k}) for >= 99% of the steps.

    A consistent filter gives 99.73% per component. (All four components at once
    would be about 0.9973**4 = 98.9% even for an exact filter, so the bound is
    per component.)
    """
    n_seeds, n_steps = 20, 2000
    ekf = ExtendedKalmanFilter(arm, JointPositionMeasurement(arm), Q_PAPER, R_PAPER)
    inside = np.zeros((n_seeds, n_steps, 4), dtype=bool)
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        x = X_START.copy()
        belief = Gaussian(X_START, 1e-12 * np.eye(4), 0)  # known start, Sec. IV-A
        for k in range(n_steps):
            u = pd_torque(belief.mean)
            x = arm.step(x, u) + PROCESS_STD * rng.standard_normal(4)
            y = x[:2] + MEASUREMENT_STD * rng.standard_normal(2)
            belief = ekf.step(belief, u, y)
            inside[seed, k] = np.abs(x - belief.mean) <= 3.0 * np.sqrt(np.diag(belief.cov))
    per_component = inside.mean(axis=(0, 1))
    report = (
        f"fraction within 3 sigma per component (q1, q2, dq1, dq2): "
        f"{np.array2string(per_component, precision=4)}; all components jointly "
        f"{inside.all(axis=2).mean():.4f}; worst single seed "
        f"{np.array2string(inside.mean(axis=1).min(axis=0), precision=4)}"
    )
    assert np.all(per_component >= 0.99), report
    # the goal was actually approached, so the filter was tested on a moving arm
    assert np.linalg.norm(x[:2] - Q_GOAL) < 0.1, report


@pytest.mark.parametrize("name", ["two_link_arm", "ur5"])
def test_ekf_joint_sensor_update_is_the_generic_update_bit_for_bit(name, rng):
    """The compiled update of the paper's joint-position sensor gives the belief the
    generic path (measurement model, Joseph kernel, ``Gaussian``) gives, bit for bit,
    and refuses an innovation covariance that is not positive definite as it does."""
    from evtele.estimation.base import Estimator
    from evtele.robot import load_robot

    robot = load_robot(name)
    nq, nx = robot.nq, robot.nx
    R = PiecewiseNoise(MEASUREMENT_STD**2 * np.eye(nq), [(3, 6, 50.0)])
    ekf = ExtendedKalmanFilter(robot, JointPositionMeasurement(robot), 1e-8 * np.eye(nx), R)
    for k in range(8):
        a = rng.standard_normal((nx, nx))
        belief = Gaussian(rng.standard_normal(nx), 1e-3 * (a @ a.T) + 1e-6 * np.eye(nx), k)
        y = belief.mean[:nq] + 0.01 * rng.standard_normal(nq)
        fast, generic = ekf.update(belief, y), Estimator.update(ekf, belief, y)
        assert fast.k == generic.k == k
        assert fast.mean.tobytes() == generic.mean.tobytes()
        assert fast.cov.tobytes() == generic.cov.tobytes()
        assert not fast.mean.flags.writeable and not fast.cov.flags.writeable
    neg = ConstantNoise(np.eye(nq))
    object.__setattr__(neg, "matrix", -np.eye(nq))  # past validation: H P H' + R not PD
    ekf.R = neg
    for update in (ekf.update, lambda b, y: Estimator.update(ekf, b, y)):
        with pytest.raises(EvteleError, match="not positive definite"):
            update(Gaussian(np.zeros(nx), 1e-6 * np.eye(nx), 0), np.zeros(nq))


def test_same_as_and_the_episodes_input_check_answer_as_numpy_equality():
    """The compiled comparisons answer as ``==`` does: a NaN is unequal (even to
    itself), -0.0 equals 0.0, any step, shape or entry differing makes them differ."""
    from evtele.sim.episode import _same_input

    mean, cov = np.arange(4.0), np.eye(4)
    g = Gaussian(mean, cov, 3)
    assert g.same_as(Gaussian(mean.copy(), cov.copy(), 3))
    assert not g.same_as(Gaussian(mean, cov, 4))
    assert not g.same_as(Gaussian(mean[:2], cov[:2, :2], 3))
    for i in range(4):
        m = mean.copy()
        m[i] = np.nextafter(m[i], 9.0)
        assert not g.same_as(Gaussian(m, cov, 3))
        c = cov.copy()
        c[i, 3 - i] = c[3 - i, i] = 1e-300
        assert not g.same_as(Gaussian(mean, c, 3))
    nan = Gaussian(np.array([0.0, np.nan]), np.eye(2), 0)
    assert not nan.same_as(nan)
    neg_zero = Gaussian(np.array([-0.0, 1.0]), np.eye(2))
    assert neg_zero.same_as(Gaussian(np.array([0.0, 1.0]), np.eye(2)))
    pairs = [
        (np.array([0.1, 0.2]), np.array([0.1, 0.2])),
        (np.array([np.nan, 0.2]), np.array([np.nan, 0.2])),
        (np.array([-0.0, 0.2]), np.array([0.0, 0.2])),
        (np.array([0.1, 0.2]), np.array([0.1, 0.3])),
        (np.array([0.1, 0.2]), np.array([0.1, 0.2, 0.3])),
        (np.array([1, 2]), np.array([1.0, 2.0])),
    ]
    for a, b in pairs:
        assert _same_input(a, b) == np.array_equal(a, b)
