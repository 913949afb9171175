"""One closed-loop episode of the event-based architecture (Fig. 3).

Order of events within one step ``k`` (the same in the code below, the README
and the tests). Each node carries its own part in one step method; the
simulator hands them what the link delivered and gives the link what they
return:

1. The plant gives ``y_k``.
2. The robot (:meth:`RobotNode.sense`, at ``k Ts``) runs its EKF measurement
   update and the estimation trigger (12), and sends ``p_hat_{k|k}`` if
   triggered.
3. The operator (:meth:`OperatorNode.step`, at ``k Ts + Ts/3``) takes what
   arrived: its predictor ``p_check_k`` is reset to a received estimate (11),
   re-propagated to ``k`` if it is late, and a receipt goes back.
4. If ``k`` is a decision step (every replanning period, starting at 0), the
   operator replans from ``x_check_k``, runs the control trigger (16)-(17), and
   sends the policy if triggered (valid from the step it can arrive by).
5. The robot (:meth:`RobotNode.act`, at ``k Ts + 2Ts/3``) takes what arrived
   (policies (15), receipts) and applies ``u_k`` by (19) (or (20)).
6. Both predictors -- the operator's and the robot's copies -- propagate with
   the input the operator can compute itself, ``u = pi~(k, x_check_k)``; the
   robot's EKF propagates with the applied input; the plant moves on.

The link (:mod:`evtele.transport.link`) decides when what a node sent is
delivered: the ideal link before the next phase, as the paper assumes; the
timed link after its bus time, latency and jitter, or never.

Facts 1 and 2 are checked on every step from what the nodes hold. On a real
link Fact 1 is checked on the operator's actual predictor at every *settled*
step: no estimate in flight, no policy without its receipt past its first
step, no desync found by a node. The operator's predictor is compared with
the robot's copy at every settled step too: a difference there is a desync
the nodes did not find. An episode that violates either says so on stderr
and in summary.json.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evtele._linalg import equal_vectors
from evtele.divergence import make_divergence
from evtele.errors import EvteleError
from evtele.estimation.belief import Gaussian
from evtele.estimation.ekf import ExtendedKalmanFilter
from evtele.estimation.noise import ConstantNoise, PiecewiseNoise
from evtele.nodes.operator_node import OperatorNode
from evtele.nodes.robot_node import RobotNode
from evtele.robot import EndEffectorPositionMeasurement, JointPositionMeasurement
from evtele.sim.plant import Plant
from evtele.sim.task import Task
from evtele.transport.link import PHASES, Link, LinkSettings, make_link
from evtele.triggers import ControlTrigger, EstimationTrigger
from evtele.wire import EstimateMsg

__all__ = [
    "EpisodeSetup",
    "EpisodeResult",
    "run_closed_loop",
    "build_setup",
    "run_episode",
    "write_episode",
    "atomic_write_bytes",
    "package_versions",
    "GUARANTEE_VIOLATED_EXIT",
]

#: On a timed link, the robot closes the last this many seconds of the episode on its own
#: estimate, law (20) (PROTOCOL.md section 17): a drift of its copy that no event corrects
#: in time, or a replan that the trigger skipped, is not carried to the goal.
FINAL_FEEDBACK_S = 2.0

#: Exit code of ``evtele run`` when Fact 1 (at settled steps), Fact 2 or the
#: agreement of the predictors was violated.
GUARANTEE_VIOLATED_EXIT = 3

StepCallback = Callable[[int, np.ndarray, Gaussian, Gaussian, bool, bool], None]


@dataclass
class EpisodeSetup:
    """Everything a closed-loop episode needs, already assembled."""

    plant: Plant
    robot: RobotNode
    operator: OperatorNode
    transport: Any
    n_steps: int
    replan_every: int
    x_goal: np.ndarray
    stage_cost: Callable[[int, np.ndarray, np.ndarray], float]
    terminal_cost: Callable[[np.ndarray], float]
    ts_s: float
    delta_est: float
    delta_ctrl: float
    meta: dict = field(default_factory=dict)
    link: Link | None = None  # None: the ideal link over ``transport``
    joint_limits: tuple[np.ndarray, np.ndarray] | None = None  # (q_min, q_max) [nq], +-inf: none
    security: Any = None  # evtele.security.session.LinkSecurity of an authenticated run


@dataclass
class EpisodeResult:
    arrays: dict[str, np.ndarray]
    summary: dict[str, Any]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _same_input(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal(a, b)`` for the two nodes' predictor inputs (compiled for float64
    vectors: asked every step)."""
    if (
        type(a) is np.ndarray
        and type(b) is np.ndarray
        and a.dtype == b.dtype == np.float64
        and a.ndim == 1
        and a.shape == b.shape
    ):
        return bool(equal_vectors(a, b))
    return bool(np.array_equal(a, b))


def _est_bytes(link: Link, msgs) -> int:
    return sum(link.transport.wire_size(m) for m in msgs if isinstance(m, EstimateMsg))


def run_closed_loop(setup: EpisodeSetup, on_step: StepCallback | None = None) -> EpisodeResult:
    """Run the episode step by step in the documented order; log and check."""
    t0 = time.perf_counter()
    K, plant, rn, op = setup.n_steps, setup.plant, setup.robot, setup.operator
    link = (
        setup.link
        if setup.link is not None
        else make_link(LinkSettings(), setup.transport, setup.ts_s)
    )
    ts = setup.ts_s
    nx = rn.p_hat.n
    nu = rn.nu
    ctrl_steps = np.arange(0, K, setup.replan_every, dtype=np.int64)
    C = len(ctrl_steps)
    A: dict[str, np.ndarray] = {
        "t": np.arange(K) * setup.ts_s,
        "x_true": np.empty((K + 1, nx)),
        "x_hat": np.empty((K, nx)),
        "P_hat": np.empty((K, nx, nx)),
        "x_check": np.empty((K, nx)),
        "P_check": np.empty((K, nx, nx)),
        "u": np.empty((K, nu)),
        "gamma_est": np.zeros(K, dtype=np.int8),
        "d_est_trigger": np.empty(K),
        "d_est": np.empty(K),
        "bytes_est_msg": np.zeros(K, dtype=np.int64),
        "ctrl_steps": ctrl_steps,
        "gamma_ctrl": np.zeros(C, dtype=np.int8),
        "d_ctrl_trigger": np.empty(C),
        "d_ctrl": np.empty(C),
        "J_exec": np.empty(C),
        "J_new": np.empty(C),
        "ilqg_iterations": np.zeros(C, dtype=np.int64),
        "replan_failed": np.zeros(C, dtype=np.int8),
        "bytes_ctrl_msg": np.zeros(C, dtype=np.int64),
        "policy_encoding": np.full(C, "", dtype="<U24"),
        "x_goal": np.asarray(setup.x_goal, dtype=float),
        "ts_s": np.asarray(setup.ts_s),
        "k_valid_ctrl": np.full(C, -1, dtype=np.int64),
        "in_flight_est": np.zeros(K, dtype=np.int8),
        "in_flight_ctrl": np.zeros(K, dtype=np.int8),
        "retransmit_est": np.zeros(K, dtype=np.int8),
        "predictors_differ": np.zeros(K, dtype=np.int8),
        "watchdog": np.zeros(K, dtype=np.int8),
    }
    y0 = None
    realized = 0.0
    divergence = rn.trigger.divergence
    # its decide() is divergence(p_hat, p_check): d_est may reuse the value it compared
    plain_trigger = type(rn.trigger) is EstimationTrigger
    c = 0
    A["x_true"][0] = plant.x
    for k in range(K):
        t_k = k * ts
        # 1. the plant gives y_k
        y = plant.measure(k)
        if y0 is None:
            y0 = y
            A["y"] = np.empty((K, y.shape[0]))
        A["y"][k] = y
        # 2. robot: EKF update and estimation trigger (12)
        flight_before = rn.estimate_in_flight
        sensed = rn.sense(k, y, link.collect("robot", t_k + PHASES[0] * ts))
        # what the trigger compared (sense() changes neither once it has decided not to send)
        p_hat_trig, p_check_trig = rn.p_hat, rn.p_check
        link.submit("robot", sensed.outbox, t_k + PHASES[0] * ts)
        # 3.-4. operator: estimates (11), receipts, and at a decision step (16)-(17)
        decide = c < C and ctrl_steps[c] == k
        t_op = t_k + PHASES[1] * ts
        ost = op.step(k, link.collect("operator", t_op), decide=decide)
        link.submit("operator", ost.outbox, t_op)
        ctrl_sent = False
        if ost.decision is not None:
            dec = ost.decision
            A["gamma_ctrl"][c] = dec.gamma
            A["d_ctrl_trigger"][c] = dec.d_trigger
            A["d_ctrl"][c] = dec.d_after
            A["J_exec"][c] = dec.J_exec
            A["J_new"][c] = dec.J_new
            A["ilqg_iterations"][c] = dec.iterations
            A["replan_failed"][c] = dec.replan_failed
            A["bytes_ctrl_msg"][c] = dec.bytes_sent
            A["k_valid_ctrl"][c] = dec.k_valid
            A["policy_encoding"][c] = dec.encoding
            ctrl_sent = dec.gamma
            c += 1
        # 5. robot: take policies (15) and receipts, compute u_k (19)/(20)
        t_act = t_k + PHASES[2] * ts
        link.submit("robot", rn.receive(k, link.collect("robot", t_act)), t_act)
        u = rn.applied_input(k)
        A["watchdog"][k] = rn.watchdog_reason is not None
        # log the beliefs after this step's decisions
        p_check_op = ost.p_check
        A["x_hat"][k] = rn.p_hat.mean
        A["P_hat"][k] = rn.p_hat.cov
        A["x_check"][k] = p_check_op.mean
        A["P_check"][k] = p_check_op.cov
        A["gamma_est"][k] = sensed.gamma
        A["retransmit_est"][k] = sensed.retransmission
        A["d_est_trigger"][k] = sensed.d_trigger
        A["bytes_est_msg"][k] = _est_bytes(link, sensed.outbox)
        A["in_flight_est"][k] = flight_before or rn.estimate_in_flight
        A["in_flight_ctrl"][k] = op.policy_in_flight(k)
        u_pred = rn.input_for_predictor(k)
        same_pred = p_check_op.same_as(rn.p_check)
        differ = not same_pred or not _same_input(ost.u_pred, u_pred)
        A["predictors_differ"][k] = differ
        if (
            not sensed.gamma
            and same_pred
            and rn.p_hat is p_hat_trig
            and rn.p_check is p_check_trig
            and plain_trigger
        ):
            # the trigger's own divergence of these very numbers (same function, same bits)
            A["d_est"][k] = sensed.d_trigger
        else:
            A["d_est"][k] = divergence(rn.p_hat, p_check_op)
        A["u"][k] = u
        if on_step is not None:
            on_step(k, plant.x, rn.p_hat, p_check_op, bool(sensed.gamma), bool(ctrl_sent))
        realized += float(setup.stage_cost(k, plant.x, u))
        # 6. propagate the copies with pi~(k, x_check_k); the EKF with u_k
        rn.propagate(u)
        A["x_true"][k + 1] = plant.advance(k, u)
    realized += float(setup.terminal_cost(plant.x))
    rn.close_events(K)
    _link_arrays(A, link, ts)
    A["desync"] = _desync_mask(K, rn.desync_events + op.desync_events)
    wall = time.perf_counter() - t0
    summary = _summarize(setup, A, realized, wall, link)
    for v in A.values():
        _readonly(v)
    return EpisodeResult(A, summary)


_KIND_CODE = {"estimate": 0, "policy": 1, "receipt": 2}


def _link_arrays(A: dict[str, np.ndarray], link: Link, ts: float) -> None:
    """Per message: kind, sender, send and delivery step (-1: lost), bytes, bus time."""
    L = link.log
    A["msg_kind"] = np.array([_KIND_CODE.get(k, 3) for k in L.kind], dtype=np.int8)
    A["msg_from_robot"] = np.array([s == "robot" for s in L.side], dtype=np.int8)
    sent = np.asarray(L.sent_s, dtype=float)
    dlv = np.asarray(L.delivered_s, dtype=float)
    A["msg_sent_step"] = np.floor(sent / ts + 1e-9).astype(np.int64)
    A["msg_delivered_step"] = np.where(
        np.isnan(dlv), -1, np.floor(np.nan_to_num(dlv) / ts + 1e-9)
    ).astype(np.int64)
    A["msg_latency_s"] = dlv - sent
    A["msg_bytes"] = np.asarray(L.nbytes, dtype=np.int64)
    A["msg_bus_time_s"] = np.asarray(L.bus_time_s, dtype=float)


def _desync_mask(K: int, events) -> np.ndarray:
    mask = np.zeros(K, dtype=np.int8)
    for ev in events:
        mask[max(0, ev.start) : min(K, max(ev.end, ev.start + 1))] = 1
    return mask


def _summarize(setup: EpisodeSetup, A, realized: float, wall: float, link: Link) -> dict:
    K = setup.n_steps
    d_est, d_ctrl = A["d_est"], A["d_ctrl"]
    settled = (A["in_flight_est"] == 0) & (A["in_flight_ctrl"] == 0) & (A["desync"] == 0)
    fact1 = bool(np.all(d_est <= setup.delta_est))
    fact1_settled = bool(np.all(d_est[settled] <= setup.delta_est))
    fact2 = bool(np.all(d_ctrl <= setup.delta_ctrl))
    unsettled = ~settled
    undetected = int(np.count_nonzero(A["predictors_differ"].astype(bool) & settled))
    n_est = int(A["gamma_est"].sum())
    n_ctrl = int(A["gamma_ctrl"].sum())
    x_goal = A["x_goal"]
    err = float(np.linalg.norm(A["x_true"][K] - x_goal))
    rn, op = setup.robot, setup.operator
    events = rn.desync_events + op.desync_events
    s: dict[str, Any] = {
        "R_est": n_est / K,
        "P_est": float(d_est.mean()),
        "R_ctrl": n_ctrl / max(1, len(A["ctrl_steps"])),
        "P_ctrl": float(d_ctrl.mean()) if len(d_ctrl) else 0.0,
        "max_d_est": float(d_est.max()),
        "max_d_ctrl": float(d_ctrl.max()) if len(d_ctrl) else 0.0,
        "fact1_ok": fact1,
        "fact1_settled_ok": fact1_settled,
        "max_d_est_in_flight": float(d_est[unsettled].max()) if unsettled.any() else 0.0,
        "settled_steps": int(settled.sum()),
        "fact2_ok": fact2,
        "predictors_agree": undetected == 0,
        "predictor_mismatches": undetected,
        "final_error": err,
        "start_goal_distance": float(np.linalg.norm(A["x_true"][0] - x_goal)),
        "realized_cost": realized,
        "n_est": n_est,
        "n_ctrl": n_ctrl,
        "n_steps": K,
        "n_decisions": int(len(A["ctrl_steps"])),
        "bytes_est": int(A["bytes_est_msg"].sum()),
        "bytes_ctrl": int(A["bytes_ctrl_msg"].sum()),
        "wall_time_s": wall,
        "delta_est": setup.delta_est,
        "delta_ctrl": setup.delta_ctrl,
        "ilqg_iterations_total": int(A["ilqg_iterations"].sum()),
        "retransmissions": int(rn.counters.retransmissions + op.counters.retransmissions),
        "retransmissions_est": int(rn.counters.retransmissions),
        "retransmissions_ctrl": int(op.counters.retransmissions),
        "late_policies": int(rn.counters.late_policies),
        "expired_policies": int(rn.counters.expired_policies),  # arrived after their last step
        "desync_events": len(events),
        "desync_steps": int(sum(ev.steps for ev in events)),
        "desync_max_steps": int(max((ev.steps for ev in events), default=0)),
        "desync_unresolved": int(sum(not ev.resolved for ev in events)),
        "steps_in_flight_est": int(A["in_flight_est"].sum()),
        "replan_failed": int(A["replan_failed"].sum()),
        # issue 11: sent (retransmissions included) and accepted by the receiver
        "accepted_est": int(op.counters.received),
        "accepted_ctrl": int(rn.counters.received),
        "sent_est": int(rn.counters.sent),  # estimates sent, retransmissions included
        "sent_ctrl": int(op.counters.sent),  # policies sent, retransmissions included
        "watchdog_steps": int(A["watchdog"].sum()),
        "policy_encodings_sent": _count(A["policy_encoding"][A["gamma_ctrl"] == 1]),
        "policies_sent": _policies_sent(A, link),
    }
    if setup.joint_limits is not None:
        from evtele.control.limits import joint_limit_violation

        s.update(joint_limit_violation(A["x_true"], *setup.joint_limits))
    s.update(setup.meta)
    s.update(link.stats(K * setup.ts_s))
    rejected_nodes = {
        "robot": dict(setup.robot.counters.rejected),
        "operator": dict(setup.operator.counters.rejected),
    }
    tstats: dict[str, Any] = {}
    if hasattr(setup.transport, "stats"):
        tstats = dict(setup.transport.stats(episode_duration_s=K * setup.ts_s))
    s.update(tstats)
    node_rej = setup.robot.counters.n_rejected + setup.operator.counters.n_rejected
    s["rejected"] = int(tstats.get("rejected", 0)) + node_rej
    s["rejected_by_node"] = rejected_nodes
    if s["link"] == "timed":
        # the bus as the link model ran it (the transport only moved what was delivered)
        s["bus_load"] = s["link_bus_load"]
    if not (fact1_settled and fact2) or undetected:
        msg = (
            f"evtele: FACT VIOLATION in episode seed={s.get('seed')} task={s.get('task')}: "
            f"fact1_ok={fact1_settled} at settled steps "
            f"(max d_est {float(d_est[settled].max()) if settled.any() else 0.0:.3g} "
            f"vs delta_est {setup.delta_est}), fact2_ok={fact2} "
            f"(max d_ctrl {s['max_d_ctrl']:.3g} vs delta_ctrl {setup.delta_ctrl}), "
            f"predictor mismatches at settled steps={undetected}"
        )
        print(msg, file=sys.stderr)
        s["violation"] = msg
    return s


def _count(names: np.ndarray) -> dict[str, int]:
    out: dict[str, int] = {}
    for n in names.tolist():
        out[n] = out.get(n, 0) + 1
    return dict(sorted(out.items()))


def _policies_sent(A, link: Link) -> list[dict[str, Any]]:
    """Each policy sent: its decision step, bytes, modelled bus time (acks included), encoding."""
    model = link.transport.link_model
    return [
        {
            "k": int(A["ctrl_steps"][c]),
            "bytes": int(A["bytes_ctrl_msg"][c]),
            "bus_time_s": float(model.cost(int(A["bytes_ctrl_msg"][c])).bus_time_s),
            "encoding": str(A["policy_encoding"][c]),
        }
        for c in np.flatnonzero(A["gamma_ctrl"])
    ]


# ---------------------------------------------------------------- from a task
def _diag(std) -> np.ndarray:
    return np.diag(np.square(np.asarray(std, dtype=float)))


def build_setup(
    task: Task,
    seed: int,
    *,
    transport: str = "memory",
    transport_options: dict | None = None,
    link: LinkSettings | None = None,
    key_file: str | Path | None = None,
    state_dir: str | Path | None = None,
    security_sides: tuple[str, ...] = ("robot", "operator"),
) -> EpisodeSetup:
    """Assemble plant, nodes, controller, transport and link for ``task``.

    ``link`` defaults to the task's ``[link]`` section; without one, the
    memory transport is ideal and the CAN transport timed. ``key_file``
    (default: the task's ``[security] key_file``) authenticates every message
    (:mod:`evtele.security`); its freshness state lives in ``state_dir``
    (default ``<key_file>.state``). The setup's ``security`` must be closed
    (:func:`run_episode` does). ``security_sides``: the sides whose freshness
    this setup opens (a live node's setup, which only plans with the
    authenticated sizes, opens none).
    """
    from evtele.control import ILQGController, ILQGSettings, QuadraticCost
    from evtele.control.limits import position_limits, with_joint_limits
    from evtele.policy_codec import PolicySelector
    from evtele.transport import create_transport

    robot = task.load_robot()
    K = task.n_steps
    nx = robot.nx
    steps = lambda s: int(round(s / task.ts_s))  # noqa: E731
    Q_nom = _diag(task.process_std)
    windows_true = [(steps(w.start_s), steps(w.end_s), w.scale) for w in task.noise_windows]
    windows_known = [
        (steps(w.start_s), steps(w.end_s), w.scale) for w in task.noise_windows if w.robot_knows
    ]
    Q_true = PiecewiseNoise(Q_nom, windows_true)
    Q_robot = PiecewiseNoise(Q_nom, windows_known)
    Q_pred = ConstantNoise(Q_nom)
    R = ConstantNoise(_diag(task.measurement_std))
    meas = (
        JointPositionMeasurement(robot)
        if task.measurement == "joint_positions"
        else EndEffectorPositionMeasurement(robot)
    )
    x0 = np.asarray(task.x0, dtype=float)
    x_goal = np.asarray(task.x_goal, dtype=float)
    belief0 = Gaussian(x0, _diag(task.initial_std), 0)
    rng = np.random.default_rng(seed)
    # the true system may have friction the models do not (task [friction])
    plant = Plant(task.plant_robot(robot).step, meas.h, x0, Q_true, R, rng)
    estimator = ExtendedKalmanFilter(robot, meas, Q_robot, R)
    predictor_r = ExtendedKalmanFilter(robot, None, Q_pred)
    predictor_o = ExtendedKalmanFilter(robot, None, Q_pred)
    cost = QuadraticCost(
        Q=np.zeros(nx) if task.state_weights is None else np.asarray(task.state_weights),
        R=np.asarray(task.control_weight),
        Qf=np.asarray(task.terminal_weights),
        x_ref=x_goal,
    )
    settings = ILQGSettings(**_solver_settings(task.solver))
    # First guess of the first solve: the torque that holds the start pose
    # against gravity (zero for the paper's horizontal arm). From zero torque,
    # a robot under gravity falls out of its workspace within the horizon.
    u_hold = np.clip(robot.gravity_torque(x0[: robot.nq]), robot.u_min, robot.u_max)
    # The planner also keeps clear of the URDF's position limits (a penalty
    # that is zero away from them); the realised cost stays the task's.
    controller = ILQGController(
        robot,
        with_joint_limits(cost, robot),
        k_end=K,
        settings=settings,
        us_init=np.tile(u_hold, (K, 1)),
    )
    opts = dict(transport_options or {})
    opts.setdefault("float_format", task.float_format)
    link_settings = link if link is not None else _default_link(task, transport)
    key = key_file if key_file is not None else task.security.get("key_file")
    security = None
    if key:
        from evtele.security.session import LinkSecurity

        security = LinkSecurity.from_key_file(key, state_dir=state_dir, sides=security_sides)
    try:
        tr = create_transport(transport, **opts)
    except Exception:
        if security is not None:
            security.close()
        raise
    try:
        tr.set_security(security)
        lk = make_link(link_settings, tr, task.ts_s)
    except Exception:
        tr.close()
        if security is not None:
            security.close()
        raise
    rn, op = make_nodes(
        lk,
        estimator=estimator,
        predictor_robot=predictor_r,
        predictor_operator=predictor_o,
        controller=controller,
        est_trigger=EstimationTrigger(task.delta_est, make_divergence(task.divergence)),
        ctrl_trigger=ControlTrigger(task.delta_ctrl),
        belief0=belief0,
        u_min=robot.u_min,
        u_max=robot.u_max,
        control_law=task.control_law,
        robot_model=robot,
        security_options=task.security,
        policy_selector=PolicySelector(task.policy_encoding, task.policy_tolerance),
    )
    op.j_pi = task.j_pi
    return EpisodeSetup(
        plant=plant,
        robot=rn,
        operator=op,
        transport=tr,
        n_steps=K,
        replan_every=task.replan_every,
        x_goal=x_goal,
        stage_cost=lambda k, x, u: cost.stage(k, x, u),
        terminal_cost=lambda x: cost.terminal(K, x),
        ts_s=task.ts_s,
        delta_est=task.delta_est,
        delta_ctrl=task.delta_ctrl,
        link=lk,
        joint_limits=position_limits(robot),
        security=security,
        meta={
            "seed": int(seed),
            "replan_period_s": task.replan_period_s,
            "authenticated": security is not None,
            "link_latency_s": link_settings.latency_s,
            "link_jitter_s": link_settings.jitter_s,
            "link_loss": link_settings.loss,
            "link_burst_length": link_settings.burst_length,
            "link_seed": link_settings.seed,
            "task": task.name,
            "task_source": task.source,
            "robot": task.robot,
            "transport": transport,
            "control_law": task.control_law,
            "float_format": task.float_format,
            "policy_encoding": task.policy_encoding,
            "policy_tolerance": task.policy_tolerance,
            **_variant_meta(task),
        },
    )


def _variant_meta(task: Task) -> dict[str, Any]:
    """Summary keys of the options that are off by default (absent when off, so the
    paper task's summary stays as it was)."""
    meta: dict[str, Any] = {}
    if task.j_pi != "nominal":
        meta["j_pi"] = task.j_pi
    fr = task.friction()
    if fr is not None:
        meta["friction_viscous"] = fr.viscous.tolist()
        meta["friction_coulomb"] = fr.coulomb.tolist()
        meta["friction_smoothing_velocity"] = fr.smoothing_velocity
        meta["friction_in_model"] = task.friction_in_model
    return meta


def _default_link(task: Task, transport: str) -> LinkSettings:
    settings = getattr(task, "link", None)
    if settings is not None:
        return settings
    return LinkSettings(kind="timed" if transport == "can" else "ideal")


def make_nodes(
    link: Link,
    *,
    estimator,
    predictor_robot,
    predictor_operator,
    controller,
    est_trigger: EstimationTrigger,
    ctrl_trigger: ControlTrigger,
    belief0: Gaussian,
    u_min: np.ndarray,
    u_max: np.ndarray,
    control_law: str = "predicted",
    robot_model=None,
    security_options: dict | None = None,
    policy_selector=None,
) -> tuple[RobotNode, OperatorNode]:
    """The two nodes, with the wire image, lead time and timeouts of ``link``.

    With ``robot_model``, both nodes check what they accept against the
    plausibility limits of :mod:`evtele.security.plausibility` (overridden by
    ``security_options``, a task's ``[security]`` table) and the robot has a
    watchdog with the safe action of :mod:`evtele.control.safe`.
    """
    limits = watchdog = safe = None
    if robot_model is not None:
        from evtele.control.safe import Watchdog, safe_action
        from evtele.security.plausibility import Plausibility

        so = security_options or {}
        limits = Plausibility.from_robot(
            robot_model, max_gain=so.get("max_gain"), max_offset=so.get("max_offset")
        )
        watchdog = Watchdog(robot_model.ts_s, so.get("watchdog_silence_s"))  # gap: below
        tau = so.get("damping_time_s")

        def safe(x):
            return safe_action(robot_model, x, damping_time_s=tau)

    codec = link.transport.codec
    ts = link.ts_s

    def wire_image(msg):
        return codec.roundtrip(msg, 0)[1]

    rtt_s = 0.0
    settings = getattr(link, "settings", None)
    if settings is not None:
        rtt_s = 2.0 * (settings.latency_s + settings.jitter_s) + link.lead_s("robot", 80, 0.0)
    nx, nu = int(belief0.n), int(np.asarray(u_min).shape[0])
    receipt_timeout = max(1, math.ceil((rtt_s + 0.05) / ts) + 5)
    segment_steps = segment_steps_for(link, nx, nu, codec.float_format)
    if watchdog is not None and segment_steps:
        # a lost segment is sent again within receipt_timeout steps: hold the last row
        # meanwhile (PROTOCOL.md section 17)
        watchdog.gap_steps = 2 * receipt_timeout
    rn = RobotNode(
        estimator,
        predictor_robot,
        est_trigger,
        belief0,
        u_min=u_min,
        u_max=u_max,
        control_law=control_law,  # type: ignore[arg-type]
        wire_image=wire_image,
        retransmit_after=max(1, math.ceil(rtt_s / ts) + 2),
        limits=limits,
        watchdog=watchdog,
        safe_action=safe,
        estimated_from=_estimated_from(link, getattr(controller, "k_end", None)),
    )
    op = OperatorNode(
        predictor_operator,
        controller,
        ctrl_trigger,
        belief0,
        u_min=u_min,
        u_max=u_max,
        wire_image=wire_image,
        encoded_size=link.transport.wire_size,
        # a link whose lead is always 0 needs no lead (nor the sizes it would take)
        lead_steps=None
        if link.zero_lead
        else lambda k, nbytes: link.lead_steps("operator", nbytes, k, 1, 2),
        receipt_timeout=receipt_timeout,
        segment_steps=segment_steps,
        k_end=getattr(controller, "k_end", None),
        limits=limits,
        policy_selector=policy_selector,
        codec=codec,
    )
    return rn, op


def _estimated_from(link: Link, k_end: int | None) -> int | None:
    """First step of the final approach on a timed link: from there on the robot runs law
    (20) on its own estimate (PROTOCOL.md sections 16-17); ``None`` on the ideal link."""
    if k_end is None or getattr(link, "settings", None) is None:
        return None
    return max(0, int(k_end) - int(round(FINAL_FEEDBACK_S / link.ts_s)))


def segment_steps_for(link: Link, nx: int, nu: int, float_format: str) -> int:
    """Policy segment length: the link's ``segment_steps`` if set; otherwise whole policies
    on an ideal or lossless link, and on a lossy one the longest segment whose frames all
    arrive with probability >= 1/2 (at least one step)."""
    settings = getattr(link, "settings", None)
    if settings is None:
        return 0
    if settings.segment_steps is not None:
        return int(settings.segment_steps)
    if settings.loss == 0.0:
        return 0
    width = 4 if float_format == "float32" else 8
    best = 1
    for steps in range(1, 500):
        nbytes = 24 + width * steps * nu * (nx + 1)
        if (1.0 - settings.loss) ** link.frames_per_message(nbytes) < 0.5:
            break
        best = steps
    return best


# task-file [solver] key -> ILQGSettings field
_SOLVER_KEYS = {
    "max_iters": "max_iterations",
    "tol_rel_cost": "tol_cost_rel",
    "tol_grad": "tol_grad",
    "reg_init": "reg_init",
}


def _solver_settings(d: dict) -> dict:
    return {_SOLVER_KEYS[k]: v for k, v in d.items()}


def run_episode(
    task: Task,
    seed: int = 0,
    *,
    transport: str = "memory",
    transport_options: dict | None = None,
    out_dir: str | Path | None = None,
    on_step: StepCallback | None = None,
    link: LinkSettings | None = None,
    key_file: str | Path | None = None,
    state_dir: str | Path | None = None,
) -> EpisodeResult:
    """Build and run one episode of ``task``; write it to ``out_dir`` if given.

    ``key_file``/``state_dir``: see :func:`build_setup`.
    """
    opts = dict(transport_options or {})
    if transport == "can" and out_dir is not None:
        opts.setdefault("log_path", Path(out_dir) / "can.log")
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    setup = build_setup(
        task,
        seed,
        transport=transport,
        transport_options=opts,
        link=link,
        key_file=key_file,
        state_dir=state_dir,
    )
    try:
        res = run_closed_loop(setup, on_step=on_step)
        res.summary["versions"] = package_versions()
        if out_dir is not None:
            write_episode(res, out_dir, transport=setup.transport)
    finally:
        close = getattr(setup.transport, "close", None)
        if close is not None:
            close()
        if setup.security is not None:
            setup.security.close()
    return res


# -------------------------------------------------------------------- output
def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def write_episode(res: EpisodeResult, out_dir: str | Path, *, transport=None) -> Path:
    """Write ``episode.npz`` and ``summary.json`` (and transport artifacts) atomically."""
    import io

    from evtele.sim.record import check_arrays

    # evtele/sim/record.py defines the arrays; tests/test_record.py checks that a real
    # episode writes every one of them
    problems = check_arrays(res.arrays, missing_ok=True)
    if problems:
        raise EvteleError(f"episode record: {problems[0]} (see evtele/sim/record.py)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, **res.arrays)  # type: ignore[arg-type]  # numpy's stub
    atomic_write_bytes(out / "episode.npz", buf.getvalue())
    if transport is not None and hasattr(transport, "write_artifacts"):
        transport.write_artifacts(out)
    text = json.dumps(res.summary, indent=2, sort_keys=True, default=_json_default)
    atomic_write_bytes(out / "summary.json", (text + "\n").encode())
    return out


_VERSIONS: dict[str, str] = {}


def package_versions() -> dict[str, str]:
    """Python's and the packages' versions for a summary (a new dict each call).

    Read once per process (from the installed metadata, once per episode
    before): an installed package does not change under a running one.
    """
    if not _VERSIONS:
        from importlib import metadata

        names = ["evtele", "pin", "numpy", "scipy", "proxsuite", "numba", "python-can", "can-isotp"]
        out = {"python": sys.version.split()[0]}
        for n in names:
            try:
                out[n] = installed_version(n)
            except metadata.PackageNotFoundError:
                out[n] = "not installed"
        _VERSIONS.update(out)
    return dict(_VERSIONS)


#: A header line of a METADATA file as the e-mail parser that importlib.metadata
#: uses reads one: printable characters other than ':' and space, then ':'.
_HEADER_NAME = frozenset(chr(c) for c in range(0x21, 0x7F)) - {":"}


def installed_version(name: str) -> str:
    """``importlib.metadata.version(name)``, read from the METADATA file's header
    lines instead of parsing the whole file as an e-mail (its description and
    licence: 62 kB for scipy, 0.006 s for the summary's eight packages); anything
    that is not a plain header before ``Version`` is left to importlib.metadata."""
    from importlib import metadata

    dist = metadata.distribution(name)
    text = dist.read_text("METADATA") or dist.read_text("PKG-INFO")  # as importlib reads it
    if text:
        lines = text.split("\n")
        for i, line in enumerate(lines):
            key, colon, value = line.partition(":")
            if not colon or not key or not _HEADER_NAME.issuperset(key) or "\r" in line:
                break
            if key.lower() == "version":
                following = lines[i + 1] if i + 1 < len(lines) else ""
                value = value.lstrip(" \t")
                if following[:1] not in (" ", "\t") and value.isascii() and value:
                    return value
                break
    return dist.version  # type: ignore[no-any-return]
