"""The robot side of Fig. 3(b), as a state machine with one step in two phases.

A node never touches a transport or a clock: the simulator (or a live
runner) hands it what arrived and sends what it returns. The robot's step
``k`` has two phases, because the plant sits between them:

- :meth:`RobotNode.sense` (order of events, steps 1-2) -- take what arrived,
  run the estimator E on ``y_k`` (measurement update), compare ``p_hat_{k|k}``
  with the copy of the operator's predictor and send the estimate iff
  ``d_est >= delta_est`` (12).
- :meth:`RobotNode.act` (steps 5-6) -- take what arrived (policies (15),
  receipts), compute ``u_k = pi~(k, x_check_k)`` (19) or, as an option,
  ``pi~(k, x_hat_{k|k})`` (20), and propagate the estimator with ``u_k`` and
  the predictor copies with the input the operator can compute.

Protocol v2 (``interfaces/PROTOCOL.md``), for a link with delay and loss:

- The robot keeps two copies of the operator's predictor. ``p_check`` is
  what the operator is *known* to hold: it is rebuilt only when a receipt
  says the operator adopted an estimate, from that estimate along the policy
  timeline (:func:`~evtele.nodes.timeline.repropagate`), exactly as the
  operator rebuilt it. The trigger compares with it, so an estimate that is
  lost is followed by another one. ``p_pending`` is what the operator will
  hold once the newest estimate sent arrives; law (19) uses it, so the
  input the robot applies is the one the operator's predictor will assume.
  On an ideal link both are the estimate just sent, as in the paper.
- While an estimate is unconfirmed and ``p_pending`` still describes
  ``p_hat`` within ``delta_est``, the trigger waits ``retransmit_after``
  steps for the receipt before it sends again.
- A policy travels as one message or as segments of a few steps each; a
  segment takes effect at its first step ``k0``, or at once if it arrives
  later (``LATE``); which segment is in force when is the rule of
  :class:`~evtele.nodes.timeline.PolicyTimeline`. Every segment is answered
  with a receipt that says when it took effect, so the operator can correct
  its record; the receipt of a segment that took effect on time also covers
  the adjoining on-time segments of its policy before it, so one lost
  receipt costs nothing once the next arrives. Before the first policy
  takes effect the robot applies zero torque, and the predictors know it.
- A receipt carries a digest of the operator's predictor at the step it
  adopted the estimate; when the robot's own rebuild disagrees, the robot has
  detected a desync: it repeats its last policy receipt and sends an
  estimate at once, until a receipt's digest agrees again.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from evtele.errors import ConfigError
from evtele.estimation.base import Estimator
from evtele.estimation.belief import Gaussian
from evtele.nodes.base import DesyncEvent, NodeCounters, identity_wire
from evtele.nodes.convert import belief_from_msg, estimate_msg, policy_from_msg
from evtele.nodes.timeline import PolicyTimeline, repropagate
from evtele.triggers import EstimationTrigger
from evtele.wire import (
    EstimateMsg,
    Message,
    MsgType,
    PolicyMsg,
    ReceiptMsg,
    ReceiptStatus,
    belief_digest,
)

if TYPE_CHECKING:
    from evtele.control.policies import Policy
    from evtele.control.safe import Watchdog
    from evtele.security.plausibility import Plausibility

__all__ = ["RobotNode", "ControlLaw", "SenseResult"]

ControlLaw = Literal["predicted", "estimated"]


@dataclass(frozen=True)
class SenseResult:
    """What :meth:`RobotNode.sense` decided at step ``k``."""

    gamma: bool  # an estimate is sent (12)
    d_trigger: float  # d_est(p_hat_{k|k}, p_check_k) that the trigger compared
    retransmission: bool  # sent while an earlier estimate was still unconfirmed
    outbox: tuple[Message, ...]


class RobotNode:
    """Estimator, predictor copies, estimation trigger and policy execution.

    ``estimator`` is the robot's filter E (it may know noise the operator does
    not); ``predictor`` is the operator's predictor model, of which the robot
    keeps copies. ``wire_image`` maps a message to what the peer decodes
    (float32 rounding, a symmetrised covariance); the robot keeps that, so
    both sides hold the same numbers.
    """

    def __init__(
        self,
        estimator: Estimator,
        predictor: Estimator,
        trigger: EstimationTrigger,
        belief0: Gaussian,
        *,
        u_min: np.ndarray,
        u_max: np.ndarray,
        control_law: ControlLaw = "predicted",
        wire_image: Callable[[Message], Message] = identity_wire,
        retransmit_after: int = 1,
        limits: Plausibility | None = None,
        watchdog: Watchdog | None = None,
        safe_action: Callable[[np.ndarray], np.ndarray] | None = None,
        estimated_from: int | None = None,
    ) -> None:
        if control_law not in ("predicted", "estimated"):
            raise ConfigError(
                f"control_law={control_law!r}: use 'predicted' (19) or 'estimated' (20)"
            )
        if retransmit_after < 1:
            raise ConfigError(f"retransmit_after={retransmit_after!r} must be >= 1 step")
        # issue 11: plausibility limits on policies; the watchdog and its safe action
        # (u = safe_action(x_hat_{k|k})) for steps no valid policy covers
        self.limits = limits
        self.watchdog = watchdog
        self.safe_action = safe_action
        self.watchdog_reason: str | None = None  # why the last applied_input() used it
        self.estimator = estimator
        self.predictor = predictor
        self.trigger = trigger
        self.control_law = control_law
        # from this step on, law (20) on x_hat_{k|k} whatever control_law says (a lossy link:
        # the final approach closes the loop on the robot's own estimate, section 16)
        self.estimated_from = estimated_from
        self.wire_image = wire_image
        self.retransmit_after = int(retransmit_after)
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.nu = self.u_min.shape[0]
        self.p_hat: Gaussian = belief0  # p_hat_{k|k-1} before sense(), p_hat_{k|k} after
        self.p_check: Gaussian = belief0  # the operator's predictor as the robot knows it
        self.p_pending: Gaussian = belief0  # ... as it will be once the newest estimate lands
        self.timeline = PolicyTimeline(self.nu)  # what the robot ran: the truth
        self.counters = NodeCounters()
        self.desync_events: list[DesyncEvent] = []
        # step -> estimate sent, no receipt yet; a receipt confirms every step up to its own,
        # so the newest estimate sent is the largest step here while there is any
        self._unconfirmed: dict[int, Gaussian] = {}
        self._receipts: dict[tuple[int, int], ReceiptMsg] = {}  # (origin, k0) -> its receipt
        self._desync_since: int | None = None
        self._resync_due = False
        # (k, p_check, timeline, its version, pi~(k, x_check_k)) of the last input_for_predictor
        self._u_check: tuple[int, Gaussian, PolicyTimeline, int, np.ndarray] | None = None

    # ------------------------------------------------------------ state
    @property
    def policy(self) -> Policy | None:
        """The newest policy segment on the robot (it may take effect only at its k0)."""
        last = self.timeline.last
        return None if last is None else last.policy

    @property
    def estimate_in_flight(self) -> bool:
        """An estimate was sent and the robot has no receipt for it yet."""
        return bool(self._unconfirmed)

    @property
    def in_desync(self) -> bool:
        return self._desync_since is not None

    # ---------------------------------------------------------- phase A
    def sense(self, k: int, y: np.ndarray, inbox: Sequence[Message] = ()) -> SenseResult:
        """Steps 1-2: what arrived, the measurement update with ``y_k`` and the trigger (12)."""
        out: list[Message] = []
        self._take(k, inbox, out)
        self.p_hat = self.estimator.update(self.p_hat, y)
        gamma, d = self.trigger.decide(self.p_hat, self.p_check)
        if self._resync_due:  # a receipt disagreed: the estimate goes at once
            gamma = True
            self._resync_due = False
        elif gamma and self._unconfirmed:
            # Wait for the receipt while the estimate in flight still describes p_hat.
            waited = k - max(self._unconfirmed)
            gamma = (
                waited >= self.retransmit_after
                or self.trigger.decide(self.p_hat, self.p_pending)[0]
            )
        elif self._desync_since is not None and self._unconfirmed:
            # (the trigger is quiet) the resync estimate is repeated until a receipt comes
            # (PROTOCOL.md section 16)
            waited = k - max(self._unconfirmed)
            gamma = waited >= self.retransmit_after
        retransmission = False
        if gamma:
            retransmission = bool(self._unconfirmed)
            msg = self.wire_image(estimate_msg(self.p_hat))
            assert isinstance(msg, EstimateMsg)
            decoded = belief_from_msg(msg)
            self.p_hat = decoded
            self.p_pending = decoded
            self._unconfirmed[k] = decoded
            self.counters.sent += 1
            if retransmission:
                self.counters.retransmissions += 1
            out.append(msg)
        return SenseResult(bool(gamma), float(d), retransmission, tuple(out))

    # ---------------------------------------------------------- phase B
    def act(self, k: int, inbox: Sequence[Message] = ()) -> tuple[np.ndarray, tuple[Message, ...]]:
        """Steps 5-6: take policies and receipts, return ``u_k`` (19)/(20) and what to send."""
        out = self.receive(k, inbox)
        u = self.applied_input(k)
        self.propagate(u)
        return u, out

    def receive(self, k: int, inbox: Sequence[Message]) -> tuple[Message, ...]:
        """Step 5, first half: take policies (15) and receipts; returns what to send."""
        out: list[Message] = []
        self._take(k, inbox, out)
        return tuple(out)

    def applied_input(self, k: int) -> np.ndarray:
        """``u_k``: law (19) on the pending copy, or (20) on ``x_hat_{k|k}``.

        With a watchdog, a step that no valid policy covers gets the safe
        action on ``x_hat_{k|k}`` instead (:mod:`evtele.control.safe`); the
        predictors keep the input the operator can compute, and the
        estimation trigger sends what the difference costs.

        Under law (19) with the pending copy the known one, the array returned is
        :meth:`input_for_predictor`'s of this step: do not write into it.
        """
        self.watchdog_reason = None
        if self.watchdog is not None and self.safe_action is not None:
            self.watchdog_reason = self.watchdog.check(k, self.timeline.policy_at(k))
            if self.watchdog_reason is not None:
                return self.safe_action(self.p_hat.mean)
        estimated = self.control_law == "estimated" or (
            self.estimated_from is not None and k >= self.estimated_from
        )
        if estimated and self.timeline.policy_at(k) is not None:
            return self.timeline.input(k, self.p_hat.mean)
        if self.p_pending is self.p_check:
            # law (19) on the known copy is pi~(k, x_check_k): the predictors' input, asked
            # again this step, computed once (the same array: do not write into it)
            return self.input_for_predictor(k)
        return self.timeline.input(k, self.p_pending.mean)

    def input_for_predictor(self, k: int) -> np.ndarray:
        """``pi~(k, x_check_k)`` on the known copy: the input the operator's predictor uses.

        Asked up to three times a step (law (19) on the known copy in
        :meth:`applied_input`, the simulator's check, then :meth:`propagate`): after the
        first, with the same step, copy and record, it is the array of the first (do
        not write into it).
        """
        pc, tl = self.p_check, self.timeline
        memo = self._u_check
        if (
            memo is not None
            and memo[0] == k
            and memo[1] is pc
            and memo[2] is tl
            and memo[3] == tl.version
        ):
            return memo[4]
        u = tl.input(k, pc.mean)
        self._u_check = (k, pc, tl, tl.version, u)
        return u

    def propagate(self, u_applied: np.ndarray) -> None:
        """Step 6: the estimator with ``u_k``; each copy with ``pi~(k, its own mean)``."""
        k = self.p_check.k
        same = self.p_pending is self.p_check
        self.p_hat = self.estimator.predict(self.p_hat, u_applied)
        self.p_check = self.predictor.predict(self.p_check, self.input_for_predictor(k))
        if same:
            self.p_pending = self.p_check
        else:
            u_pend = self.timeline.input(k, self.p_pending.mean)
            self.p_pending = self.predictor.predict(self.p_pending, u_pend)

    # ------------------------------------------------------- receiving
    def _take(self, k: int, inbox: Sequence[Message], out: list[Message]) -> None:
        for msg in inbox:
            if isinstance(msg, ReceiptMsg) and msg.acked == MsgType.ESTIMATE:
                self._on_estimate_receipt(k, msg, out)
            elif isinstance(msg, PolicyMsg):
                self._on_policy(k, msg, out)
            else:
                self.counters.reject("unexpected_type")

    def _on_policy(self, k: int, msg: PolicyMsg, out: list[Message]) -> None:
        if msg.horizon > 1 and k >= msg.k0 + msg.horizon:
            # Every step of it is past: it cannot take effect. Say so (REFUSED), so the
            # operator corrects its record instead of sending it for ever.
            key = (msg.origin_step, int(msg.k0))
            earlier = self._receipts.get(key)
            if earlier is None:
                if (
                    policy_from_msg(
                        msg, self.p_hat.n, self.nu, self.u_min, self.u_max, k, self.counters
                    )
                    is None
                ):
                    return  # malformed: rejected and counted
                self.counters.expired_policies += 1
                earlier = ReceiptMsg(MsgType.POLICY, key[1], k, ReceiptStatus.REFUSED, key[0])
                self._receipts[key] = earlier
            out.append(earlier)
            return
        pol = policy_from_msg(
            msg, self.p_hat.n, self.nu, self.u_min, self.u_max, k, self.counters, self.limits
        )
        if pol is None:
            return
        if self.watchdog is not None:
            self.watchdog.heard(k)
        k0 = int(msg.k0)
        origin = msg.origin_step
        earlier = self._receipts.get((origin, k0))
        if earlier is not None:  # the operator repeats a segment whose receipt it missed
            self.counters.reject("duplicate")
            out.append(earlier)
            return
        self.counters.received += 1
        if k0 >= k:
            status, k_sw = ReceiptStatus.ADOPTED, k0
        else:
            status, k_sw = ReceiptStatus.LATE, k
            self.counters.late_policies += 1
        self.timeline.add(origin, k0, k_sw, pol)
        cover = self._cover(origin, k0) if status == ReceiptStatus.ADOPTED else 0
        receipt = ReceiptMsg(MsgType.POLICY, k0, k_sw, status, origin, cover)
        self._receipts[(origin, k0)] = receipt
        out.append(receipt)

    def _cover(self, origin: int, k0: int) -> int:
        """Steps before ``k0`` over which this origin's segments adjoin and took effect on time.

        The receipt of segment ``k0`` then confirms those too (PROTOCOL.md section 6a), so
        a lost receipt is made up for by the next one.
        """
        ends = {s.k0 + s.policy.horizon: s for s in self.timeline.segments_of(origin)}
        start = k0
        # prev ends at start (horizon >= 1), so it starts before it
        while (prev := ends.get(start)) is not None and prev.k_sw == prev.k0:
            if k0 - prev.k0 > 0xFFFF:
                break
            start = prev.k0
        return k0 - start

    def _on_estimate_receipt(self, k: int, msg: ReceiptMsg, out: list[Message]) -> None:
        base = self._unconfirmed.get(int(msg.step))
        if base is None:
            self.counters.reject("unexpected_receipt")
            return
        self.counters.receipts += 1
        if self.watchdog is not None:
            self.watchdog.heard(k)
        for step in [s for s in self._unconfirmed if s <= msg.step]:
            del self._unconfirmed[step]
        seen: list[Gaussian] = []

        def visit(b: Gaussian) -> None:
            if b.k == msg.at:
                seen.append(b)

        self.p_check = repropagate(self.predictor, base, k, self.timeline, visit=visit)
        if not self._unconfirmed:
            self.p_pending = self.p_check
        # not seen: the operator adopted it at a step the robot has not reached (cannot
        # happen with one clock), a disagreement
        agrees = bool(seen) and belief_digest(seen[0].mean, seen[0].cov) == msg.ref
        if agrees:
            if self._desync_since is not None:
                self.desync_events.append(DesyncEvent("robot", self._desync_since, k))
                self._desync_since = None
            return
        if self._desync_since is None:
            self._desync_since = int(msg.at)
            self.counters.desyncs_detected += 1
        self._resync_due = True
        # the operator may not know when a segment took effect: tell it again for every
        # segment that took effect since the estimate it adopted
        for seg in self.timeline.segments:
            if seg.k_sw >= msg.step and (seg.origin, seg.k0) in self._receipts:
                out.append(self._receipts[(seg.origin, seg.k0)])
        # ... and for every segment it refused since then (the operator's record may still
        # have it in force)
        for rc in self._receipts.values():
            if rc.status == ReceiptStatus.REFUSED and rc.at >= msg.step:
                out.append(rc)

    def close_events(self, k_end: int) -> None:
        """End an open desync at the end of the episode (it is then unresolved)."""
        if self._desync_since is not None:
            self.desync_events.append(DesyncEvent("robot", self._desync_since, k_end, False))
            self._desync_since = None
