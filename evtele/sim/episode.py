"""One closed-loop episode of the event-based architecture (Fig. 3).

Order of events within one step ``k`` (the same in the code below, the README
and the tests):

1. The plant gives ``y_k``.
2. The robot runs its EKF measurement update and the estimation trigger (12),
   and sends ``p_hat_{k|k}`` if triggered.
3. The operator processes the received estimate: its predictor ``p_check_k``
   is reset to it (11).
4. If ``k`` is a decision step (every replanning period, starting at 0), the
   operator replans from ``x_check_k``, runs the control trigger (16)-(17), and
   sends the policy if triggered.
5. The robot receives the policy (15) and applies ``u_k`` by (19) (or (20)).
6. Both predictors -- the operator's and the robot's copy -- propagate with
   the input the operator can compute itself, ``u = pi~(k, x_check_k)``; the
   robot's EKF propagates with the applied input; the plant moves on.

After steps 2 and 4 the simulator waits for the transport to deliver what was
sent (``Transport.sync``): a lockstep simulation of a link without delay, as
the paper assumes.

Facts 1 and 2 are checked on every step from what the nodes hold, and the
operator's predictor is compared bit for bit with the robot's copy. An
episode that violates either Fact says so on stderr and in summary.json.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evtele.divergence import make_divergence
from evtele.estimation.belief import Gaussian
from evtele.estimation.ekf import ExtendedKalmanFilter
from evtele.estimation.noise import ConstantNoise, PiecewiseNoise
from evtele.nodes.operator_node import OperatorNode
from evtele.nodes.robot_node import RobotNode
from evtele.robot import EndEffectorPositionMeasurement, JointPositionMeasurement
from evtele.sim.plant import Plant
from evtele.sim.task import Task
from evtele.triggers import ControlTrigger, EstimationTrigger

__all__ = [
    "EpisodeSetup",
    "EpisodeResult",
    "run_closed_loop",
    "build_setup",
    "run_episode",
    "write_episode",
    "atomic_write_bytes",
    "package_versions",
]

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


@dataclass
class EpisodeResult:
    arrays: dict[str, np.ndarray]
    summary: dict[str, Any]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def run_closed_loop(setup: EpisodeSetup, on_step: StepCallback | None = None) -> EpisodeResult:
    """Run the episode step by step in the documented order; log and check."""
    t0 = time.perf_counter()
    K, plant, rn, op, tr = setup.n_steps, setup.plant, setup.robot, setup.operator, setup.transport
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
        "bytes_ctrl_msg": np.zeros(C, dtype=np.int64),
        "x_goal": np.asarray(setup.x_goal, dtype=float),
        "ts_s": np.asarray(setup.ts_s),
    }
    y0 = None
    mismatches = 0
    realized = 0.0
    divergence = rn.trigger.divergence
    c = 0
    A["x_true"][0] = plant.x
    for k in range(K):
        # 1. the plant gives y_k
        y = plant.measure(k)
        if y0 is None:
            y0 = y
            A["y"] = np.empty((K, y.shape[0]))
        A["y"][k] = y
        # 2. robot: EKF update and estimation trigger (12)
        gamma_e, d_trig = rn.sense(k, y)
        if gamma_e:
            tr.sync()
        # 3. operator: reset its predictor to a received estimate (11)
        op.receive(k)
        # 4. decision step: replan, control trigger (16)-(17)
        ctrl_sent = False
        if c < C and ctrl_steps[c] == k:
            dec = op.decide(k)
            if dec.gamma:
                tr.sync()
            A["gamma_ctrl"][c] = dec.gamma
            A["d_ctrl_trigger"][c] = dec.d_trigger
            A["d_ctrl"][c] = dec.d_after
            A["J_exec"][c] = dec.J_exec
            A["J_new"][c] = dec.J_new
            A["ilqg_iterations"][c] = dec.iterations
            A["bytes_ctrl_msg"][c] = dec.bytes_sent
            ctrl_sent = dec.gamma
            c += 1
        # 5. robot: take the policy and compute u_k (19)/(20)
        rn.receive(k)
        u = rn.act(k)
        u_pred = rn.input_for_predictor(k)
        # log the beliefs after this step's decisions
        if not op.p_check.same_as(rn.p_check):
            mismatches += 1
        A["x_hat"][k] = rn.p_hat.mean
        A["P_hat"][k] = rn.p_hat.cov
        A["x_check"][k] = op.p_check.mean
        A["P_check"][k] = op.p_check.cov
        A["gamma_est"][k] = gamma_e
        A["d_est_trigger"][k] = d_trig
        A["d_est"][k] = divergence(rn.p_hat, op.p_check)
        A["bytes_est_msg"][k] = rn.last_msg_bytes
        A["u"][k] = u
        if on_step is not None:
            on_step(k, plant.x, rn.p_hat, op.p_check, bool(gamma_e), bool(ctrl_sent))
        realized += float(setup.stage_cost(k, plant.x, u))
        # 6. propagate both predictors with pi~(k, x_check_k); the EKF with u_k
        u_op = op.input_for_predictor(k)
        if not np.array_equal(u_op, u_pred):
            mismatches += 1
        rn.propagate(u, u_pred)
        op.propagate(u_op)
        A["x_true"][k + 1] = plant.advance(k, u)
    realized += float(setup.terminal_cost(plant.x))
    wall = time.perf_counter() - t0
    summary = _summarize(setup, A, realized, wall, mismatches)
    for v in A.values():
        _readonly(v)
    return EpisodeResult(A, summary)


def _summarize(setup: EpisodeSetup, A, realized: float, wall: float, mismatches: int) -> dict:
    K = setup.n_steps
    d_est, d_ctrl = A["d_est"], A["d_ctrl"]
    fact1 = bool(np.all(d_est <= setup.delta_est))
    fact2 = bool(np.all(d_ctrl <= setup.delta_ctrl))
    n_est = int(A["gamma_est"].sum())
    n_ctrl = int(A["gamma_ctrl"].sum())
    x_goal = A["x_goal"]
    err = float(np.linalg.norm(A["x_true"][K] - x_goal))
    s: dict[str, Any] = {
        "R_est": n_est / K,
        "P_est": float(d_est.mean()),
        "R_ctrl": n_ctrl / max(1, len(A["ctrl_steps"])),
        "P_ctrl": float(d_ctrl.mean()) if len(d_ctrl) else 0.0,
        "max_d_est": float(d_est.max()),
        "max_d_ctrl": float(d_ctrl.max()) if len(d_ctrl) else 0.0,
        "fact1_ok": fact1,
        "fact2_ok": fact2,
        "predictors_agree": mismatches == 0,
        "predictor_mismatches": mismatches,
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
    }
    s.update(setup.meta)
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
    if not (fact1 and fact2) or mismatches:
        msg = (
            f"evtele: FACT VIOLATION in episode seed={s.get('seed')} task={s.get('task')}: "
            f"fact1_ok={fact1} (max d_est {s['max_d_est']:.3g} vs delta_est {setup.delta_est}), "
            f"fact2_ok={fact2} "
            f"(max d_ctrl {s['max_d_ctrl']:.3g} vs delta_ctrl {setup.delta_ctrl}), "
            f"predictor mismatches={mismatches}"
        )
        print(msg, file=sys.stderr)
        s["violation"] = msg
    return s


# ---------------------------------------------------------------- from a task
def _diag(std) -> np.ndarray:
    return np.diag(np.square(np.asarray(std, dtype=float)))


def build_setup(
    task: Task,
    seed: int,
    *,
    transport: str = "memory",
    transport_options: dict | None = None,
) -> EpisodeSetup:
    """Assemble plant, nodes, controller and transport for ``task``."""
    from evtele.control import ILQGController, ILQGSettings, QuadraticCost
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
    plant = Plant(robot.step, meas.h, x0, Q_true, R, rng)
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
    controller = ILQGController(
        robot, cost, k_end=K, settings=settings, us_init=np.tile(u_hold, (K, 1))
    )
    opts = dict(transport_options or {})
    opts.setdefault("float_format", task.float_format)
    tr = create_transport(transport, **opts)
    ep_robot, ep_op = tr.endpoint("robot"), tr.endpoint("operator")
    rn = RobotNode(
        estimator,
        predictor_r,
        EstimationTrigger(task.delta_est, make_divergence(task.divergence)),
        ep_robot,
        belief0,
        u_min=robot.u_min,
        u_max=robot.u_max,
        control_law=task.control_law,  # type: ignore[arg-type]
    )
    op = OperatorNode(
        predictor_o,
        controller,
        ControlTrigger(task.delta_ctrl),
        ep_op,
        belief0,
        u_min=robot.u_min,
        u_max=robot.u_max,
    )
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
        meta={
            "seed": int(seed),
            "task": task.name,
            "task_source": task.source,
            "robot": task.robot,
            "transport": transport,
            "control_law": task.control_law,
            "float_format": task.float_format,
        },
    )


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
) -> EpisodeResult:
    """Build and run one episode of ``task``; write it to ``out_dir`` if given."""
    opts = dict(transport_options or {})
    if transport == "can" and out_dir is not None:
        opts.setdefault("log_path", Path(out_dir) / "can.log")
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    setup = build_setup(task, seed, transport=transport, transport_options=opts)
    try:
        res = run_closed_loop(setup, on_step=on_step)
        res.summary["versions"] = package_versions()
        if out_dir is not None:
            write_episode(res, out_dir, transport=setup.transport)
    finally:
        close = getattr(setup.transport, "close", None)
        if close is not None:
            close()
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

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, **res.arrays)
    atomic_write_bytes(out / "episode.npz", buf.getvalue())
    if transport is not None and hasattr(transport, "write_artifacts"):
        transport.write_artifacts(out)
    text = json.dumps(res.summary, indent=2, sort_keys=True, default=_json_default)
    atomic_write_bytes(out / "summary.json", (text + "\n").encode())
    return out


def package_versions() -> dict[str, str]:
    from importlib import metadata

    names = ["evtele", "pin", "numpy", "scipy", "proxsuite", "numba", "python-can", "can-isotp"]
    out = {"python": sys.version.split()[0]}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = "not installed"
    return out
