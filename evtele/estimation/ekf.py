"""Extended Kalman filter for a :class:`~evtele.robot.RobotModel` (Sec. II-B, IV-A)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin

from evtele._linalg import ekf_time_update, joint_measurement_update, propagate_cov
from evtele.errors import ConfigError, EvteleError
from evtele.estimation.base import _NOT_PD, Estimator, joseph_update
from evtele.estimation.belief import Gaussian
from evtele.estimation.noise import NoiseSchedule, as_schedule
from evtele.robot import JointPositionMeasurement, Measurement, RobotModel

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
        # the fused time update: Pinocchio's ABA is the whole model (no friction term)
        self._fast = (
            isinstance(robot, RobotModel)
            and robot.integrator == "euler"
            and robot.nq == robot.nv
            and robot.friction is None
        )
        self._nq = int(robot.nq)
        self._Fx = np.empty((robot.nx, robot.nx))
        self._Fu = np.empty((robot.nx, robot.nu))
        self._T = np.empty((robot.nx, robot.nx))  # scratch: Fx P
        self._native: Any = None  # the C++ time update; False: none; None: not looked up

    def predict(self, belief: Gaussian, u: np.ndarray) -> Gaussian:
        """Time update ``p_{k|k} -> p_{k+1|k}``; for a Pinocchio robot with Euler steps,
        one ABA-derivatives call and one compiled kernel (the same numbers as
        :meth:`_predict`, which the other robots go through)."""
        mean, cov = belief.mean, belief.cov
        if self._fast and type(u) is np.ndarray and u.dtype == np.float64 and u.ndim == 1:
            robot = self.robot
            nq, n = self._nq, self.nx
            data = robot.data
            native = self._native
            if native is None:
                native = self._native = self._native_predict()
            if native is not False:
                Q = self.Q.cov(belief.k)
                if Q.dtype == np.float64 and Q.flags.c_contiguous and u.flags.c_contiguous:
                    x_next = np.empty(n)
                    cov_new = np.empty((n, n))
                    try:
                        native(
                            robot.model,
                            data,
                            robot.ts_s,
                            mean,
                            cov,
                            u,
                            Q,
                            x_next,
                            self._Fx,
                            self._Fu,
                            cov_new,
                            self._T,
                            self._dgemm,
                        )
                    except (ValueError, TypeError, BufferError):
                        self._native = False  # e.g. a foreign Data: the numba kernel
                    else:
                        return Gaussian.trusted(x_next, cov_new, belief.k + 1)
            q, v = mean[:nq], mean[nq:]
            da_dq, da_dv, minv = pin.computeABADerivatives(robot.model, data, q, v, u)
            x_next = np.empty(n)
            cov_new = np.empty((n, n))
            Q = self.Q.cov(belief.k)
            if not (Q.dtype == np.float64 and Q.flags.c_contiguous):
                Q = np.ascontiguousarray(Q, dtype=float)
            ekf_time_update(
                robot.ts_s,
                q,
                v,
                data.ddq,
                da_dq,
                da_dv,
                minv,
                cov,
                Q,
                x_next,
                self._Fx,
                self._Fu,
                cov_new,
            )
            # cov_new is exactly symmetric (propagate_cov): the belief takes it as it is
            return Gaussian.trusted(x_next, cov_new, belief.k + 1)
        return super().predict(belief, u)

    def _native_predict(self) -> Any:
        """The C++ time update of :mod:`evtele.native` (the same numbers as
        :func:`~evtele._linalg.ekf_time_update`), or False."""
        from evtele import native

        fn = native.ekf_predict()
        if fn is None or self.robot.nq != self.robot.nv:
            return False
        self._dgemm = native.dgemm_capsule()
        return fn

    def _predict(
        self, mean: np.ndarray, cov: np.ndarray, u: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        x_next, Fx, _ = self.robot.step_derivatives(mean, u)
        cov_new = np.empty_like(cov)
        propagate_cov(Fx, np.ascontiguousarray(cov), np.ascontiguousarray(self.Q.cov(k)), cov_new)
        return x_next, cov_new

    def update(self, belief: Gaussian, y: np.ndarray) -> Gaussian:
        """Measurement update; with the paper's joint-position sensor, one compiled call
        (:func:`~evtele._linalg.joint_measurement_update`: the innovation, the Joseph
        update and the belief's symmetrisation, the numbers of :meth:`_update` and
        ``Gaussian``), else :meth:`Estimator.update`."""
        m, Rs = self.measurement, self.R
        if (
            type(m) is JointPositionMeasurement
            and Rs is not None
            and type(y) is np.ndarray
            and y.dtype == np.float64
            and y.shape == (m.ny,)
        ):
            R = Rs.cov(belief.k)
            mean, cov = belief.mean, belief.cov
            n = mean.shape[0]
            if (
                R.dtype == np.float64
                and R.shape == (m.ny, m.ny)
                and R.flags.c_contiguous
                and cov.flags.c_contiguous
                and mean.dtype == np.float64
                and cov.dtype == np.float64
                and n >= m.ny
            ):
                mean_new, cov_new, sym = np.empty(n), np.empty((n, n)), np.empty((n, n))
                if not joint_measurement_update(mean, cov, y, m._H, R, mean_new, cov_new, sym):
                    raise EvteleError(_NOT_PD)
                # what Gaussian(mean_new, cov_new, k) stores: a copy of the mean, the
                # symmetrised covariance (both fresh here)
                return Gaussian.trusted(mean_new, sym, belief.k)
        return super().update(belief, y)

    def _update(
        self, mean: np.ndarray, cov: np.ndarray, y: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.measurement is None or self.R is None:
            raise ConfigError("this EKF was built with measurement=None; it can only predict")
        H = self.measurement.jacobian(mean)
        return joseph_update(mean, cov, y - self.measurement.h(mean), H, self.R.cov(k))
