"""The policy timeline's record as callers see it: the version a memo keys on changes with
every change of the record and never comes back to an earlier value, and a what-if copy
keeps the segment added last.

Written against the survivors of ``make mutation`` in ``evtele/nodes/timeline.py``
(docs/MUTATION.md, "Nodes and divergences, this round").
"""

from __future__ import annotations

import numpy as np

from evtele.control.policies import AffinePolicy
from evtele.nodes.timeline import PolicyTimeline

NU, NX = 1, 2


def _pol(k0: int, M: int, r: float) -> AffinePolicy:
    return AffinePolicy(
        k0, np.zeros((M, NU, NX)), np.full((M, NU), r), np.full(NU, -9.0), np.full(NU, 9.0)
    )


def test_every_change_of_the_record_gives_a_version_not_seen_before():
    """A caller that memoises on (timeline, version) must never see an old version again:
    its memo would hand out an input of a record that no longer holds."""
    tl = PolicyTimeline(NU)
    x = np.zeros(NX)
    seen = [tl.version]
    tl.add(0, 0, 0, _pol(0, 10, 1.0))
    seen.append(tl.version)
    tl.add(5, 5, 8, _pol(5, 10, 2.0))  # the robot reports it took effect late, at 8
    seen.append(tl.version)
    assert tl.input(6, x)[0] == 1.0
    assert tl.correct(5, 5, 5) == 5  # a receipt: it took effect at 5 after all
    seen.append(tl.version)
    assert tl.input(6, x)[0] == 2.0
    assert tl.correct(5, 5, None) == 5  # refused
    seen.append(tl.version)
    assert tl.input(6, x)[0] == 1.0
    assert tl.correct(3, 3, 3) is None  # no such segment: nothing changed
    seen.append(tl.version)
    assert len(set(seen[:-1])) == len(seen) - 1  # every change a new version
    assert seen[-1] == seen[-2]  # no change, same version
    assert seen == sorted(seen)


def test_a_copy_keeps_the_segment_added_last_and_is_independent():
    tl = PolicyTimeline(NU)
    tl.add(5, 5, 5, _pol(5, 10, 2.0))
    tl.add(0, 0, 0, _pol(0, 10, 1.0))  # added last, though of an older origin
    cp = tl.copy()
    assert cp.last is tl.last and cp.last is not None and cp.last.origin == 0
    assert cp.segments == tl.segments
    cp.add(9, 9, 9, _pol(9, 5, 3.0))
    assert len(cp) == 3 and len(tl) == 2 and tl.last.origin == 0


def _rule(segs, k):
    """By brute force: of the segments in force by ``k``, the newest origin's that starts
    last (the rule of evtele/nodes/timeline.py)."""
    live = [s for s in segs if s.k_sw <= k]
    if not live:
        return None
    newest = max(s.origin for s in live)
    return max((s for s in live if s.origin == newest), key=lambda s: (s.k0, s.k_sw))


def test_segments_added_out_of_order_between_questions_follow_the_rule():
    """The robot asks which segment is in force at every step while segments keep
    arriving, late or early, out of order: the answer after each arrival is the rule's."""
    rng = np.random.default_rng(5)
    for _ in range(40):
        tl = PolicyTimeline(NU)
        segs = []
        k0s = rng.permutation(12)[: int(rng.integers(3, 9))] * 5
        for k0 in k0s:
            origin = int(rng.integers(0, 2)) * 100
            k_sw = int(k0) + int(rng.integers(0, 8))
            segs.append(tl.add(origin, int(k0), k_sw, _pol(int(k0), 5, float(k0))))
            for k in range(0, 70, 3):
                assert tl.segment_at(k) == _rule(segs, k), (
                    k,
                    [(s.origin, s.k0, s.k_sw) for s in segs],
                )
