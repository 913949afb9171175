"""The operator side of Fig. 3(a).

- keeps the state predictor ``p_check`` (11) and resets it on every estimate
  it receives;
- at every decision step (every replanning period) recomputes ``pi_k`` with
  the controller C from ``x_check_k`` over the remaining horizon (warm-started),
  evaluates ``d_ctrl = |J_{pi_k}(k, x_check_k) - J_{pi~}(k, x_check_k)|`` (17)
  and transmits ``pi_k`` iff ``d_ctrl >= delta_ctrl`` (16). The first decision
  always transmits (the robot has no policy yet). On sending, the operator
  adopts the policy as it was decoded on the wire, so J of the executed policy
  is computed from exactly what the robot runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evtele.estimation.base import Estimator
from evtele.estimation.belief import Gaussian
from evtele.nodes.base import NodeCounters
from evtele.nodes.convert import belief_from_msg_checked, policy_from_wire, policy_msg
from evtele.nodes.robot_node import sent_bytes
from evtele.triggers import ControlTrigger

__all__ = ["OperatorNode", "ControlDecision"]


@dataclass(frozen=True)
class ControlDecision:
    """What happened at one decision step ``k``."""

    k: int
    gamma: bool
    d_trigger: float  # |J_new - J_old| before the decision (inf at the first)
    d_after: float  # d_ctrl(pi_k, pi~_k) after the decision: what Fact 2 bounds
    J_new: float  # J_{pi_k}(k, x_check_k)
    J_exec: float  # J_{pi~_k}(k, x_check_k), the policy the robot executes
    bytes_sent: int
    iterations: int


class OperatorNode:
    """Predictor, controller C and control trigger."""

    def __init__(
        self,
        predictor: Estimator,
        controller,
        trigger: ControlTrigger,
        endpoint,
        belief0: Gaussian,
        *,
        u_min: np.ndarray,
        u_max: np.ndarray,
    ) -> None:
        self.predictor = predictor
        self.controller = controller
        self.trigger = trigger
        self.endpoint = endpoint
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.nu = self.u_min.shape[0]
        self.p_check: Gaussian = belief0
        self.policy = None  # pi~ as the robot has it (decoded)
        self.counters = NodeCounters()

    # ---------------------------------------------------------------- step 3
    def receive(self, k: int) -> bool:
        """Reset the predictor to every valid estimate that arrived (11)."""
        got = False
        for msg in self.endpoint.receive():
            b = belief_from_msg_checked(msg, self.p_check.n, k, self.counters)
            if b is not None:
                self.p_check = b
                self.counters.received += 1
                got = True
        return got

    # ---------------------------------------------------------------- step 4
    def decide(self, k: int) -> ControlDecision:
        """Replan from ``x_check_k`` and run the control trigger (16)."""
        x = np.array(self.p_check.mean)
        new = self.controller.design(k, x)
        J_new = float(self.controller.cost_of(new, k, x))
        J_old = None if self.policy is None else float(self.controller.cost_of(self.policy, k, x))
        gamma, d = self.trigger.decide(J_new, J_old)
        nbytes = 0
        if gamma:
            on_wire = self.endpoint.send(policy_msg(new))
            nbytes = sent_bytes(self.endpoint)
            self.policy = policy_from_wire(on_wire, self.u_min, self.u_max)
            J_exec = float(self.controller.cost_of(self.policy, k, x))
            # The operator adopts what it sent, so pi_k is the decoded policy.
            J_new = J_exec
            self.counters.sent += 1
            d_after = 0.0
        else:
            J_exec = float(J_old)  # type: ignore[arg-type]
            d_after = d
        last = getattr(self.controller, "last_result", None)
        iters = int(getattr(last, "iterations", 0)) if last is not None else 0
        return ControlDecision(k, gamma, d, d_after, J_new, J_exec, nbytes, iters)

    def input_for_predictor(self, k: int) -> np.ndarray:
        if self.policy is None:
            return np.zeros(self.nu)
        return self.policy(k, self.p_check.mean)

    # ---------------------------------------------------------------- step 6
    def propagate(self, u_pred: np.ndarray) -> None:
        self.p_check = self.predictor.predict(self.p_check, u_pred)
