"""The event triggers of Sec. III.

- :class:`EstimationTrigger` -- eq. (12): transmit ``p_hat_{k|k}`` iff
  ``d_est(p_hat_{k|k}, p_hat_{k|k_est}) >= delta_est``.
- :class:`ControlTrigger` -- eq. (16) with the cost difference (17): transmit
  ``pi_k`` iff ``|J_{pi_k}(k, x_check_k) - J_{pi_old}(k, x_check_k)| >= delta_ctrl``.

``delta = 0`` gives periodic communication (every step, every decision).
Both triggers return the decision and the signal that was compared, so that
an episode can log the signal before the decision and check Facts 1 and 2
after it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from evtele.divergence import Divergence, KLDivergence
from evtele.errors import ConfigError
from evtele.estimation.belief import Gaussian

__all__ = ["EstimationTrigger", "ControlTrigger", "check_threshold"]


def check_threshold(value: float, name: str) -> float:
    v = float(value)
    if not (v >= 0.0) or math.isnan(v):
        raise ConfigError(f"{name}={value!r} must be a number >= 0 (0 means periodic)")
    return v


@dataclass(frozen=True)
class EstimationTrigger:
    """Eq. (12). ``divergence`` defaults to the KL divergence (13)."""

    delta_est: float
    divergence: Divergence = field(default_factory=KLDivergence)

    def __post_init__(self) -> None:
        object.__setattr__(self, "delta_est", check_threshold(self.delta_est, "delta_est"))

    def signal(self, p_hat: Gaussian, p_pred: Gaussian) -> float:
        """``d_est(p_hat_{k|k}, prediction)`` in the paper's argument order."""
        return self.divergence(p_hat, p_pred)

    def decide(self, p_hat: Gaussian, p_pred: Gaussian) -> tuple[bool, float]:
        d = self.signal(p_hat, p_pred)
        return d >= self.delta_est, d


@dataclass(frozen=True)
class ControlTrigger:
    """Eqs. (16), (17). The first decision (no policy on the robot yet) always transmits."""

    delta_ctrl: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "delta_ctrl", check_threshold(self.delta_ctrl, "delta_ctrl"))

    @staticmethod
    def signal(J_new: float, J_old: float | None) -> float:
        return math.inf if J_old is None else abs(J_new - J_old)

    def decide(self, J_new: float, J_old: float | None) -> tuple[bool, float]:
        d = self.signal(J_new, J_old)
        return d >= self.delta_ctrl, d
