"""A linear plant for the same nodes: ``x+ = A x + B u + v``, ``y = C x + w``.

The event-based architecture is independent of the estimation and control
algorithms (Sec. III, Remark 1). :func:`build_linear_setup` assembles the very
same :class:`~evtele.nodes.RobotNode` and :class:`~evtele.nodes.OperatorNode`
with a Kalman filter as the estimator E and a constant-gain LQR (8) as the
controller C, on a linear model such as :func:`double_integrator`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from evtele.divergence import KLDivergence
from evtele.errors import DimensionError
from evtele.estimation.belief import Gaussian
from evtele.estimation.kf import KalmanFilter
from evtele.estimation.noise import ConstantNoise
from evtele.sim.plant import Plant
from evtele.transport.link import LinkSettings
from evtele.triggers import ControlTrigger, EstimationTrigger

__all__ = ["LinearModel", "double_integrator", "build_linear_setup"]


@dataclass(eq=False)
class LinearModel:
    """Discrete linear dynamics with the interface the controller needs.

    ``A [nx, nx]``, ``B [nx, nu]``; ``u_max [nu]`` (inf = no limit).
    """

    A: np.ndarray
    B: np.ndarray
    ts_s: float
    u_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    name: str = "linear"

    def __post_init__(self) -> None:
        self.A = np.atleast_2d(np.asarray(self.A, dtype=float))
        self.B = np.atleast_2d(np.asarray(self.B, dtype=float))
        nx = self.A.shape[0]
        if self.A.shape != (nx, nx) or self.B.shape[0] != nx:
            raise DimensionError(f"A {self.A.shape} and B {self.B.shape} do not fit x+ = A x + B u")
        u_max = np.asarray(self.u_max, dtype=float)
        self.u_max = np.full(self.B.shape[1], np.inf) if u_max.size == 0 else u_max
        self.nx, self.nu = nx, self.B.shape[1]

    @property
    def u_min(self) -> np.ndarray:
        return -self.u_max

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.A @ x + self.B @ u

    def step_derivatives(self, x: np.ndarray, u: np.ndarray):
        return self.step(x, u), self.A, self.B


def double_integrator(ts_s: float = 0.01, u_max: float = np.inf) -> LinearModel:
    """Position and velocity of a unit mass pushed by a force, exactly discretised."""
    A = np.array([[1.0, ts_s], [0.0, 1.0]])
    B = np.array([[0.5 * ts_s**2], [ts_s]])
    return LinearModel(A, B, ts_s, np.array([u_max]), name="double_integrator")


def build_linear_setup(
    model: LinearModel,
    *,
    x0: np.ndarray,
    x_goal: np.ndarray,
    n_steps: int,
    replan_every: int,
    process_std: float,
    measurement_std: float,
    C: np.ndarray,
    Q_lqr: np.ndarray,
    R_lqr: np.ndarray,
    delta_est: float,
    delta_ctrl: float,
    seed: int,
    transport: str = "memory",
    link: LinkSettings | None = None,
):
    """An :class:`~evtele.sim.episode.EpisodeSetup` for KF + LQR on ``model``.

    The same robot and operator nodes as the iLQG episodes; ``link`` defaults
    to the ideal link.
    """
    from evtele.control import LQRController, QuadraticCost
    from evtele.sim.episode import EpisodeSetup, make_nodes
    from evtele.transport import create_transport
    from evtele.transport.link import make_link

    nx = model.nx
    C = np.atleast_2d(np.asarray(C, dtype=float))
    Q = np.eye(nx) * process_std**2
    R = np.eye(C.shape[0]) * measurement_std**2
    cost = QuadraticCost(Q=Q_lqr, R=R_lqr, Qf=Q_lqr, x_ref=np.asarray(x_goal, dtype=float))
    controller = LQRController(model, cost, k_end=n_steps, Q=Q_lqr, R=R_lqr)
    kf = KalmanFilter(model.A, model.B, C, Q, R)
    pred_r = KalmanFilter(model.A, model.B, C, Q, R)
    pred_o = KalmanFilter(model.A, model.B, C, Q, R)
    belief0 = Gaussian(np.asarray(x0, dtype=float), np.eye(nx) * 1e-6, 0)
    rng = np.random.default_rng(seed)
    plant = Plant(model.step, lambda x: C @ x, x0, ConstantNoise(Q), ConstantNoise(R), rng)
    tr = create_transport(transport)
    lk = make_link(link if link is not None else LinkSettings(), tr, model.ts_s)
    rn, op = make_nodes(
        lk,
        estimator=kf,
        predictor_robot=pred_r,
        predictor_operator=pred_o,
        controller=controller,
        est_trigger=EstimationTrigger(delta_est, KLDivergence()),
        ctrl_trigger=ControlTrigger(delta_ctrl),
        belief0=belief0,
        u_min=model.u_min,
        u_max=model.u_max,
    )
    return EpisodeSetup(
        plant=plant,
        robot=rn,
        operator=op,
        transport=tr,
        n_steps=n_steps,
        replan_every=replan_every,
        x_goal=np.asarray(x_goal, dtype=float),
        stage_cost=lambda k, x, u: cost.stage(k, x, u),
        terminal_cost=lambda x: cost.terminal(n_steps, x),
        ts_s=model.ts_s,
        delta_est=delta_est,
        delta_ctrl=delta_ctrl,
        meta={"seed": seed, "task": f"{model.name}-kf-lqr", "robot": model.name},
        link=lk,
    )
