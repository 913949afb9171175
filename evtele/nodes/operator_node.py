"""The operator side of Fig. 3(a), as a state machine with one step.

:meth:`OperatorNode.step` carries the operator's part of the order of events
(steps 3, 4 and 6):

3. take what arrived: every valid estimate resets the predictor ``p_check``
   (11) -- at the estimate's own step, then re-propagated to the current step
   along the policy timeline, so a late estimate lands where the robot's copy
   will put it -- and is answered with a receipt; policy receipts correct the
   record of when each policy took effect on the robot;
4. at a decision step, recompute ``pi_k`` with the controller C from
   ``x_check_k`` over the remaining horizon (warm-started), evaluate
   ``d_ctrl = |J_{pi_k}(k, x_check_k) - J_{pi~}(k, x_check_k)|`` (17) and
   transmit ``pi_k`` iff ``d_ctrl >= delta_ctrl`` (16). The first decision
   always transmits (the robot has no policy yet);
6. propagate the predictor with ``u = pi~(k, x_check_k)``.

A policy takes effect ``lead_steps(k, bytes)`` steps after the decision (0 on
an ideal link), when the link should have delivered it; it is sent from that
step on only, as one message or (``segment_steps`` > 0) as segments of that
many steps, the earliest first, each early enough to arrive before it is
needed. ``J`` of both candidates is evaluated on what the robot will
actually run from ``k``: the old policy until the switch, the new one
after. On sending, the operator adopts the policy as it will be decoded, so
J of the executed policy is computed from exactly what the robot runs.

A segment without a receipt ``receipt_timeout`` steps after it should have
arrived is sent again (a receipt also confirms the adjoining on-time segments
before it: its ``cover``); a receipt that says it took effect late makes the
operator correct its timeline and rebuild the predictor: a desync, found by
the node itself, counted with its length.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from evtele.control.policies import AffinePolicy, Policy
from evtele.estimation.base import Estimator
from evtele.estimation.belief import Gaussian
from evtele.nodes.base import DesyncEvent, NodeCounters, identity_wire
from evtele.nodes.convert import belief_from_msg_checked, policy_from_wire, policy_msg
from evtele.nodes.timeline import PolicyTimeline, TimelinePolicy, repropagate
from evtele.triggers import ControlTrigger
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
    from evtele.policy_codec import PolicySelector
    from evtele.security.plausibility import Plausibility
    from evtele.wire import Codec

__all__ = ["OperatorNode", "ControlDecision", "OperatorStep"]


@dataclass(frozen=True)
class ControlDecision:
    """What happened at one decision step ``k``."""

    k: int
    gamma: bool
    d_trigger: float  # |J_new - J_old| before the decision (inf at the first)
    d_after: float  # d_ctrl(pi_k, pi~_k) after the decision: what Fact 2 bounds
    J_new: float  # J_{pi_k}(k, x_check_k)
    J_exec: float  # J_{pi~_k}(k, x_check_k), the policy the robot executes
    bytes_sent: int  # encoded size of the policy sent (0 if none)
    iterations: int
    k_valid: int = -1  # first step of the policy sent (-1 if none)
    replan_failed: bool = False  # the replan failed: the robot keeps its policy, nothing sent
    encoding: str = "full"  # the encoding of pi_k, sent or not (what ``auto`` picked)


@dataclass(frozen=True)
class OperatorStep:
    """What :meth:`OperatorNode.step` did at step ``k``."""

    outbox: tuple[Message, ...]
    decision: ControlDecision | None
    p_check: Gaussian  # the predictor at step k after steps 3-4 (what Fact 1 is about)
    u_pred: np.ndarray  # the input it was propagated with (step 6)
    adopted: int  # estimates adopted this step


@dataclass
class _SentSegment:
    msg: PolicyMsg
    origin: int
    k0: int
    resend_at: int
    resends: int = 0
    held: bool = False  # not sent yet: it starts further ahead than the robot accepts


class OperatorNode:
    """Predictor, controller C and control trigger.

    ``encoded_size`` gives the bytes a message takes on the wire (for the
    lead time); ``lead_steps(k, nbytes)`` how many steps after the decision
    at ``k`` a policy of that size can take effect (0: at once, an ideal link).
    """

    def __init__(
        self,
        predictor: Estimator,
        controller: Any,  # an evtele.control Controller (design, cost_of, last_result)
        trigger: ControlTrigger,
        belief0: Gaussian,
        *,
        u_min: np.ndarray,
        u_max: np.ndarray,
        wire_image: Callable[[Message], Message] = identity_wire,
        encoded_size: Callable[[Message], int] | None = None,
        lead_steps: Callable[[int, int], int] | None = None,
        receipt_timeout: int = 50,
        segment_steps: int = 0,
        k_end: int | None = None,
        limits: Plausibility | None = None,
        policy_selector: PolicySelector | None = None,
        codec: Codec | None = None,
    ) -> None:
        self.limits = limits  # evtele.security.plausibility.Plausibility (issue 11)
        #: J_pi the control trigger compares: "nominal" (a rollout from the predicted
        #: mean) or "sigma_points" (its expectation over the predicted belief)
        self.j_pi = "nominal"
        self.selector = policy_selector  # a PolicySelector; None: the full encoding
        self.codec = codec  # the link's Codec, for compact encodings
        self.predictor = predictor
        self.controller = controller
        self.trigger = trigger
        self.wire_image = wire_image
        self.encoded_size = encoded_size
        self.lead_steps = lead_steps
        self.receipt_timeout = max(1, int(receipt_timeout))
        self.segment_steps = max(0, int(segment_steps))
        self.k_end = k_end if k_end is not None else getattr(controller, "k_end", None)
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.nu = self.u_min.shape[0]
        self.p_check: Gaussian = belief0
        self._base: Gaussian = belief0  # the newest estimate adopted (or the prior)
        self._adopted_step = -1  # its step (-1: none yet)
        self.timeline = PolicyTimeline(self.nu)  # when each policy took effect, as known
        self.counters = NodeCounters()
        self.desync_events: list[DesyncEvent] = []
        self._pending: dict[tuple[int, int], _SentSegment] = {}
        self._pending_min: float | None = None  # smallest k0 among them (None: recompute)
        self._history: dict[int, Gaussian] = {}  # p_check at each step since the estimate
        self.max_resends_per_step = 8
        # segments: the steps a policy takes effect later than the link needs, so that its
        # first segments can be sent again before they are needed (PROTOCOL.md section 17)
        self.retry_margin = 2 * self.receipt_timeout if self.segment_steps else 0

    # ------------------------------------------------------------ state
    @property
    def policy(self) -> Policy | None:
        """The newest policy sent, as the robot decodes it."""
        last = self.timeline.last
        return None if last is None else last.policy

    def policy_in_flight(self, k: int) -> bool:
        """A policy segment that should be in force at ``k`` has no receipt yet."""
        if self._pending_min is None:
            self._pending_min = min((p.k0 for p in self._pending.values()), default=math.inf)
        return self._pending_min <= k

    # ------------------------------------------------------------- step
    def step(self, k: int, inbox: Sequence[Message] = (), *, decide: bool = False) -> OperatorStep:
        """Steps 3, 4 (if ``decide``) and 6 of step ``k``."""
        out: list[Message] = []
        adopted = self.receive(k, inbox, out)
        decision = self.decide(k, out) if decide else None
        self._resend_due(k, out)
        p_check = self.p_check
        self._history[k] = p_check
        u_pred = self.input_for_predictor(k)
        self.propagate(u_pred)
        return OperatorStep(tuple(out), decision, p_check, u_pred, adopted)

    # ---------------------------------------------------------- step 3
    def receive(self, k: int, inbox: Sequence[Message], out: list[Message]) -> int:
        """Adopt the newest valid estimate (11), take policy receipts; returns estimates adopted."""
        best: Gaussian | None = None
        for msg in inbox:
            if isinstance(msg, ReceiptMsg) and msg.acked == MsgType.POLICY:
                self._on_policy_receipt(k, msg)
                continue
            if not isinstance(msg, EstimateMsg):
                self.counters.reject("unexpected_type")
                continue
            b = belief_from_msg_checked(msg, self.p_check.n, k, self.counters, self.limits)
            if b is None:
                continue
            newest = self._adopted_step if best is None else best.k
            if b.k <= newest:
                self.counters.reject("stale")
                continue
            best = b
        if best is None:
            return 0
        self._base = best
        self._adopted_step = best.k
        self._history = {}
        self.p_check = repropagate(self.predictor, best, k, self.timeline, visit=self._remember)
        self.counters.received += 1
        digest = belief_digest(self.p_check.mean, self.p_check.cov)
        out.append(ReceiptMsg(MsgType.ESTIMATE, best.k, k, ReceiptStatus.ADOPTED, digest))
        return 1

    def _remember(self, b: Gaussian) -> None:
        self._history[b.k] = b

    def _rebuild_from(self, k_changed: int, k: int) -> None:
        """Rebuild the predictor at ``k`` after the timeline changed from ``k_changed`` on."""
        start = max(self._base.k, k_changed)
        b = self._history.get(start)
        if b is None:
            b, start = self._base, self._base.k
        self._history = {j: v for j, v in self._history.items() if j < start}
        self.p_check = repropagate(self.predictor, b, k, self.timeline, visit=self._remember)

    def _on_policy_receipt(self, k: int, msg: ReceiptMsg) -> None:
        origin, k0 = int(msg.ref), int(msg.step)
        covered = 0
        if msg.cover:  # earlier segments of this policy that took effect at their k0
            for key in [
                key for key in self._pending if key[0] == origin and k0 - msg.cover <= key[1] < k0
            ]:
                del self._pending[key]
                covered += 1
            self.counters.receipts_covered += covered
        sent = self._pending.pop((origin, k0), None)
        if covered:
            self._pending_min = None
        if sent is None:
            if not covered:
                self.counters.reject("unexpected_receipt")
            return
        self._pending_min = None
        self.counters.receipts += 1
        if msg.status == ReceiptStatus.ADOPTED and msg.at == sent.k0:
            return
        k_sw = None if msg.status == ReceiptStatus.REFUSED else int(msg.at)
        changed = self.timeline.correct(sent.origin, sent.k0, k_sw)
        if changed is None:
            return
        # The operator's predictor assumed the segment from k0 on: a desync it found itself,
        # unless the rebuilt predictor is the same (a newer estimate, or a newer segment in
        # force, made the record's error irrelevant), in which case it ended with that estimate.
        before = self.p_check
        self._rebuild_from(changed, k)
        same = np.array_equal(before.mean, self.p_check.mean) and np.array_equal(
            before.cov, self.p_check.cov
        )
        end = max(sent.k0, self._base.k) if same else k
        if end <= sent.k0:
            return  # it never changed an input the predictor used: no desync
        self.counters.desyncs_detected += 1
        self.desync_events.append(DesyncEvent("operator", sent.k0, end))

    # ---------------------------------------------------------- step 4
    def decide(self, k: int, out: list[Message]) -> ControlDecision:
        """Replan from ``x_check_k`` and run the control trigger (16)."""
        x = np.array(self.p_check.mean)
        new = self.controller.design(k, x)
        last_res = getattr(self.controller, "last_result", None)  # None: no solver (LQR)
        failed = bool(getattr(last_res, "replan_failed", False))
        iters = int(getattr(last_res, "iterations", 0))
        k_end = self.k_end if self.k_end is not None else new.k0 + new.horizon
        if failed and len(self.timeline) > 0:
            # Every recovery step failed: keep the policy the robot has, send nothing.
            kept = self._executed(self.timeline, k, k_end, new)
            J_exec = float(self.controller.cost_of(kept, k, x))
            return ControlDecision(k, False, 0.0, 0.0, J_exec, J_exec, 0, iters, -1, True)
        k_valid, parts = self._plan(k, new)
        old = self._executed(self.timeline, k, k_end, new)  # None: the robot has none yet
        J_old = None if old is None else float(self.controller.cost_of(old, k, x))
        if not parts:
            candidate = old if old is not None else new
        elif parts[0] is new:  # the whole policy from k (_plan), the ideal link's case
            candidate = new  # the solver's own cost (the paper's case)
        else:
            trial = self.timeline.copy()
            for part in parts:
                trial.add(self._origin(k, part), part.k0, part.k0, part)
            candidate = self._executed(trial, k, k_end, new)
        J_new = float(self.controller.cost_of(candidate, k, x))
        compact: list[PolicyMsg] | None = None
        encoding = "full"
        if self.selector is not None and not self.selector.is_full and parts:
            # encode before the trigger: (17) compares what the robot would run with what it runs
            compact, encoding, J_new = self._compact(k, x, new, parts, k_end, J_new)
        if self.j_pi != "nominal":
            # the trigger compares expectations of J_pi over the predicted belief
            if compact is not None:
                trial = self.timeline.copy()
                for m in compact:
                    trial.add(
                        m.origin_step, m.k0, m.k0, policy_from_wire(m, self.u_min, self.u_max)
                    )
                candidate = self._executed(trial, k, k_end, new)
            J_new = self._expected_cost(candidate, k)
            J_old = None if old is None else self._expected_cost(old, k)
        gamma, d = self.trigger.decide(J_new, J_old)
        if gamma and not parts:
            gamma = False  # it could only take effect after the horizon
        nbytes = 0
        if gamma:
            segmented = self.segment_steps > 0
            due = k
            total = 0
            for i, part in enumerate(parts):
                raw = (
                    policy_msg(part, origin=k if segmented else None)
                    if compact is None
                    else compact[i]
                )
                msg = self.wire_image(raw)
                assert isinstance(msg, PolicyMsg)
                size = self.encoded_size(msg) if self.encoded_size is not None else 0
                nbytes += size
                total += size
                if self.lead_steps is not None:
                    due = k + self.lead_steps(k, total)
                decoded = policy_from_wire(msg, self.u_min, self.u_max)
                origin = msg.origin_step
                self.timeline.add(origin, msg.k0, msg.k0, decoded)
                # a segment's receipt is due receipt_timeout steps after the segment should
                # have arrived (segments: that is long before k0, so a lost one has time to
                # go again before it is needed); a whole policy waits until its k0
                first_check = (due if segmented else max(due, msg.k0)) + self.receipt_timeout
                sent = _SentSegment(msg, origin, msg.k0, first_check)
                self._pending[(origin, msg.k0)] = sent
                self._pending_min = None
                lead_limit = self._lead_limit()
                if lead_limit is not None and msg.k0 > k + lead_limit:
                    # the robot refuses a segment this far ahead (plausibility): send it later
                    sent.held = True
                    sent.resend_at = msg.k0 - lead_limit
                    continue
                out.append(msg)
            executed = self._executed(self.timeline, k, k_end, new)
            # The operator adopts what it sent, so pi_k is the decoded policy.
            J_exec = float(self.controller.cost_of(executed, k, x))
            J_new = J_exec
            self.counters.sent += 1
            d_after = 0.0
        else:
            J_exec = float(J_old) if J_old is not None else math.nan
            d_after = d
        kv = k_valid if gamma else -1
        return ControlDecision(
            k, gamma, d, d_after, J_new, J_exec, nbytes, iters, kv, failed, encoding
        )

    def _expected_cost(self, policy: Policy, k: int) -> float:
        """``E[J_pi(k, x)]`` over ``x ~ p_check_k``: the mean over its 2 nx sigma points
        (:meth:`Gaussian.sigma_points`), each a nominal rollout."""
        pts = self.p_check.sigma_points()
        return float(np.mean([float(self.controller.cost_of(policy, k, x)) for x in pts]))

    def _compact(
        self,
        k: int,
        x: np.ndarray,
        new: Policy,
        parts: Sequence[AffinePolicy],
        k_end: int,
        J_full: float,
    ) -> tuple[list[PolicyMsg], str, float]:
        """(decoded compact messages, their encodings, J of what the robot would run with them).

        Each part (segment) is encoded with its nominal states by the
        selector; J is evaluated on the timeline with the decoded parts.
        """
        from evtele.wire import Codec

        codec = self.codec if self.codec is not None else Codec()
        last = getattr(self.controller, "last_result", None)
        xs = None
        if last is not None and last.policy is new:
            xs = np.asarray(last.xs)
        segmented = self.segment_steps > 0
        chosen: list[PolicyMsg] = []
        names: list[str] = []

        def run_with(decoded_parts: Sequence[AffinePolicy]) -> float:
            trial = self.timeline.copy()
            for p in decoded_parts:
                trial.add(self._origin(k, p), p.k0, p.k0, p)
            return float(self.controller.cost_of(self._executed(trial, k, k_end, new), k, x))

        done: list = []
        for i, part in enumerate(parts):
            j = part.k0 - k
            x_ref = None if xs is None else xs[j : j + part.horizon]
            msg = policy_msg(part, origin=k if segmented else None, x_ref=x_ref)

            def J_of(m: object, i: int = i) -> float:
                dec = policy_from_wire(cast(PolicyMsg, m), self.u_min, self.u_max)
                return run_with([*done, dec, *parts[i + 1 :]])

            assert self.selector is not None  # _compact runs only with a selector
            sel = self.selector.select(msg, codec, J_of, J_full)
            sel_msg = cast(PolicyMsg, sel.msg)  # Selection.msg is the decoded PolicyMsg
            chosen.append(sel_msg)
            names.append(sel.encoding)
            done.append(policy_from_wire(sel_msg, self.u_min, self.u_max))
        J = run_with(done)
        return chosen, ",".join(dict.fromkeys(names)), J

    def _wire_size(self, part: Policy, k: int, new: Policy, origin: int | None = None) -> int:
        """Bytes ``part`` of ``new`` takes on the wire in the encoding it will be sent in
        (``auto``: as ``knots16z``, its usual pick, for the lead estimate)."""
        assert self.encoded_size is not None
        if self.selector is None or self.selector.is_full:
            return self.encoded_size(policy_msg(part, origin=origin))
        from evtele.policy_codec import make_encoding
        from evtele.wire import Codec

        last = getattr(self.controller, "last_result", None)
        x_ref = None
        if last is not None and last.policy is new:
            j = part.k0 - k
            x_ref = np.asarray(last.xs)[j : j + part.horizon]
        name = "knots16z" if self.selector.encoding == "auto" else self.selector.encoding
        codec = self.codec if self.codec is not None else Codec()
        msg = codec.preview(policy_msg(part, origin=origin, x_ref=x_ref), make_encoding(name))
        return self.encoded_size(msg)

    def _plan(self, k: int, new: Policy) -> tuple[int, list[AffinePolicy]]:
        """The first step the new policy can take effect at, and its parts to send."""
        end = new.k0 + new.horizon
        lead = 0
        if self.lead_steps is not None and self.encoded_size is not None:
            # the lead for the whole policy, then for the part from there on (shorter)
            # (a compact policy is sized as it will be sent, so it takes effect sooner)
            lead = max(0, int(self.lead_steps(k, self._wire_size(new, k, new))))
            if 0 < lead < new.horizon:
                tail = _tail(new, k + lead)
                lead = max(0, int(self.lead_steps(k, self._wire_size(tail, k, new))))
            if self.segment_steps:
                # segments go earliest first: the first must be there by k_valid, segment i
                # by k_valid + i S; the stream's lead is the worst of these
                size = self._wire_size(_tail(new, k, self.segment_steps), k, new, origin=k)
                lead = 0
                n_parts = -(-max(1, new.horizon) // self.segment_steps)
                for i in range(n_parts):
                    need = self.lead_steps(k, size * (i + 1)) - i * self.segment_steps
                    lead = max(lead, need)
                # room for the first segments to go again before they are needed: a lost
                # one would otherwise arrive after its last step (REFUSED), and the
                # operator's record would be wrong until it hears so
                lead += self.retry_margin
        k_valid = k + lead
        # the controllers' policies are affine (F, r), which _tail relies on
        whole = new if k_valid == k else _tail(new, k_valid)
        if new.horizon == 1:
            # a constant-gain policy (8) holds its one row for ever: one message
            return k_valid, [whole]  # type: ignore[list-item]
        if k_valid >= end:
            return k_valid, []
        if not self.segment_steps:
            return k_valid, [whole]  # type: ignore[list-item]
        S = self.segment_steps
        return k_valid, [_tail(new, a, S) for a in range(k_valid, end, S)]

    def _origin(self, k: int, part: Policy) -> int:
        """The origin a part decided at ``k`` is recorded under (``PolicyMsg.origin_step``):
        ``k`` for a segment, the part's own ``k0`` for a whole policy."""
        return k if self.segment_steps > 0 else int(part.k0)

    def _executed(
        self, timeline: PolicyTimeline, k: int, k_end: int, like: Policy
    ) -> Policy | None:
        """What ``timeline`` runs from step ``k`` on, as one policy."""
        if len(timeline) == 0:
            return None
        if timeline.single_from(k):
            seg = timeline.segment_at(k)
            if seg is not None:
                return seg.policy
        return TimelinePolicy(timeline, k, k_end, like.u_min, like.u_max)

    def _lead_limit(self) -> int | None:
        """Steps ahead the robot accepts a segment from, with a margin (None: no limit)."""
        limit = getattr(self.limits, "max_lead_steps", None)
        if limit is None:
            return None
        return max(1, int(limit) - 2 * self.receipt_timeout)

    def _arrival(self, k: int, msg: PolicyMsg) -> int:
        """The step by which ``msg``, sent at ``k`` behind what its channel holds, arrives."""
        if self.lead_steps is None or self.encoded_size is None:
            return k
        return k + max(0, int(self.lead_steps(k, self.encoded_size(msg))))

    def _resend_due(self, k: int, out: list[Message]) -> None:
        """Send again what has no receipt in time: the steps the robot needs next first, a
        few per step; a segment whose steps are all past only settles the record, so at
        most one of those goes per step, after the others, and they back off."""
        due = [p for p in self._pending.values() if k >= p.resend_at]
        if not due:
            return

        def past(p: _SentSegment) -> bool:
            return p.msg.horizon > 1 and p.k0 + p.msg.horizon <= k

        # in this order: segments in force or about to be, then at most one whose steps are
        # all past (its receipt settles the record, and a desync waits on it), then the
        # segments further ahead
        soon = k + self.receipt_timeout
        live = sorted((p for p in due if not past(p)), key=lambda p: p.k0)
        chosen = [p for p in live if p.k0 <= soon]
        chosen += sorted((p for p in due if past(p)), key=lambda p: p.k0)[:1]
        chosen += [p for p in live if p.k0 > soon]
        chosen = chosen[: self.max_resends_per_step]
        for sent in chosen:
            if sent.held:  # its first time on the link
                sent.held = False
                sent.resend_at = self._arrival(k, sent.msg) + self.receipt_timeout
                out.append(sent.msg)
                continue
            sent.resends += 1
            # a segment in force (or about to be) goes again every timeout, and so does one
            # whose steps are all past (the operator's record, and so its predictor, waits
            # on its receipt); one further ahead backs off, so a dead link is not flooded
            urgent = sent.k0 <= k + self.receipt_timeout or past(sent)
            backoff = 1 if urgent else min(8, 1 + sent.resends)
            sent.resend_at = k + self.receipt_timeout * backoff
            if not urgent:  # the backoff never carries it into its own steps
                sent.resend_at = min(sent.resend_at, sent.k0 - self.receipt_timeout)
            self.counters.retransmissions += 1
            out.append(sent.msg)

    # ---------------------------------------------------------- step 6
    def input_for_predictor(self, k: int) -> np.ndarray:
        return self.timeline.input(k, self.p_check.mean)

    def propagate(self, u_pred: np.ndarray) -> None:
        self.p_check = self.predictor.predict(self.p_check, u_pred)


def _tail(policy: Policy, k_from: int, steps: int | None = None) -> AffinePolicy:
    """Steps ``k_from ..`` (``steps`` of them, or to the end) of an affine ``policy``."""
    F = np.asarray(policy.F)  # type: ignore[attr-defined]
    r = np.asarray(policy.r)  # type: ignore[attr-defined]
    i = min(k_from - policy.k0, F.shape[0] - 1)  # past the horizon the last row holds
    j = F.shape[0] if steps is None else min(F.shape[0], i + steps)
    return AffinePolicy(k_from, F[i:j], r[i:j], policy.u_min, policy.u_max)
