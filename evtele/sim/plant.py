"""The true system: dynamics plus process noise, measurements plus sensor noise.

All randomness of an episode comes from one seeded ``numpy.random.Generator``,
drawn in a fixed order (the measurement noise of step k, then the process
noise of step k), so an episode is reproduced exactly from its seed.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from evtele.estimation.noise import NoiseSchedule

__all__ = ["Plant"]


class Plant:
    """``x_{k+1} = f(x_k, u_k) + v_k``, ``y_k = h(x_k) + w_k`` with Gaussian ``v``, ``w``."""

    def __init__(
        self,
        dynamics: Callable[[np.ndarray, np.ndarray], np.ndarray],
        measure: Callable[[np.ndarray], np.ndarray],
        x0: np.ndarray,
        process_noise: NoiseSchedule,
        measurement_noise: NoiseSchedule,
        rng: np.random.Generator,
    ) -> None:
        self.dynamics = dynamics
        self.measure_fn = measure
        self.x = np.array(x0, dtype=float)
        self.Q = process_noise
        self.R = measurement_noise
        self.rng = rng
        self._chol: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _factor(self, cov: np.ndarray) -> np.ndarray:
        key = id(cov)
        hit = self._chol.get(key)
        if hit is not None and hit[0] is cov:
            return hit[1]
        d = np.diag(cov)
        if np.count_nonzero(cov - np.diag(d)) == 0:
            L = np.diag(np.sqrt(d))
        else:
            L = np.linalg.cholesky(cov)
        self._chol[key] = (cov, L)
        return L

    def measure(self, k: int) -> np.ndarray:
        """``y_k`` for the current true state."""
        L = self._factor(self.R.cov(k))
        return self.measure_fn(self.x) + L @ self.rng.standard_normal(L.shape[0])

    def advance(self, k: int, u: np.ndarray) -> np.ndarray:
        """Apply ``u_k``; returns ``x_{k+1}``."""
        L = self._factor(self.Q.cov(k))
        self.x = self.dynamics(self.x, u) + L @ self.rng.standard_normal(L.shape[0])
        return self.x
