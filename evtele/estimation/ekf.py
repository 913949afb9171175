"""Extended Kalman filter for a :class:`~evtele.robot.RobotModel` (Sec. II-B, IV-A)."""

from __future__ import annotations

import numpy as np

from evtele._linalg import propagate_cov
from evtele.errors import ConfigError
from evtele.estimation.base import Estimator, joseph_update
from evtele.estimation.noise import NoiseSchedule, as_schedule
from evtele.robot import Measurement, RobotModel

__all__ = ["ExtendedKalmanFilter"]


class ExtendedKalmanFilter(Estimator):
    """EKF linearising the robot dynamics (1) and measurement (2) at the estimate.

    Time update: ``x+ = f(x, u)``, ``P+ = Fx P Fx' + Q_k`` with ``Fx`` from
    Pinocchio's analytic ABA derivatives. Measurement update in Joseph form.
    ``measurement`` may be ``None`` for a pure predictor.
    """

    def __init__(
        self,
        robot: RobotModel,
        measurement: Measurement | None,
        Q: NoiseSchedule | np.ndarray,
        R: NoiseSchedule | np.ndarray | None = None,
    ) -> None:
        self.robot = robot
        self.nx = robot.nx
        self.measurement = measurement
        self.Q: NoiseSchedule = as_schedule(Q, robot.nx)
        self.R: NoiseSchedule | None = (
            None if measurement is None or R is None else as_schedule(R, measurement.ny)
        )

    def _predict(
        self, mean: np.ndarray, cov: np.ndarray, u: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        x_next, Fx, _ = self.robot.step_derivatives(mean, u)
        cov_new = np.empty_like(cov)
        propagate_cov(Fx, np.ascontiguousarray(cov), np.ascontiguousarray(self.Q.cov(k)), cov_new)
        return x_next, cov_new

    def _update(
        self, mean: np.ndarray, cov: np.ndarray, y: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.measurement is None or self.R is None:
            raise ConfigError("this EKF was built with measurement=None; it can only predict")
        H = self.measurement.jacobian(mean)
        return joseph_update(mean, cov, y - self.measurement.h(mean), H, self.R.cov(k))
