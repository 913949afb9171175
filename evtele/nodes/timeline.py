"""Which policy the robot runs at each step, and the predictor that follows from it.

Both nodes propagate the operator's state predictor (11) with the input the
operator can compute itself, ``u_k = pi~(k, x_check_k)`` (19). Over a link
with delay, *which* ``pi~`` applies at step ``k`` is a matter of record: a
policy takes effect at its first step ``k0`` if it arrived by then, later if
it arrived late, never if it was lost or refused. :class:`PolicyTimeline`
holds that record (the robot's is the truth; the operator's is its belief,
corrected by the robot's receipts), and :func:`repropagate` rebuilds the
predictor from an estimate at an earlier step along it. Both nodes run the
same code on the same numbers, so they arrive at the same floats.

:class:`SwitchedPolicy` is the policy the robot will run from a decision
step on when a new policy takes effect only at a later step: the operator
evaluates ``J`` of exactly that (17).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evtele.control.policies import Policy
from evtele.estimation.base import Estimator
from evtele.estimation.belief import Gaussian

__all__ = ["PolicySwitch", "PolicyTimeline", "SwitchedPolicy", "repropagate"]


@dataclass(frozen=True)
class PolicySwitch:
    """``policy`` (first step ``k0``) is in force from step ``k_sw`` on."""

    k0: int
    k_sw: int
    policy: Policy


class PolicyTimeline:
    """Switches ordered by step; before the first one the robot applies zero torque."""

    def __init__(self, nu: int) -> None:
        self.nu = int(nu)
        self._switches: list[PolicySwitch] = []
        self._zero = np.zeros(self.nu)
        self._zero.setflags(write=False)

    def __len__(self) -> int:
        return len(self._switches)

    @property
    def switches(self) -> tuple[PolicySwitch, ...]:
        return tuple(self._switches)

    @property
    def last(self) -> PolicySwitch | None:
        return self._switches[-1] if self._switches else None

    def policy_at(self, k: int) -> Policy | None:
        """The policy in force at step ``k`` (``None``: none yet, zero torque)."""
        for sw in reversed(self._switches):
            if sw.k_sw <= k:
                return sw.policy
        return None

    def input(self, k: int, x: np.ndarray) -> np.ndarray:
        """``pi~(k, x)``, or zero torque where no policy is in force."""
        pol = self.policy_at(k)
        if pol is None:
            return self._zero.copy()
        return pol(k, x)

    def add(self, k0: int, k_sw: int, policy: Policy) -> None:
        """Record that ``policy`` takes effect at ``k_sw`` (after every earlier switch)."""
        if self._switches and k_sw < self._switches[-1].k_sw:
            raise ValueError(
                f"a switch at step {k_sw} comes before the last one ({self._switches[-1].k_sw})"
            )
        self._switches.append(PolicySwitch(int(k0), int(k_sw), policy))

    def find(self, k0: int) -> PolicySwitch | None:
        for sw in self._switches:
            if sw.k0 == k0:
                return sw
        return None

    def correct(self, k0: int, k_sw: int | None) -> int | None:
        """Move the switch of the policy starting at ``k0`` to ``k_sw`` (``None``: remove it).

        Returns the first step whose input may have changed, or ``None`` if
        nothing changed.
        """
        for i, sw in enumerate(self._switches):
            if sw.k0 != k0:
                continue
            if k_sw is not None and sw.k_sw == k_sw:
                return None
            del self._switches[i]
            if k_sw is not None:
                self._switches.append(PolicySwitch(sw.k0, int(k_sw), sw.policy))
                self._switches.sort(key=lambda s: (s.k_sw, s.k0))
                return min(sw.k_sw, int(k_sw))
            return sw.k_sw
        return None


class SwitchedPolicy(Policy):
    """``before`` (or zero torque if ``None``) for steps ``< k_sw``, ``after`` from ``k_sw``."""

    def __init__(self, before: Policy | None, after: Policy, k_sw: int, k_start: int) -> None:
        super().__init__(k_start, max(1, after.k_end - k_start), after.nu, after.u_min, after.u_max)
        self.before = before
        self.after = after
        self.k_sw = int(k_sw)

    def _part(self, k: int) -> Policy | None:
        return self.after if k >= self.k_sw else self.before

    def __call__(self, k: int, x: np.ndarray) -> np.ndarray:
        part = self._part(k)
        if part is None:
            return np.zeros(self.nu)
        return part(k, x)

    def affine_terms(self, i: int) -> tuple[np.ndarray | None, np.ndarray]:
        k = self.k0 + i
        part = self._part(k)
        if part is None:
            return None, np.zeros(self.nu)
        return part.affine_terms(part.index(k))

    def affine_rows(self, k: int, n: int, nx: int, F_out: np.ndarray, r_out: np.ndarray) -> None:
        m = max(0, min(n, self.k_sw - k))  # rows that come from ``before``
        if m:
            if self.before is None:
                F_out[:m] = 0.0
                r_out[:m] = 0.0
            else:
                self.before.affine_rows(k, m, nx, F_out[:m], r_out[:m])
        if m < n:
            self.after.affine_rows(k + m, n - m, nx, F_out[m:n], r_out[m:n])


def repropagate(
    predictor: Estimator,
    base: Gaussian,
    k_to: int,
    timeline: PolicyTimeline,
    *,
    visit: Callable[[Gaussian], None] | None = None,
) -> Gaussian:
    """The predictor (11) from ``base`` (at step ``base.k``) to step ``k_to``.

    Each step applies ``timeline.input(j, x_check_j)``, the same rule the
    nodes use step by step, so the result equals what step-by-step
    propagation would have produced. ``visit`` sees every belief on the way,
    ``base`` and the result included.
    """
    b = base
    if visit is not None:
        visit(b)
    for j in range(base.k, k_to):
        b = predictor.predict(b, timeline.input(j, b.mean))
        if visit is not None:
            visit(b)
    return b
