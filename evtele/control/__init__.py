"""The controller block C of the paper's Fig. 3: costs, policies, LQR and iLQG (eqs. (4)-(10)).

Public names are re-exported here; see each module for the maths.
"""

from evtele.control.boxqp import BoxQP, BoxQPResult, kkt_residual
from evtele.control.controller import (
    Controller,
    ILQGController,
    LQRController,
    gravity_hold_policy,
)
from evtele.control.costs import Cost, QuadraticCost, StageDerivatives, paper_arm_cost
from evtele.control.dynamics import DynamicsModel, TrajectoryDynamics, trajectory_dynamics
from evtele.control.ilqg import ILQGResult, ILQGSettings, ILQGSolver, ILQGTimings, RecoveryStep
from evtele.control.lqr import dare_gain, linearize_at
from evtele.control.policies import (
    AffinePolicy,
    LQRPolicy,
    OpenLoopPolicy,
    Policy,
    PolicyStepError,
    policy_cost,
    rollout_policy,
)

__all__ = [
    "Cost",
    "QuadraticCost",
    "StageDerivatives",
    "paper_arm_cost",
    "Policy",
    "OpenLoopPolicy",
    "AffinePolicy",
    "LQRPolicy",
    "PolicyStepError",
    "policy_cost",
    "rollout_policy",
    "ILQGSettings",
    "ILQGSolver",
    "ILQGResult",
    "ILQGTimings",
    "RecoveryStep",
    "Controller",
    "ILQGController",
    "LQRController",
    "gravity_hold_policy",
    "dare_gain",
    "linearize_at",
    "BoxQP",
    "BoxQPResult",
    "kkt_residual",
    "DynamicsModel",
    "TrajectoryDynamics",
    "trajectory_dynamics",
]
