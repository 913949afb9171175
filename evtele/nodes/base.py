"""What both nodes share: counters, desync records and the identity wire image."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import TypeVar

_M = TypeVar("_M")

__all__ = ["NodeCounters", "DesyncEvent", "identity_wire"]


@dataclass
class NodeCounters:
    """Messages a node sent and received, and those it rejected, by reason.

    A message that decodes on the wire but makes no sense to the node (wrong
    dimension, a step from the future, non-finite numbers, a covariance that
    is not positive definite, a stale or repeated step) is rejected here,
    counted, and never reaches the estimator or the controller.
    """

    sent: int = 0  # estimates (robot) or policies (operator), retransmissions included
    received: int = 0  # estimates adopted (operator) or policies accepted (robot)
    retransmissions: int = 0  # sends while an earlier one was still unconfirmed
    receipts: int = 0  # receipts that confirmed something this node sent
    receipts_covered: int = 0  # operator: segments confirmed by a later receipt's cover
    late_policies: int = 0  # robot: policies that arrived after their first step
    expired_policies: int = 0  # robot: segments that arrived after their last step (REFUSED)
    desyncs_detected: int = 0  # times this node found the two predictors disagreeing
    rejected: Counter = field(default_factory=Counter)

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    @property
    def n_rejected(self) -> int:
        return int(sum(self.rejected.values()))


@dataclass(frozen=True)
class DesyncEvent:
    """The predictors disagreed from ``start`` until ``end`` (steps), as ``side`` found out.

    ``resolved`` is False if the episode ended first.
    """

    side: str
    start: int
    end: int
    resolved: bool = True

    @property
    def steps(self) -> int:
        return max(0, self.end - self.start)


def identity_wire(msg: _M) -> _M:
    """A wire image that changes nothing (for nodes used without a codec)."""
    return msg
