"""The estimator E of eq. (3): a time update and a measurement update.

The two updates are separate on purpose: the operator's state predictor
(eq. 11, block *State Prediction* of Fig. 3) is exactly the estimator's time
update, run without measurements, and the robot keeps a copy of it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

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


def joseph_update(
    mean: np.ndarray, cov: np.ndarray, innov: np.ndarray, H: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Kalman measurement update in Joseph form, which keeps ``cov`` symmetric
    positive definite even when the gain is computed inexactly or ``cov`` is tiny.

    ``S = H P H' + R`` is factorised by Cholesky; no explicit inverse is formed.
    """
    PHt = cov @ H.T
    S = H @ PHt + R
    S = 0.5 * (S + S.T)
    c = np.linalg.cholesky(S)
    # K = P H' S^-1, via two triangular solves on the transposed system
    Kt = np.linalg.solve(c.T, np.linalg.solve(c, PHt.T))
    K = Kt.T
    mean_new = mean + K @ innov
    IKH = np.eye(cov.shape[0]) - K @ H
    cov_new = IKH @ cov @ IKH.T + K @ R @ K.T
    return mean_new, 0.5 * (cov_new + cov_new.T)
