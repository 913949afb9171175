"""Which policy the robot runs at each step, and the predictor that follows from it.

Both nodes propagate the operator's state predictor (11) with the input the
operator can compute itself, ``u_k = pi~(k, x_check_k)`` (19). Over a link
with delay, *which* ``pi~`` applies at step ``k`` is a matter of record. A
policy travels as one or more *segments* (``interfaces/PROTOCOL.md``, section
5): each covers steps ``k0 .. k0+M-1`` of the policy computed at decision step
``origin``. A segment takes effect at ``k_sw = max(k0, step it arrived)``;
at step ``k`` the robot runs, among the segments that have taken effect by
``k``, the one of the newest origin, and of that origin the one that starts
last (a segment held past its end keeps its last row). Before any segment
takes effect the robot applies zero torque.

:class:`PolicyTimeline` holds that record: the robot's is the truth, the
operator's its belief (``k_sw = k0`` until a receipt says otherwise).
:func:`repropagate` rebuilds the predictor from an estimate at an earlier
step along it. Both nodes run the same code on the same numbers, so they
arrive at the same floats.

:class:`TimelinePolicy` is what the robot will run from a decision step on,
as a :class:`~evtele.control.policies.Policy` whose cost J (17) the operator
can evaluate.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evtele.control.policies import Policy
from evtele.estimation.base import Estimator
from evtele.estimation.belief import Gaussian

__all__ = ["Segment", "PolicyTimeline", "TimelinePolicy", "repropagate"]


@dataclass(frozen=True)
class Segment:
    """``policy`` (steps ``k0 ..``) of the policy computed at ``origin``, in force from ``k_sw``."""

    origin: int
    k0: int
    k_sw: int
    policy: Policy


class _Origin:
    """The segments of one origin, sorted by switch step, with the running best start."""

    def __init__(self) -> None:
        self.keys: list[tuple[int, int]] = []  # (k_sw, k0), sorted
        self.segs: list[Segment] = []
        self._best: list[int] | None = None  # index of the largest k0 among segs[: i + 1]

    def add(self, seg: Segment) -> None:
        i = bisect.bisect_right(self.keys, (seg.k_sw, seg.k0))
        self.keys.insert(i, (seg.k_sw, seg.k0))
        self.segs.insert(i, seg)
        if self._best is not None and i == len(self.segs) - 1:
            # _best is only ever built by at(), for at least one segment: never empty
            prev = self._best[-1]
            self._best.append(i if seg.k0 >= self.segs[prev].k0 else prev)
        else:
            self._best = None

    def remove(self, k0: int) -> Segment | None:
        for i, seg in enumerate(self.segs):
            if seg.k0 == k0:
                del self.keys[i]
                del self.segs[i]
                self._best = None
                return seg
        return None

    def first_sw(self) -> int:
        return self.keys[0][0]

    def at(self, k: int) -> Segment | None:
        i = bisect.bisect_right(self.keys, (k, math.inf)) - 1  # after every (k, k0)
        if i < 0:
            return None
        if self._best is None:
            best, out = 0, []
            for j, seg in enumerate(self.segs):
                if seg.k0 >= self.segs[best].k0:
                    best = j
                out.append(best)
            self._best = out
        return self.segs[self._best[i]]


class PolicyTimeline:
    """The segments received (robot) or sent (operator), and which is in force when."""

    def __init__(self, nu: int) -> None:
        self.nu = int(nu)
        self._origins: dict[int, _Origin] = {}
        self._order: list[int] = []  # origins, newest first
        self.last: Segment | None = None  # the segment added last
        #: bumped by every change of the record (add, correct): a key for callers' memos
        self.version = 0
        self._at: tuple[int, Segment | None] | None = None  # (k, segment_at(k)) of this version

    def __len__(self) -> int:
        return sum(len(o.segs) for o in self._origins.values())

    @property
    def segments(self) -> tuple[Segment, ...]:
        return tuple(s for o in self._order for s in self._origins[o].segs)

    @property
    def newest_origin(self) -> int | None:
        return self._order[0] if self._order else None

    def segments_of(self, origin: int) -> tuple[Segment, ...]:
        """The segments of the policy computed at ``origin``, by switch step."""
        o = self._origins.get(origin)
        return () if o is None else tuple(o.segs)

    def find(self, origin: int, k0: int) -> Segment | None:
        o = self._origins.get(origin)
        if o is None:
            return None
        for seg in o.segs:
            if seg.k0 == k0:
                return seg
        return None

    def segment_at(self, k: int) -> Segment | None:
        """The segment in force at step ``k`` (``None``: none yet, zero torque)."""
        at = self._at
        if at is not None and at[0] == k:  # a node asks for the same step a few times
            return at[1]
        seg = None
        for origin in self._order:
            o = self._origins[origin]
            if o.first_sw() <= k:
                seg = o.at(k)
                break
        self._at = (k, seg)
        return seg

    def policy_at(self, k: int) -> Policy | None:
        seg = self.segment_at(k)
        return None if seg is None else seg.policy

    def input(self, k: int, x: np.ndarray) -> np.ndarray:
        """``pi~(k, x)``, or zero torque where no segment is in force."""
        seg = self.segment_at(k)
        if seg is None:
            return np.zeros(self.nu)
        return seg.policy(k, x)

    def add(self, origin: int, k0: int, k_sw: int, policy: Policy) -> Segment:
        """Record that ``policy`` (segment ``k0`` of ``origin``) takes effect at ``k_sw``."""
        o = self._origins.get(origin)
        if o is None:
            o = self._origins[origin] = _Origin()
            bisect.insort(self._order, origin, key=lambda x: -x)
        seg = Segment(int(origin), int(k0), int(k_sw), policy)
        o.add(seg)
        self.last = seg
        self.version += 1
        self._at = None
        return seg

    def correct(self, origin: int, k0: int, k_sw: int | None) -> int | None:
        """Move segment ``k0`` of ``origin`` to switch at ``k_sw`` (``None``: remove it).

        Returns the first step whose policy may have changed, or ``None``.
        """
        o = self._origins.get(origin)
        if o is None:
            return None
        old = o.remove(k0)
        if old is None:
            return None
        self.version += 1
        self._at = None
        if k_sw is not None:
            o.add(Segment(old.origin, old.k0, int(k_sw), old.policy))
            if k_sw == old.k_sw:
                return None
            return min(old.k_sw, int(k_sw))
        if not o.segs:
            del self._origins[origin]
            self._order.remove(origin)
        return old.k_sw

    def copy(self) -> PolicyTimeline:
        """An independent timeline with the same segments (for what-if evaluations)."""
        out = PolicyTimeline(self.nu)
        for origin in reversed(self._order):
            for seg in self._origins[origin].segs:
                out.add(seg.origin, seg.k0, seg.k_sw, seg.policy)
        out.last = self.last
        return out

    def single_from(self, k: int) -> bool:
        """No segment takes effect after step ``k``: one segment is in force from ``k`` on."""
        return all(k_sw <= k for o in self._origins.values() for k_sw, _ in o.keys)

    def switch_steps(self, k_from: int, k_to: int) -> list[int]:
        """Steps in ``(k_from, k_to)`` where the segment in force may change."""
        steps = set()
        for o in self._origins.values():
            for k_sw, _ in o.keys:
                if k_from < k_sw < k_to:
                    steps.add(k_sw)
        return sorted(steps)


class TimelinePolicy(Policy):
    """What ``timeline`` runs from ``k_start`` on, as one policy (for J, eq. (17))."""

    def __init__(
        self,
        timeline: PolicyTimeline,
        k_start: int,
        k_end: int,
        u_min: np.ndarray,
        u_max: np.ndarray,
    ) -> None:
        super().__init__(k_start, max(1, k_end - k_start), timeline.nu, u_min, u_max)
        self.timeline = timeline

    def __call__(self, k: int, x: np.ndarray) -> np.ndarray:
        return self.timeline.input(k, x)

    def affine_terms(self, i: int) -> tuple[np.ndarray | None, np.ndarray]:
        k = self.k0 + i
        seg = self.timeline.segment_at(k)
        if seg is None:
            return None, np.zeros(self.nu)
        return seg.policy.affine_terms(seg.policy.index(k))

    def affine_rows(self, k: int, n: int, nx: int, F_out: np.ndarray, r_out: np.ndarray) -> None:
        # split [k, k + n) where the segment in force may change; fill each piece at once
        cuts = [k, *self.timeline.switch_steps(k, k + n), k + n]
        for a, b in itertools.pairwise(cuts):
            seg = self.timeline.segment_at(a)
            i, j = a - k, b - k
            if seg is None:
                F_out[i:j] = 0.0
                r_out[i:j] = 0.0
            else:
                seg.policy.affine_rows(a, j - i, nx, F_out[i:j], r_out[i:j])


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
