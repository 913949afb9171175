"""Noise covariances that may vary with the time step.

The paper's scenario raises the process noise 50-fold between 6 s and 12 s;
:class:`PiecewiseNoise` describes such a schedule. A plain array is a constant
covariance.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from evtele.errors import ConfigError, DimensionError

__all__ = ["NoiseSchedule", "ConstantNoise", "PiecewiseNoise", "as_schedule"]


class NoiseSchedule(ABC):
    """A covariance ``[n, n]`` as a function of the step ``k``."""

    n: int

    @abstractmethod
    def cov(self, k: int) -> np.ndarray:
        """The covariance ``[n, n]`` that applies at step ``k``."""

    def std(self, k: int) -> np.ndarray:
        """Per-component standard deviation at step ``k`` (diagonal square root)."""
        return np.sqrt(np.diag(self.cov(k)))


@dataclass(frozen=True, eq=False)
class ConstantNoise(NoiseSchedule):
    matrix: np.ndarray

    def __post_init__(self) -> None:
        m = np.atleast_2d(np.asarray(self.matrix, dtype=float))
        if m.shape[0] != m.shape[1]:
            raise DimensionError(f"noise covariance must be square, got shape {m.shape}")
        if not np.allclose(m, m.T) or np.any(np.linalg.eigvalsh(0.5 * (m + m.T)) < 0):
            raise ConfigError("noise covariance must be symmetric positive semidefinite")
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)
        object.__setattr__(self, "n", m.shape[0])

    def cov(self, k: int) -> np.ndarray:
        return self.matrix


@dataclass(frozen=True, eq=False)
class PiecewiseNoise(NoiseSchedule):
    """``base`` covariance, multiplied by ``scale**2`` (a scale on the STD) on
    steps ``k_start <= k < k_end`` of each window ``(k_start, k_end, scale)``."""

    base: np.ndarray
    windows: Sequence[tuple[int, int, float]] = field(default_factory=tuple)
    _cache: dict[float, np.ndarray] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        b = ConstantNoise(self.base).matrix
        object.__setattr__(self, "base", b)
        object.__setattr__(self, "n", b.shape[0])
        ws = tuple((int(a), int(e), float(s)) for a, e, s in self.windows)
        for a, e, s in ws:
            if e < a or s < 0:
                raise ConfigError(
                    f"noise window ({a}, {e}, {s}) needs k_end >= k_start, scale >= 0"
                )
        object.__setattr__(self, "windows", ws)
        # frozen dataclass: set the (private, mutable) cache the way the fields are set
        object.__setattr__(self, "_cache", {})

    def scale_at(self, k: int) -> float:
        for a, e, s in self.windows:
            if a <= k < e:
                return s
        return 1.0

    def cov(self, k: int) -> np.ndarray:
        s = self.scale_at(k)
        m = self._cache.get(s)
        if m is None:
            m = self.base * (s * s)
            m.setflags(write=False)
            self._cache[s] = m
        return m


@dataclass(frozen=True, eq=False)
class _CallableNoise(NoiseSchedule):
    fn: Callable[[int], np.ndarray]
    n: int

    def cov(self, k: int) -> np.ndarray:
        return np.asarray(self.fn(k), dtype=float)


def as_schedule(
    noise: NoiseSchedule | np.ndarray | Callable[[int], np.ndarray], n: int
) -> NoiseSchedule:
    """Accept a schedule, a constant matrix, or a callable ``k -> [n, n]``."""
    if isinstance(noise, NoiseSchedule):
        sched = noise
    elif callable(noise):
        sched = _CallableNoise(noise, n)
    else:
        sched = ConstantNoise(noise)
    if sched.n != n:
        raise DimensionError(f"noise covariance is {sched.n}x{sched.n}, expected {n}x{n}")
    return sched
