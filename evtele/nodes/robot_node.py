"""The robot side of Fig. 3(b).

Per step ``k`` (see :mod:`evtele.sim.episode` for the whole order):

- :meth:`RobotNode.sense` -- run the estimator E on ``y_k`` (measurement update),
  compare ``p_hat_{k|k}`` with the copy of the operator's predictor, and send
  the estimate iff ``d_est >= delta_est`` (12); on sending, both the copy and
  the robot's own estimate are set to the message as it was decoded, so that
  the robot, its copy and the operator hold the same numbers (with a float32
  wire this removes the rounding from Fact 1, which then holds exactly).
- :meth:`RobotNode.act` -- take a policy that arrived (15) and compute
  ``u_k = pi~(k, x_check_k)`` (19) or, as an option, ``pi~(k, x_hat_{k|k})`` (20).
- :meth:`RobotNode.propagate` -- time-update the estimator with the applied
  input and the predictor copy with the input the operator can compute,
  ``pi~(k, x_check_k)``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from evtele.errors import ConfigError
from evtele.estimation.base import Estimator
from evtele.estimation.belief import Gaussian
from evtele.nodes.base import NodeCounters
from evtele.nodes.convert import belief_from_msg, estimate_msg, policy_from_msg
from evtele.triggers import EstimationTrigger

__all__ = ["RobotNode", "ControlLaw", "sent_bytes"]

ControlLaw = Literal["predicted", "estimated"]


def sent_bytes(endpoint) -> int:
    """Size on the wire of the endpoint's last message (0 if it keeps no record)."""
    rec = getattr(endpoint, "last_sent", None)
    return 0 if rec is None else int(rec.payload_bytes)


class RobotNode:
    """Estimator, predictor copy, estimation trigger and policy execution.

    ``estimator`` is the robot's filter E (it may know noise the operator does
    not); ``predictor`` is the operator's predictor model, of which the robot
    keeps an exact copy. ``endpoint`` is this node's side of a transport.
    """

    def __init__(
        self,
        estimator: Estimator,
        predictor: Estimator,
        trigger: EstimationTrigger,
        endpoint,
        belief0: Gaussian,
        *,
        u_min: np.ndarray,
        u_max: np.ndarray,
        control_law: ControlLaw = "predicted",
    ) -> None:
        if control_law not in ("predicted", "estimated"):
            raise ConfigError(
                f"control_law={control_law!r}: use 'predicted' (19) or 'estimated' (20)"
            )
        self.estimator = estimator
        self.predictor = predictor
        self.trigger = trigger
        self.endpoint = endpoint
        self.control_law = control_law
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.nu = self.u_min.shape[0]
        self.p_hat: Gaussian = belief0  # p_hat_{k|k-1} before sense(), p_hat_{k|k} after
        self.p_check: Gaussian = belief0  # copy of the operator's predictor
        self.policy = None  # pi~, the policy in use (15)
        self.counters = NodeCounters()
        self.last_msg_bytes = 0

    # ---------------------------------------------------------------- step 2
    def sense(self, k: int, y: np.ndarray) -> tuple[bool, float]:
        """EKF update with ``y_k`` and the estimation trigger (12).

        Returns ``(gamma_est, d_est_trigger)``.
        """
        self.p_hat = self.estimator.update(self.p_hat, y)
        gamma, d = self.trigger.decide(self.p_hat, self.p_check)
        self.last_msg_bytes = 0
        if gamma:
            on_wire = self.endpoint.send(estimate_msg(self.p_hat))
            self.last_msg_bytes = sent_bytes(self.endpoint)
            decoded = belief_from_msg(on_wire, self.p_hat.n)
            self.p_hat = decoded
            self.p_check = decoded
            self.counters.sent += 1
        return gamma, d

    # ---------------------------------------------------------------- step 5
    def receive(self, k: int) -> bool:
        """Take the newest valid policy that arrived; returns whether one did."""
        got = False
        for msg in self.endpoint.receive():
            pol = policy_from_msg(
                msg, self.p_hat.n, self.nu, self.u_min, self.u_max, k, self.counters
            )
            if pol is not None:
                self.policy = pol
                self.counters.received += 1
                got = True
        return got

    def input_for_predictor(self, k: int) -> np.ndarray:
        """``pi~(k, x_check_k)``: the input that the operator can compute too (19)."""
        if self.policy is None:
            return np.zeros(self.nu)
        return self.policy(k, self.p_check.mean)

    def act(self, k: int) -> np.ndarray:
        """The input ``u_k`` applied to the plant, by law (19) or (20)."""
        if self.control_law == "estimated" and self.policy is not None:
            return self.policy(k, self.p_hat.mean)
        return self.input_for_predictor(k)

    # ---------------------------------------------------------------- step 6
    def propagate(self, u_applied: np.ndarray, u_pred: np.ndarray) -> None:
        self.p_hat = self.estimator.predict(self.p_hat, u_applied)
        self.p_check = self.predictor.predict(self.p_check, u_pred)
