"""The estimator E of eq. (3): a time update and a measurement update.

The two updates are separate on purpose: the operator's state predictor
(eq. 11, block *State Prediction* of Fig. 3) is exactly the estimator's time
update, run without measurements, and the robot keeps a copy of it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from evtele._linalg import joseph_update_kernel
from evtele.errors import EvteleError
from evtele.estimation.belief import Gaussian

__all__ = ["Estimator", "joseph_update"]


class Estimator(ABC):
    """Recursive Gaussian estimator. Subclasses fill the two hooks."""

    nx: int

    def predict(self, belief: Gaussian, u: np.ndarray) -> Gaussian:
        """Time update ``p_{k|k} -> p_{k+1|k}`` with input ``u_k``."""
        mean, cov = self._predict(belief.mean, belief.cov, np.asarray(u, dtype=float), belief.k)
        return Gaussian(mean, cov, belief.k + 1)

    def update(self, belief: Gaussian, y: np.ndarray) -> Gaussian:
        """Measurement update ``p_{k|k-1} -> p_{k|k}`` with ``y_k`` (same step)."""
        mean, cov = self._update(belief.mean, belief.cov, np.asarray(y, dtype=float), belief.k)
        return Gaussian(mean, cov, belief.k)

    def step(self, belief: Gaussian, u: np.ndarray, y_next: np.ndarray) -> Gaussian:
        """Predict with ``u_k``, then update with ``y_{k+1}``."""
        return self.update(self.predict(belief, u), y_next)

    @abstractmethod
    def _predict(
        self, mean: np.ndarray, cov: np.ndarray, u: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return the predicted ``(mean [nx], cov [nx, nx])`` for step ``k + 1``."""

    @abstractmethod
    def _update(
        self, mean: np.ndarray, cov: np.ndarray, y: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return the updated ``(mean, cov)`` after measuring ``y`` at step ``k``."""


_NOT_PD = (
    "innovation covariance H P H' + R is not positive definite; check the "
    "measurement-noise covariance R (it must be positive definite)"
)


def joseph_update(
    mean: np.ndarray, cov: np.ndarray, innov: np.ndarray, H: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Kalman measurement update in Joseph form, which keeps ``cov`` symmetric
    positive definite even when the gain is computed inexactly or ``cov`` is tiny.

    ``S = H P H' + R`` is factorised by Cholesky; no explicit inverse is formed.
    (Compiled kernel: :func:`evtele._linalg.joseph_update_kernel`.)
    """
    n = cov.shape[0]
    mean_new = np.empty(n)
    cov_new = np.empty((n, n))
    ok = joseph_update_kernel(
        np.ascontiguousarray(mean, dtype=float),
        np.ascontiguousarray(cov, dtype=float),
        np.ascontiguousarray(innov, dtype=float),
        np.ascontiguousarray(H, dtype=float),
        np.ascontiguousarray(R, dtype=float),
        mean_new,
        cov_new,
    )
    if not ok:
        raise EvteleError(_NOT_PD)
    return mean_new, cov_new
