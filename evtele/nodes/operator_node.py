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

A policy takes effect ``lead_steps(bytes)`` steps after the decision (0 on an
ideal link), when the link should have delivered it; it is sent from that
step on only, and ``J`` of both candidates is evaluated on what the robot
will actually run from ``k``: the old policy until the switch, the new one
after. On sending, the operator adopts the policy as it will be decoded, so
J of the executed policy is computed from exactly what the robot runs.

A policy without a receipt ``receipt_timeout`` steps after it should have
taken effect is sent again; a receipt that says the policy took effect late,
or was refused, makes the operator correct its timeline and rebuild the
predictor: a desync, found by the node itself, counted with its length.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from evtele.control.policies import AffinePolicy, Policy
from evtele.estimation.base import Estimator
from evtele.estimation.belief import Gaussian
from evtele.nodes.base import DesyncEvent, NodeCounters, identity_wire
from evtele.nodes.convert import belief_from_msg_checked, policy_from_wire, policy_msg
from evtele.nodes.timeline import PolicyTimeline, SwitchedPolicy, repropagate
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


@dataclass(frozen=True)
class OperatorStep:
    """What :meth:`OperatorNode.step` did at step ``k``."""

    outbox: tuple[Message, ...]
    decision: ControlDecision | None
    p_check: Gaussian  # the predictor at step k after steps 3-4 (what Fact 1 is about)
    u_pred: np.ndarray  # the input it was propagated with (step 6)
    adopted: int  # estimates adopted this step


@dataclass
class _SentPolicy:
    msg: PolicyMsg
    k0: int
    sent_at: int
    resend_at: int
    resends: int = 0


@dataclass
class _Pending:
    policies: dict[int, _SentPolicy] = field(default_factory=dict)


class OperatorNode:
    """Predictor, controller C and control trigger.

    ``encoded_size`` gives the bytes a message takes on the wire (for the
    lead time); ``lead_steps(k, nbytes)`` how many steps after the decision
    at ``k`` a policy of that size can take effect (0: at once, an ideal link).
    """

    def __init__(
        self,
        predictor: Estimator,
        controller,
        trigger: ControlTrigger,
        belief0: Gaussian,
        *,
        u_min: np.ndarray,
        u_max: np.ndarray,
        wire_image: Callable[[Message], Message] = identity_wire,
        encoded_size: Callable[[Message], int] | None = None,
        lead_steps: Callable[[int, int], int] | None = None,
        receipt_timeout: int = 50,
    ) -> None:
        self.predictor = predictor
        self.controller = controller
        self.trigger = trigger
        self.wire_image = wire_image
        self.encoded_size = encoded_size
        self.lead_steps = lead_steps
        self.receipt_timeout = max(1, int(receipt_timeout))
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.nu = self.u_min.shape[0]
        self.p_check: Gaussian = belief0
        self._base: Gaussian = belief0  # the newest estimate adopted (or the prior)
        self._adopted_step = -1  # its step (-1: none yet)
        self.timeline = PolicyTimeline(self.nu)  # when each policy took effect, as known
        self.counters = NodeCounters()
        self.desync_events: list[DesyncEvent] = []
        self._pending = _Pending()

    # ------------------------------------------------------------ state
    @property
    def policy(self) -> Policy | None:
        """The newest policy sent, as the robot decodes it."""
        last = self.timeline.last
        return None if last is None else last.policy

    def policy_in_flight(self, k: int) -> bool:
        """A policy that should be in force at ``k`` has no receipt yet."""
        return any(p.k0 <= k for p in self._pending.policies.values())

    # ------------------------------------------------------------- step
    def step(self, k: int, inbox: Sequence[Message] = (), *, decide: bool = False) -> OperatorStep:
        """Steps 3, 4 (if ``decide``) and 6 of step ``k``."""
        out: list[Message] = []
        adopted = self.receive(k, inbox, out)
        decision = self.decide(k, out) if decide else None
        self._resend_due(k, out)
        p_check = self.p_check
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
            b = belief_from_msg_checked(msg, self.p_check.n, k, self.counters)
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
        self.p_check = repropagate(self.predictor, best, k, self.timeline)
        self.counters.received += 1
        digest = belief_digest(self.p_check.mean, self.p_check.cov)
        out.append(ReceiptMsg(MsgType.ESTIMATE, best.k, k, ReceiptStatus.ADOPTED, digest))
        return 1

    def _on_policy_receipt(self, k: int, msg: ReceiptMsg) -> None:
        sent = self._pending.policies.pop(int(msg.step), None)
        if sent is None:
            self.counters.reject("unexpected_receipt")
            return
        self.counters.receipts += 1
        if msg.status == ReceiptStatus.ADOPTED and msg.at == sent.k0:
            return
        k_sw = None if msg.status == ReceiptStatus.REFUSED else int(msg.at)
        changed = self.timeline.correct(sent.k0, k_sw)
        if changed is None:
            return
        # The operator's predictor assumed the policy from k0 on: a desync it found itself.
        self.counters.desyncs_detected += 1
        self.desync_events.append(DesyncEvent("operator", sent.k0, k))
        self.p_check = repropagate(self.predictor, self._base, k, self.timeline)

    # ---------------------------------------------------------- step 4
    def decide(self, k: int, out: list[Message]) -> ControlDecision:
        """Replan from ``x_check_k`` and run the control trigger (16)."""
        x = np.array(self.p_check.mean)
        new = self.controller.design(k, x)
        lead = 0
        if self.lead_steps is not None and self.encoded_size is not None:
            # the lead for the whole policy, then for the part from there on (shorter)
            lead = max(0, int(self.lead_steps(k, self.encoded_size(policy_msg(new)))))
            if 0 < lead < new.horizon:
                tail = policy_msg(_tail(new, k + lead))
                lead = max(0, int(self.lead_steps(k, self.encoded_size(tail))))
        last = self.timeline.last
        k_valid = k + lead
        if last is not None and k_valid <= last.k_sw:
            k_valid = last.k_sw + 1  # switches stay in order
        old = self._executed_from(k)
        J_old = None if old is None else float(self.controller.cost_of(old, k, x))
        candidate = new if k_valid == k else SwitchedPolicy(old, new, k_valid, k)
        J_new = float(self.controller.cost_of(candidate, k, x))
        gamma, d = self.trigger.decide(J_new, J_old)
        end = new.k0 + new.horizon
        if gamma and k_valid >= end:
            gamma = False  # it could only take effect after the horizon
        nbytes = 0
        if gamma:
            to_send = new if k_valid == k else _tail(new, k_valid)
            msg = self.wire_image(policy_msg(to_send))
            assert isinstance(msg, PolicyMsg)
            nbytes = self.encoded_size(msg) if self.encoded_size is not None else 0
            decoded = policy_from_wire(msg, self.u_min, self.u_max)
            self.timeline.add(k_valid, k_valid, decoded)
            self._pending.policies[k_valid] = _SentPolicy(
                msg, k_valid, k, k_valid + self.receipt_timeout
            )
            executed = self._executed_from(k)
            assert executed is not None
            # The operator adopts what it sent, so pi_k is the decoded policy.
            J_exec = float(self.controller.cost_of(executed, k, x))
            J_new = J_exec
            self.counters.sent += 1
            out.append(msg)
            d_after = 0.0
        else:
            J_exec = float(J_old) if J_old is not None else float("nan")
            d_after = d
        last_res = getattr(self.controller, "last_result", None)
        iters = int(getattr(last_res, "iterations", 0)) if last_res is not None else 0
        kv = k_valid if gamma else -1
        return ControlDecision(k, gamma, d, d_after, J_new, J_exec, nbytes, iters, kv)

    def _executed_from(self, k: int) -> Policy | None:
        """What the robot will run from step ``k`` on, as far as the operator knows."""
        now = self.timeline.policy_at(k)
        result: Policy | None = now
        for sw in self.timeline.switches:
            if sw.k_sw > k:
                result = SwitchedPolicy(result, sw.policy, sw.k_sw, k)
        return result

    def _resend_due(self, k: int, out: list[Message]) -> None:
        for sent in self._pending.policies.values():
            if k >= sent.resend_at:
                sent.resends += 1
                sent.resend_at = k + self.receipt_timeout
                self.counters.retransmissions += 1
                self.counters.sent += 1
                out.append(sent.msg)

    # ---------------------------------------------------------- step 6
    def input_for_predictor(self, k: int) -> np.ndarray:
        return self.timeline.input(k, self.p_check.mean)

    def propagate(self, u_pred: np.ndarray) -> None:
        self.p_check = self.predictor.predict(self.p_check, u_pred)


def _tail(policy: Policy, k_from: int) -> AffinePolicy:
    """The steps ``k_from ..`` of an affine ``policy`` as a policy of its own."""
    F = np.asarray(policy.F)  # type: ignore[attr-defined]
    r = np.asarray(policy.r)  # type: ignore[attr-defined]
    i = min(k_from - policy.k0, F.shape[0] - 1)  # past the horizon the last row holds
    return AffinePolicy(k_from, F[i:], r[i:], policy.u_min, policy.u_max)
