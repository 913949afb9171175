"""Divergences d_est (eq. 12, 13, Remark 1) against independent references.

- KL (13) vs a Monte-Carlo estimate, vs the explicit-inverse formula, and, for
  covariances with condition number 1e10, vs an extended-precision evaluation and
  vs cases whose value is known in closed form.
- Argument order: d(p1, p2) = KL(p1 || p2), the paper's d(p_hat_{k|k}, prediction).
- Mean-norm and Mahalanobis vs direct formulas; the registry; a user subclass.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from evtele.divergence import (
    DIVERGENCES,
    Divergence,
    KLDivergence,
    MahalanobisDivergence,
    MeanNormDivergence,
    kl_gaussian,
    make_divergence,
)
from evtele.errors import DimensionError, EvteleError
from evtele.estimation import Gaussian

LD = np.longdouble


def random_gaussian(rng: np.random.Generator, n: int, scale: float = 1.0) -> Gaussian:
    A = rng.standard_normal((n, n))
    return Gaussian(scale * rng.standard_normal(n), scale * (A @ A.T / n + 0.2 * np.eye(n)))


def ill_conditioned_cov(rng: np.random.Generator, n: int, cond: float = 1e10, scale=1.0):
    """Random orientation, eigenvalues log-spaced from ``scale`` to ``scale / cond``."""
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    S = (U * (scale * np.logspace(0.0, -np.log10(cond), n))) @ U.T
    return 0.5 * (S + S.T)


def kl_explicit(p1: Gaussian, p2: Gaussian) -> float:
    """Eq. (13) written out with an explicit inverse and log-determinants."""
    n = p1.n
    S2_inv = np.linalg.inv(p2.cov)
    d = p2.mean - p1.mean
    _, logdet1 = np.linalg.slogdet(p1.cov)
    _, logdet2 = np.linalg.slogdet(p2.cov)
    return 0.5 * (np.trace(S2_inv @ p1.cov) + d @ S2_inv @ d - n - (logdet1 - logdet2))


def kl_extended_precision(mu1, S1, mu2, S2) -> float:
    """Eq. (13) in long double (64-bit mantissa on x86), from the very float64 inputs."""

    def chol(S):
        S = np.asarray(S, dtype=LD)
        n = S.shape[0]
        L = np.zeros((n, n), dtype=LD)
        for j in range(n):
            L[j, j] = np.sqrt(S[j, j] - np.sum(L[j, :j] ** 2))
            for i in range(j + 1, n):
                L[i, j] = (S[i, j] - np.sum(L[i, :j] * L[j, :j])) / L[j, j]
        return L

    def forward(L, B):
        X = np.zeros_like(B)
        for i in range(L.shape[0]):
            X[i] = (B[i] - L[i, :i] @ X[:i]) / L[i, i]
        return X

    L1, L2 = chol(S1), chol(S2)
    M = forward(L2, L1)  # L2^-1 L1: tr(S2^-1 S1) = ||M||_F^2
    z = forward(L2, np.asarray(mu2, dtype=LD) - np.asarray(mu1, dtype=LD))
    logdet_ratio = 2 * (np.sum(np.log(np.diag(L1))) - np.sum(np.log(np.diag(L2))))
    return float(LD(0.5) * (np.sum(M * M) + np.sum(z * z) - len(mu1) - logdet_ratio))


# ----------------------------------------------------------------------- KL
@pytest.mark.parametrize("n", [4, 12])
def test_kl_matches_monte_carlo(rng, n):
    p1, p2 = random_gaussian(rng, n), random_gaussian(rng, n)
    samples = rng.multivariate_normal(p1.mean, p1.cov, size=200_000)
    log_ratio = multivariate_normal(p1.mean, p1.cov).logpdf(samples) - multivariate_normal(
        p2.mean, p2.cov
    ).logpdf(samples)
    mc, se = log_ratio.mean(), log_ratio.std(ddof=1) / math.sqrt(len(log_ratio))
    kl = KLDivergence()(p1, p2)
    assert kl > 10 * se, "test case too easy: KL indistinguishable from 0"
    assert abs(kl - mc) < 4 * se, f"KL {kl:.5f} vs Monte Carlo {mc:.5f} +- {se:.5f} (n={n})"


@pytest.mark.parametrize("n", [2, 4, 12])
def test_kl_matches_explicit_formula(rng, n):
    for _ in range(5):
        p1, p2 = random_gaussian(rng, n), random_gaussian(rng, n)
        assert KLDivergence()(p1, p2) == pytest.approx(kl_explicit(p1, p2), rel=1e-10)
        assert kl_gaussian(p1.mean, p1.cov, p2.mean, p2.cov) == KLDivergence()(p1, p2)


@pytest.mark.parametrize("n", [1, 4, 12])
def test_kl_is_zero_for_identical_beliefs(rng, n):
    for p in (random_gaussian(rng, n), Gaussian(np.ones(n), ill_conditioned_cov(rng, n))):
        assert KLDivergence()(p, p) == 0.0
        assert KLDivergence()(p, Gaussian(p.mean.copy(), p.cov.copy(), k=5)) == 0.0


def test_kl_argument_order_is_p1_given_p2():
    """d(p1, p2) = KL(p1 || p2) = E_p1[log p1/p2]; the paper's p1 is the estimate."""
    n = 3
    narrow, wide = Gaussian(np.zeros(n), np.eye(n)), Gaussian(np.zeros(n), 4.0 * np.eye(n))
    # KL(N(0, I) || N(0, c I)) = n/2 (1/c - 1 + ln c)
    kl_narrow_wide = n / 2 * (1 / 4 - 1 + math.log(4))  # 0.954
    kl_wide_narrow = n / 2 * (4 - 1 - math.log(4))  # 2.421
    kl = KLDivergence()
    assert kl(narrow, wide) == pytest.approx(kl_narrow_wide, rel=1e-13)
    assert kl(wide, narrow) == pytest.approx(kl_wide_narrow, rel=1e-13)


def test_kl_asymmetry_follows_the_formula(rng):
    p1, p2 = random_gaussian(rng, 4), random_gaussian(rng, 4)
    forward, backward = KLDivergence()(p1, p2), KLDivergence()(p2, p1)
    assert forward == pytest.approx(kl_explicit(p1, p2), rel=1e-10)
    assert backward == pytest.approx(kl_explicit(p2, p1), rel=1e-10)
    assert abs(forward - backward) > 1e-3 * max(forward, backward)


@pytest.mark.parametrize("n", [4, 12])
@pytest.mark.parametrize("scale", [1.0, 1e-30], ids=["unit", "tiny"])
def test_kl_of_proportional_ill_conditioned_covariances_is_known(rng, n, scale):
    """S2 = c S1 gives KL = n/2 (1/c - 1 + ln c), whatever S1 is. With c a power of two
    c S1 is exact in floating point, so the stored inputs have exactly this KL.
    The tiny scale drives det(S1) far below the smallest double (1e-308)."""
    S1 = ill_conditioned_cov(rng, n, cond=1e10, scale=scale)
    assert np.linalg.cond(S1) > 1e9
    mu = rng.standard_normal(n)
    for c in (4.0, 0.25, 1024.0):
        kl = KLDivergence()(Gaussian(mu, S1), Gaussian(mu, c * S1))
        expected = n / 2 * (1 / c - 1 + math.log(c))
        assert math.isfinite(kl)
        assert kl == pytest.approx(expected, rel=1e-10), f"c={c}"


@pytest.mark.parametrize("n", [4, 6, 12])
def test_kl_with_condition_number_1e10_matches_extended_precision(rng, n):
    """Unrelated ill-conditioned covariances, and a pair that differ only slightly
    (the everyday case of a prediction close to the estimate). float64 Cholesky is
    accurate to about cond * eps = 1e-6 relative here; allow 1e-5."""
    for _ in range(4):
        S1, S2 = ill_conditioned_cov(rng, n), ill_conditioned_cov(rng, n)
        S3 = S1 + 1e-11 * np.eye(n)
        mu1 = 1e-5 * rng.standard_normal(n)
        mu2 = mu1 + 1e-5 * rng.standard_normal(n)
        for A, B in [(S1, S2), (S1, S3), (S3, S1)]:
            kl = kl_gaussian(mu1, A, mu2, B)
            reference = kl_extended_precision(mu1, A, mu2, B)
            assert math.isfinite(kl) and kl >= 0.0
            assert kl == pytest.approx(reference, rel=1e-5)


def test_kl_needs_a_positive_definite_prediction():
    p1 = Gaussian(np.zeros(2), np.eye(2))
    singular = Gaussian(np.zeros(2), np.diag([1.0, 0.0]))
    with pytest.raises(EvteleError, match="positive definite"):
        KLDivergence()(p1, singular)


def test_divergences_reject_beliefs_of_different_sizes():
    p2, p3 = Gaussian(np.zeros(2), np.eye(2)), Gaussian(np.zeros(3), np.eye(3))
    for cls in DIVERGENCES.values():
        with pytest.raises(DimensionError):
            cls()(p2, p3)


# ----------------------------------------------------- other divergences
def test_mean_norm_is_euclidean_distance_of_means(rng):
    p1, p2 = random_gaussian(rng, 5), random_gaussian(rng, 5)
    d = MeanNormDivergence()(p1, p2)
    assert d == pytest.approx(math.sqrt(np.sum((p1.mean - p2.mean) ** 2)), rel=1e-14)
    assert MeanNormDivergence()(p1, Gaussian(p1.mean, p2.cov)) == 0.0  # ignores covariances


def test_mahalanobis_uses_the_prediction_covariance(rng):
    p1, p2 = random_gaussian(rng, 5), random_gaussian(rng, 5)
    d = p1.mean - p2.mean
    expected = math.sqrt(d @ np.linalg.inv(p2.cov) @ d)
    assert MahalanobisDivergence()(p1, p2) == pytest.approx(expected, rel=1e-12)
    other_order = math.sqrt(d @ np.linalg.inv(p1.cov) @ d)
    assert MahalanobisDivergence()(p2, p1) == pytest.approx(other_order, rel=1e-12)
    assert MahalanobisDivergence()(p1, Gaussian(p1.mean, p2.cov)) == 0.0


# ------------------------------------------------------------- registry
def test_make_divergence_builds_every_registered_name():
    for name, cls in DIVERGENCES.items():
        d = make_divergence(name)
        assert type(d) is cls and d.name == name
    assert set(DIVERGENCES) >= {"kl", "mean_norm", "mahalanobis"}


def test_unknown_divergence_lists_the_available_names():
    with pytest.raises(EvteleError) as info:
        make_divergence("nope")
    msg = str(info.value)
    assert "'nope'" in msg and "\n" not in msg
    for name in DIVERGENCES:
        assert name in msg


class TraceRatio(Divergence):
    """A user-defined divergence: how much the prediction over- or under-states P."""

    name = "trace_ratio"

    def _eval(self, mu1, S1, mu2, S2):
        return abs(math.log(np.trace(S2) / np.trace(S1)))


def test_user_defined_divergence_works_through_the_same_interface(monkeypatch):
    p1, p2 = Gaussian(np.zeros(2), np.eye(2)), Gaussian(np.ones(2), 3.0 * np.eye(2))
    d = TraceRatio()
    assert d(p1, p2) == pytest.approx(math.log(3.0)) and d(p1, p1) == 0.0
    with pytest.raises(DimensionError):  # the base class checks, not the hook
        d(p1, Gaussian(np.zeros(3), np.eye(3)))
    monkeypatch.setitem(DIVERGENCES, TraceRatio.name, TraceRatio)
    assert isinstance(make_divergence("trace_ratio"), TraceRatio)
