#!/usr/bin/env python3
"""The robot's EKF (Sec. IV-A) tracking the paper's two-link arm, with its error statistics.

The arm reaches from q = (0, pi) to (pi/2, 0) under a PD law on the estimate (a
smooth stand-in for the operator's iLQG policy). Noise as in Sec. IV: process STD
2e-4 on each state, 50 times larger from 6 s to 12 s (known to the estimator),
and joint-angle measurements with STD 0.01.

    python examples/ekf_tracking.py [--steps 2000] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from evtele.estimation import ExtendedKalmanFilter, Gaussian, PiecewiseNoise
from evtele.estimation.noise import ConstantNoise
from evtele.robot import JointPositionMeasurement, load_robot
from evtele.sim.plant import Plant

PROCESS_STD = 2e-4
BURST_FACTOR, BURST_START_S, BURST_END_S = 50.0, 6.0, 12.0
MEASUREMENT_STD = 0.01
X_START = np.array([0.0, np.pi, 0.0, 0.0])
Q_GOAL = np.array([np.pi / 2, 0.0])
STATE_NAMES = ("q1", "q2", "dq1", "dq2")


@dataclass(frozen=True)
class TrackingStats:
    """Errors of the estimate ``x_hat_{k|k}`` against the true state, k = 0..steps-1."""

    steps: int
    seed: int
    ts_s: float
    rms_error: np.ndarray  # [nx]
    max_abs_error: np.ndarray  # [nx]
    mean_sigma: np.ndarray  # [nx], mean of sqrt(diag P_{k|k})
    within_3sigma: np.ndarray  # [nx], fraction of steps with |error| <= 3 sigma
    nees_mean: float  # mean of e' P^-1 e; nx for a consistent filter
    measurement_rms_error: float  # of the raw joint-angle measurements, for comparison
    ekf_step_s: float  # mean wall time of one predict + update
    final_goal_error: float  # |q_true - q_goal| at the end


def pd_torque(x_hat: np.ndarray) -> np.ndarray:
    return 2.0 * (Q_GOAL - x_hat[:2]) - 1.0 * x_hat[2:]


def run(steps: int = 2000, seed: int = 0) -> TrackingStats:
    robot = load_robot("two_link_arm")
    measurement = JointPositionMeasurement(robot)
    burst = (round(BURST_START_S / robot.ts_s), round(BURST_END_S / robot.ts_s), BURST_FACTOR)
    Q = PiecewiseNoise(PROCESS_STD**2 * np.eye(robot.nx), [burst])
    R = ConstantNoise(MEASUREMENT_STD**2 * np.eye(measurement.ny))
    ekf = ExtendedKalmanFilter(robot, measurement, Q, R)
    plant = Plant(robot.step, measurement.h, X_START, Q, R, np.random.default_rng(seed))

    errors = np.empty((steps, robot.nx))
    sigmas = np.empty((steps, robot.nx))
    nees = np.empty(steps)
    meas_errors = np.empty((steps, measurement.ny))
    ekf_time_s = 0.0
    belief = Gaussian(X_START, 1e-12 * np.eye(robot.nx), 0)  # known start, p_{0|-1}
    for k in range(steps):
        y = plant.measure(k)
        t0 = time.perf_counter()
        belief = ekf.update(belief, y)  # p_{k|k}
        ekf_time_s += time.perf_counter() - t0
        e = plant.x - belief.mean
        errors[k], sigmas[k] = e, np.sqrt(np.diag(belief.cov))
        nees[k] = e @ np.linalg.solve(belief.cov, e)
        meas_errors[k] = y - measurement.h(plant.x)
        u = pd_torque(belief.mean)
        plant.advance(k, u)
        t0 = time.perf_counter()
        belief = ekf.predict(belief, u)  # p_{k+1|k}
        ekf_time_s += time.perf_counter() - t0

    return TrackingStats(
        steps=steps,
        seed=seed,
        ts_s=robot.ts_s,
        rms_error=np.sqrt(np.mean(errors**2, axis=0)),
        max_abs_error=np.max(np.abs(errors), axis=0),
        mean_sigma=np.mean(sigmas, axis=0),
        within_3sigma=np.mean(np.abs(errors) <= 3.0 * sigmas, axis=0),
        nees_mean=float(np.mean(nees)),
        measurement_rms_error=float(np.sqrt(np.mean(meas_errors**2))),
        ekf_step_s=ekf_time_s / steps,
        final_goal_error=float(np.linalg.norm(plant.x[:2] - Q_GOAL)),
    )


def report(stats: TrackingStats) -> str:
    lines = [
        f"EKF tracking two_link_arm: {stats.steps} steps of {stats.ts_s} s, seed {stats.seed}",
        f"noise: process STD {PROCESS_STD:.0e} per state (x{BURST_FACTOR:g} from "
        f"{BURST_START_S:g} s to {BURST_END_S:g} s, known to the EKF), "
        f"joint-angle STD {MEASUREMENT_STD:g}",
        f"{'state':<6}{'rms_error':>12}{'max_abs_error':>15}{'mean_sigma':>12}"
        f"{'within_3sigma':>15}",
    ]
    for i, name in enumerate(STATE_NAMES):
        lines.append(
            f"{name:<6}{stats.rms_error[i]:>12.3e}{stats.max_abs_error[i]:>15.3e}"
            f"{stats.mean_sigma[i]:>12.3e}{stats.within_3sigma[i]:>15.4f}"
        )
    lines += [
        f"joint-angle measurement rms error: {stats.measurement_rms_error:.3e}",
        f"NEES mean: {stats.nees_mean:.2f} (4 for a consistent filter)",
        f"EKF step (predict + update): {stats.ekf_step_s * 1e6:.0f} us",
        f"final distance to the goal configuration: {stats.final_goal_error:.3e} rad",
    ]
    return "\n".join(lines)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=_positive_int, default=2000, help="number of 0.01 s steps")
    ap.add_argument("--seed", type=int, default=0, help="seed of all the noise")
    args = ap.parse_args(argv)
    print(report(run(args.steps, args.seed)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
