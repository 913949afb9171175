"""Divergences d_est(p1, p2) between Gaussian beliefs (eq. 12, 13, Remark 1).

The argument order is the paper's: ``d(p_hat_{k|k}, prediction)``, i.e. ``p1``
is the robot's estimate and ``p2`` the operator's prediction. For the KL
divergence (13) that is ``KL(p1 || p2)``: the information lost when ``p2`` is
used in place of ``p1``.

All computations go through Cholesky factors and log-determinants (compiled
kernels in :mod:`evtele._linalg`); no
explicit inverse or determinant ratio is ever formed, so the result stays
finite and accurate for covariances with condition numbers around 1e10.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from evtele._linalg import kl_gaussian_kernel, mahalanobis_sq_kernel
from evtele.errors import DimensionError, EvteleError
from evtele.estimation.belief import Gaussian

__all__ = [
    "Divergence",
    "KLDivergence",
    "ReversedKLDivergence",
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


def _status_error(status: int) -> EvteleError:
    which = "S2 (the prediction)" if status == 1 else "S1 (the estimate)"
    return EvteleError(
        f"covariance {which} is not positive definite; the divergence needs PD covariances"
    )


def kl_gaussian(mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray) -> float:
    """Eq. (13): ``KL(N(mu1, S1) || N(mu2, S2))``

    ``= 1/2 [tr(S2^-1 S1) + (mu2-mu1)' S2^-1 (mu2-mu1) - n - log(det S1 / det S2)]``,

    evaluated as ``1/2 [||L2^-1 L1||_F^2 + ||L2^-1 (mu2-mu1)||^2 - n
    - 2 sum(log diag L1 - log diag L2)]`` with the Cholesky factors ``L1``,
    ``L2``. A prediction covariance ``S2`` that is not positive definite is an
    error; an estimate covariance ``S1`` that is only semidefinite gives +inf.
    """
    kl, status = kl_gaussian_kernel(
        np.ascontiguousarray(mu1, dtype=float),
        np.ascontiguousarray(S1, dtype=float),
        np.ascontiguousarray(mu2, dtype=float),
        np.ascontiguousarray(S2, dtype=float),
    )
    if status == 1:
        raise _status_error(1)
    return float(kl)


class KLDivergence(Divergence):
    """The paper's choice (Sec. IV-A): the Kullback-Leibler divergence (13)."""

    name = "kl"

    def _eval(self, mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray) -> float:
        return kl_gaussian(mu1, S1, mu2, S2)


class ReversedKLDivergence(Divergence):
    """The KL divergence (13) with its arguments swapped, ``KL(p2 || p1)``: the
    information lost when the estimate is used in place of the prediction.

    The paper writes ``d(p_hat, prediction)`` but does not say which order its KL
    takes; this is the other one (the sensitivity study in docs/REPRODUCTION.md).
    """

    name = "kl_reversed"

    def _eval(self, mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray) -> float:
        # a Gaussian's mean and cov are native float64 already (kl_gaussian converts raw arrays)
        kl, status = kl_gaussian_kernel(
            np.ascontiguousarray(mu2),
            np.ascontiguousarray(S2),
            np.ascontiguousarray(mu1),
            np.ascontiguousarray(S1),
        )
        if status == 1:  # the kernel's second argument, here the estimate
            raise _status_error(2)
        return float(kl)


class MeanNormDivergence(Divergence):
    """Remark 1: ``||mu1 - mu2||`` (Euclidean norm of the mean difference)."""

    name = "mean_norm"

    def _eval(self, mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray) -> float:
        return float(np.linalg.norm(mu1 - mu2))


class MahalanobisDivergence(Divergence):
    """Mahalanobis distance of the means under the prediction's covariance,
    ``sqrt((mu1-mu2)' S2^-1 (mu1-mu2))``."""

    name = "mahalanobis"

    def _eval(self, mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray) -> float:
        # a Gaussian's arrays are native float64; mu1 - mu2 is a new contiguous array
        m2, status = mahalanobis_sq_kernel(mu1 - mu2, np.ascontiguousarray(S2))
        if status:
            raise _status_error(1)
        return float(np.sqrt(m2))


DIVERGENCES: dict[str, type[Divergence]] = {
    cls.name: cls
    for cls in (KLDivergence, ReversedKLDivergence, MeanNormDivergence, MahalanobisDivergence)
}


def make_divergence(name: str) -> Divergence:
    """Build a divergence by name; an unknown name lists the available ones."""
    try:
        return DIVERGENCES[name]()
    except KeyError:
        raise EvteleError(
            f"divergence {name!r} is unknown; available: {', '.join(sorted(DIVERGENCES))}"
        ) from None
