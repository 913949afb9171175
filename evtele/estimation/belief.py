"""The Gaussian belief N(mean, cov) at a time step, as exchanged by the nodes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evtele._linalg import equal_beliefs, symmetrize
from evtele.errors import DimensionError

__all__ = ["Gaussian"]


@dataclass(frozen=True, eq=False)
class Gaussian:
    """An immutable Gaussian belief ``N(mean, cov)`` about the state at step ``k``.

    ``mean`` has shape ``[n]`` and ``cov`` ``[n, n]``; both are read-only copies.
    ``cov`` is stored exactly symmetric.
    """

    mean: np.ndarray
    cov: np.ndarray
    k: int = 0

    def __post_init__(self) -> None:
        # beliefs are made thousands of times per episode: skip conversions not needed
        mean, cov = self.mean, self.cov
        if type(mean) is not np.ndarray or mean.dtype != np.float64:
            mean = np.asarray(mean, dtype=float)
        if type(cov) is not np.ndarray or cov.dtype != np.float64:
            cov = np.asarray(cov, dtype=float)
        if mean.ndim != 1:
            raise DimensionError(f"Gaussian mean must be a vector, got shape {mean.shape}")
        n = mean.shape[0]
        if cov.shape != (n, n):
            raise DimensionError(
                f"Gaussian cov has shape {cov.shape}; it must be ({n}, {n}) to match the mean"
            )
        mean = mean.copy()  # no view of the caller's array is kept
        mean.setflags(write=False)
        # a new array, (cov + cov') * 0.5: no copy of the caller's is kept
        if cov.flags.c_contiguous and n > 0:
            sym = np.empty((n, n))
            symmetrize(cov, sym)  # compiled: a tenth of numpy's cost at these sizes
        else:
            sym = cov + cov.T
            sym *= 0.5
        sym.setflags(write=False)
        setattr_ = object.__setattr__
        setattr_(self, "mean", mean)
        setattr_(self, "cov", sym)
        if type(self.k) is not int:
            setattr_(self, "k", int(self.k))

    @classmethod
    def trusted(cls, mean: np.ndarray, cov: np.ndarray, k: int) -> Gaussian:
        """A belief from fresh arrays the caller gives up: ``mean [n]`` and an exactly
        symmetric ``cov [n, n]``, both float64 and C-contiguous (no checks, no copies).

        For the hot paths that compute such arrays; the result is the belief
        ``Gaussian(mean, cov, k)`` would make (symmetrising an exactly symmetric
        matrix returns its numbers).
        """
        g = object.__new__(cls)
        mean.setflags(write=False)
        cov.setflags(write=False)
        # the instance dict directly: what object.__setattr__ (the frozen dataclass's way
        # around its own __setattr__) stores, at 0.8 instead of 1.15 us a belief
        d = g.__dict__
        d["mean"] = mean
        d["cov"] = cov
        d["k"] = k if type(k) is int else int(k)
        return g

    @property
    def n(self) -> int:
        return int(self.mean.shape[0])

    def sigma_points(self) -> np.ndarray:
        """``[2n, n]``: ``mean +- sqrt(n) L e_i`` with ``L L' = cov``, equal weights ``1/(2n)``.

        The unscented transform without a centre point (kappa = 0): the points'
        mean and covariance are exactly the belief's, so their mean of a function
        is its expectation to second order.
        """
        n = self.n
        try:
            L = np.linalg.cholesky(self.cov)
        except np.linalg.LinAlgError:  # semidefinite: the square root from eigh
            w, V = np.linalg.eigh(self.cov)
            L = V * np.sqrt(np.clip(w, 0.0, None))
        S = np.sqrt(n) * L.T  # rows: the scaled columns of L
        return np.concatenate([self.mean + S, self.mean - S])

    def with_step(self, k: int) -> Gaussian:
        return Gaussian(self.mean, self.cov, k)

    def same_as(self, other: Gaussian) -> bool:
        """Equality of mean, covariance and step (numpy's ``==``: a NaN is unequal)."""
        a, b = self.mean, other.mean
        A, B = self.cov, other.cov
        if not (self.k == other.k and a.shape == b.shape and A.shape == B.shape):
            return False
        if a.dtype == b.dtype == A.dtype == B.dtype == np.float64 and a.ndim == 1 and A.ndim == 2:
            # compiled, stopping at the first difference: asked every step of an episode
            return bool(equal_beliefs(a, b, A, B))
        return bool((a == b).all()) and bool((A == B).all())
