"""Kalman filter for linear models ``x+ = A x + B u + v``, ``y = C x + w``."""

from __future__ import annotations

import numpy as np

from evtele.errors import DimensionError
from evtele.estimation.base import Estimator, joseph_update
from evtele.estimation.noise import NoiseSchedule, as_schedule

__all__ = ["KalmanFilter"]


class KalmanFilter(Estimator):
    """The exact estimator E for a linear Gaussian model (Sec. II-B).

    ``A [nx, nx]``, ``B [nx, nu]``, ``C [ny, nx]``; ``Q`` is the process-noise
    covariance per step and ``R`` the measurement-noise covariance, each a
    matrix, a :class:`NoiseSchedule` or a callable ``k -> matrix``.
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        C: np.ndarray,
        Q: NoiseSchedule | np.ndarray,
        R: NoiseSchedule | np.ndarray,
    ) -> None:
        self.A = np.atleast_2d(np.asarray(A, dtype=float))
        self.B = np.atleast_2d(np.asarray(B, dtype=float))
        self.C = np.atleast_2d(np.asarray(C, dtype=float))
        nx = self.A.shape[0]
        if self.A.shape != (nx, nx):
            raise DimensionError(f"A must be square, got shape {self.A.shape}")
        if self.B.shape[0] != nx:
            raise DimensionError(f"B has shape {self.B.shape}; it needs {nx} rows like A")
        if self.C.shape[1] != nx:
            raise DimensionError(f"C has shape {self.C.shape}; it needs {nx} columns like A")
        self.nx = nx
        self.Q: NoiseSchedule = as_schedule(Q, nx)
        self.R: NoiseSchedule = as_schedule(R, self.C.shape[0])

    def _predict(
        self, mean: np.ndarray, cov: np.ndarray, u: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        mean_new = self.A @ mean + self.B @ u
        cov_new = self.A @ cov @ self.A.T + self.Q.cov(k)
        return mean_new, 0.5 * (cov_new + cov_new.T)

    def _update(
        self, mean: np.ndarray, cov: np.ndarray, y: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        return joseph_update(mean, cov, y - self.C @ mean, self.C, self.R.cov(k))
