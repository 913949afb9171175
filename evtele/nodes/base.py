"""What both nodes share: counters of what they sent, received and rejected."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

__all__ = ["NodeCounters"]


@dataclass
class NodeCounters:
    """Messages a node sent and received, and those it rejected, by reason.

    A message that decodes on the wire but makes no sense to the node (wrong
    dimension, a step from the past or future, non-finite numbers, a
    covariance that is not positive definite) is rejected here, counted, and
    never reaches the estimator or the controller.
    """

    sent: int = 0
    received: int = 0
    rejected: Counter = field(default_factory=Counter)

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    @property
    def n_rejected(self) -> int:
        return int(sum(self.rejected.values()))
