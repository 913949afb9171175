"""Reference problems of the controller, shared by its tests and ``tools/bench_control.py``.

The same problems are checked for correctness in ``tests/test_control_*.py`` and
timed in the benchmark; building them here, once, keeps the two from drifting.

- :func:`crocoddyl_problem`: a Crocoddyl shooting problem equal to ours, for
  comparing :class:`~evtele.control.ilqg.ILQGSolver` with Crocoddyl's FDDP and
  BoxFDDP solvers.
- :func:`replanning_episode`: the closed loop of the paper's Sec. IV-B without
  estimator or network (replan at a fixed period, keep the new policy only if
  the control trigger (17) fires).

Crocoddyl is a test/benchmark-only dependency (the ``test`` extra), not a
dependency of evtele: it is imported inside :func:`crocoddyl_problem`, so
importing this module or :mod:`evtele.control` does not import it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from evtele.control.controller import Controller
from evtele.control.dynamics import DynamicsModel
from evtele.control.policies import Policy

__all__ = ["crocoddyl_problem", "replanning_episode"]


def crocoddyl_problem(
    robot: Any,
    x0: np.ndarray,
    T: int,
    Q: np.ndarray,
    R: np.ndarray,
    Qf: np.ndarray,
    x_ref: np.ndarray,
    with_limits: bool,
) -> Any:
    """``crocoddyl.ShootingProblem`` with the dynamics and cost (9) of ours.

    ``robot``: a :class:`~evtele.robot.RobotModel` (its Pinocchio ``model``,
    ``ts_s``, ``nu`` and, if ``with_limits``, ``u_min``/``u_max`` are used);
    ``x0 [nx]``, horizon ``T``; the diagonal weights ``Q [nx]``, ``R [nu]``,
    ``Qf [nx]`` and goal ``x_ref [nx]`` of a
    :class:`~evtele.control.costs.QuadraticCost` with ``u_ref = 0``.

    Crocoddyl's conventions differ from ours (the paper's): its running costs
    are multiplied by ``dt`` and its quadratic activations carry a 1/2, so a
    running weight ``w`` of ours becomes ``2 w / dt`` there and a terminal
    weight ``2 w``. Semi-implicit Euler (``IntegratedActionModelEuler``) of
    ``FreeFwdDynamics`` with full actuation; ``with_limits`` puts the robot's
    torque box on the running models (for the Box solvers).
    """
    import crocoddyl  # test/benchmark-only dependency, see the module docstring

    dt, nu = robot.ts_s, robot.nu
    state = crocoddyl.StateMultibody(robot.model)
    act = crocoddyl.ActuationModelFull(state)
    run_costs = crocoddyl.CostModelSum(state, nu)
    run_costs.addCost(
        "u",
        crocoddyl.CostModelResidual(
            state,
            crocoddyl.ActivationModelWeightedQuad(2.0 * R / dt),
            crocoddyl.ResidualModelControl(state, nu),
        ),
        1.0,
    )
    if np.any(Q):
        run_costs.addCost(
            "x",
            crocoddyl.CostModelResidual(
                state,
                crocoddyl.ActivationModelWeightedQuad(2.0 * Q / dt),
                crocoddyl.ResidualModelState(state, x_ref, nu),
            ),
            1.0,
        )
    term_costs = crocoddyl.CostModelSum(state, nu)
    term_costs.addCost(
        "x",
        crocoddyl.CostModelResidual(
            state,
            crocoddyl.ActivationModelWeightedQuad(2.0 * Qf),
            crocoddyl.ResidualModelState(state, x_ref, nu),
        ),
        1.0,
    )
    running = crocoddyl.IntegratedActionModelEuler(
        crocoddyl.DifferentialActionModelFreeFwdDynamics(state, act, run_costs), dt
    )
    terminal = crocoddyl.IntegratedActionModelEuler(
        crocoddyl.DifferentialActionModelFreeFwdDynamics(state, act, term_costs), 0.0
    )
    if with_limits:
        running.u_lb = robot.u_min.copy()
        running.u_ub = robot.u_max.copy()
    return crocoddyl.ShootingProblem(x0, [running] * T, terminal)


def replanning_episode(
    robot: DynamicsModel,
    controller: Controller,
    x0: np.ndarray,
    steps: int,
    *,
    replan_every: int = 100,
    delta_ctrl: float = 1e-6,
    noise_std: float = 2e-4,
    seed: int = 0,
) -> np.ndarray:
    """Run ``steps`` steps of ``x+ = f(x, pi(k, x)) + w`` and return the final state ``[nx]``.

    Every ``replan_every`` steps the controller designs a new policy from the
    true state; it replaces the applied one when ``|J_new - J_old| >=
    delta_ctrl`` (trigger (17), both priced by ``controller.cost_of`` at the
    current step and state; the first design is always applied). ``w``:
    Gaussian process noise of standard deviation ``noise_std`` on every state,
    from ``np.random.default_rng(seed)``. The defaults are the paper's arm
    episode (2000 steps: 20 replans, two ``J_pi`` each).
    """
    rng = np.random.default_rng(seed)
    x = np.array(x0, dtype=float)
    applied: Policy | None = None
    for k in range(steps):
        if k % replan_every == 0:
            new = controller.design(k, x)
            j_new = controller.cost_of(new, k, x)
            j_old = controller.cost_of(applied, k, x) if applied is not None else np.inf
            if abs(j_new - j_old) >= delta_ctrl:
                applied = new
        assert applied is not None  # the first decision always applies (j_old = inf)
        x = robot.step(x, applied(k, x)) + rng.normal(0.0, noise_std, robot.nx)
    return x
