"""Divergences d_est(p1, p2) between Gaussian beliefs (eq. 12, 13, Remark 1).

The argument order is the paper's: ``d(p_hat_{k|k}, prediction)``, i.e. ``p1``
is the robot's estimate and ``p2`` the operator's prediction. For the KL
divergence (13) that is ``KL(p1 || p2)``: the information lost when ``p2`` is
used in place of ``p1``.

All computations go through Cholesky factors and log-determinants; no
explicit inverse or determinant ratio is ever formed, so the result stays
finite and accurate for covariances with condition numbers around 1e10.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np
from scipy.linalg import solve_triangular

from evtele.errors import DimensionError, EvteleError
from evtele.estimation.belief import Gaussian

__all__ = [
    "Divergence",
    "KLDivergence",
    "MeanNormDivergence",
    "MahalanobisDivergence",
    "kl_gaussian",
    "DIVERGENCES",
    "make_divergence",
]


class Divergence(ABC):
    """A measure ``d(p1, p2) >= 0`` with ``d(p, p) = 0``. Subclasses fill :meth:`_eval`."""

    name: str = ""

    def __call__(self, p1: Gaussian, p2: Gaussian) -> float:
        if p1.n != p2.n:
            raise DimensionError(
                f"{type(self).__name__}: beliefs have dimensions {p1.n} and {p2.n}; they must match"
            )
        return float(self._eval(p1.mean, p1.cov, p2.mean, p2.cov))

    @abstractmethod
    def _eval(self, mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray) -> float:
        """The divergence of ``N(mu1, S1)`` from ``N(mu2, S2)``."""


def _cholesky(S: np.ndarray, which: str) -> np.ndarray:
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError as err:
        raise EvteleError(
            f"covariance {which} is not positive definite; the KL divergence needs PD covariances"
        ) from err


def kl_gaussian(mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray) -> float:
    """Eq. (13): ``KL(N(mu1, S1) || N(mu2, S2))``

    ``= 1/2 [tr(S2^-1 S1) + (mu2-mu1)' S2^-1 (mu2-mu1) - n - log(det S1 / det S2)]``.
    """
    n = mu1.shape[0]
    L2 = _cholesky(S2, "S2 (the prediction)")
    try:
        L1 = np.linalg.cholesky(S1)
        # tr(S2^-1 S1) = ||L2^-1 L1||_F^2, exact to rounding when S1 == S2
        M = solve_triangular(L2, L1, lower=True, check_finite=False)
        trace = float(np.sum(M * M))
        logdet1 = 2.0 * float(np.sum(np.log(np.diag(L1))))
    except np.linalg.LinAlgError:
        # S1 only semidefinite: fall back to a trace through S1 itself
        A = solve_triangular(L2, S1, lower=True, check_finite=False)
        trace = float(np.trace(solve_triangular(L2, A.T, lower=True, check_finite=False)))
        sign, logdet1 = np.linalg.slogdet(S1)
        if sign <= 0:
            return math.inf
    logdet2 = 2.0 * float(np.sum(np.log(np.diag(L2))))
    z = solve_triangular(L2, mu2 - mu1, lower=True, check_finite=False)
    maha = float(z @ z)
    kl = 0.5 * (trace + maha - n - (logdet1 - logdet2))
    return max(kl, 0.0)


class KLDivergence(Divergence):
    """The paper's choice (Sec. IV-A): the Kullback-Leibler divergence (13)."""

    name = "kl"

    def _eval(self, mu1, S1, mu2, S2):
        return kl_gaussian(mu1, S1, mu2, S2)


class MeanNormDivergence(Divergence):
    """Remark 1: ``||mu1 - mu2||`` (Euclidean norm of the mean difference)."""

    name = "mean_norm"

    def _eval(self, mu1, S1, mu2, S2):
        return float(np.linalg.norm(mu1 - mu2))


class MahalanobisDivergence(Divergence):
    """Mahalanobis distance of the means under the prediction's covariance,
    ``sqrt((mu1-mu2)' S2^-1 (mu1-mu2))``."""

    name = "mahalanobis"

    def _eval(self, mu1, S1, mu2, S2):
        L2 = _cholesky(S2, "S2 (the prediction)")
        z = solve_triangular(L2, mu1 - mu2, lower=True, check_finite=False)
        return float(np.sqrt(z @ z))


DIVERGENCES: dict[str, type[Divergence]] = {
    cls.name: cls for cls in (KLDivergence, MeanNormDivergence, MahalanobisDivergence)
}


def make_divergence(name: str) -> Divergence:
    """Build a divergence by name; an unknown name lists the available ones."""
    try:
        return DIVERGENCES[name]()
    except KeyError:
        raise EvteleError(
            f"divergence {name!r} is unknown; available: {', '.join(sorted(DIVERGENCES))}"
        ) from None
