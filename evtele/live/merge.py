"""Merge the two nodes' logs into one episode folder, and check Facts 1 and 2 on it.

The merged ``episode.npz`` has the simulator's arrays (``evtele/sim/record.py``)
where they apply -- the robot's ``x_true``, ``y``, ``x_hat``, ``u``, trigger and
watchdog arrays, the operator's ``x_check`` and its decisions -- plus both
sides' timing arrays (``robot_step_compute_s``, ``operator_missed_deadline``,
...). ``d_est`` is computed from the two logs, step by step, as the simulator
computes it from the two nodes; a message's delivery step is the step at
which the receiving node took it from the bus. ``summary.json`` is the
simulator's summary (the same function decides the Facts, settled steps
and the agreement of the predictors) plus the deadline figures of both sides.
"""

from __future__ import annotations

import math
import shutil
from collections import defaultdict, deque
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from evtele.control.limits import position_limits
from evtele.divergence import make_divergence
from evtele.errors import EvteleError
from evtele.estimation.belief import Gaussian
from evtele.live.common import read_side_log
from evtele.nodes.base import DesyncEvent, NodeCounters
from evtele.sim.episode import (
    EpisodeResult,
    _desync_mask,
    _summarize,
    package_versions,
    write_episode,
)
from evtele.sim.task import Task
from evtele.transport.base import bus_timing
from evtele.transport.timing import LinkModel

__all__ = ["merge_logs"]

_KIND_CODE = {"estimate": 0, "policy": 1, "receipt": 2}


def _counters(d: dict) -> NodeCounters:
    c = NodeCounters(
        sent=d["sent"],
        received=d["received"],
        retransmissions=d["retransmissions"],
        receipts=d["receipts"],
        late_policies=d["late_policies"],
        desyncs_detected=d["desyncs_detected"],
    )
    for reason, n in d["rejected"].items():
        c.rejected[reason] += n
    return c


def _events(rows) -> list[DesyncEvent]:
    return [DesyncEvent(s, int(a), int(b), bool(r)) for s, a, b, r in rows]


def _messages(robot: dict, operator: dict, ts: float) -> dict[str, np.ndarray]:
    """One row per message sent, matched (first in, first out per key) with its arrival."""
    arrivals: dict[tuple, deque] = defaultdict(deque)
    for side, meta in (("robot", operator), ("operator", robot)):  # what the peer took
        for key, t in meta["messages"]["received"]:
            arrivals[(side, tuple(key))].append(t)
    rows = []
    for side, meta in (("robot", robot), ("operator", operator)):
        for key, t, n in meta["messages"]["sent"]:
            q = arrivals.get((side, tuple(key)))
            got = q.popleft() if q else math.nan
            rows.append((t, side, key[0], n, got))
    rows.sort(key=lambda r: r[0])
    sent = np.array([r[0] for r in rows], dtype=float)
    dlv = np.array([r[4] for r in rows], dtype=float)
    return {
        "msg_kind": np.array([_KIND_CODE.get(r[2], 3) for r in rows], dtype=np.int8),
        "msg_from_robot": np.array([r[1] == "robot" for r in rows], dtype=np.int8),
        "msg_sent_step": np.floor(sent / ts + 1e-9).astype(np.int64),
        "msg_delivered_step": np.where(
            np.isnan(dlv), -1, np.floor(np.nan_to_num(dlv) / ts + 1e-9)
        ).astype(np.int64),
        "msg_latency_s": dlv - sent,
        "msg_bytes": np.array([r[3] for r in rows], dtype=np.int64),
        "msg_bus_time_s": np.zeros(len(rows)),
    }


class _LiveLink:
    """What the simulator's summary asks of a link, from the merged message arrays."""

    name = "live"

    def __init__(self, A: dict, model: LinkModel) -> None:
        self.A = A
        self.transport = SimpleNamespace(link_model=model)

    def stats(self, duration_s: float) -> dict[str, Any]:
        A = self.A
        out: dict[str, Any] = {"link": self.name}
        lost = A["msg_delivered_step"] < 0
        for code, key in ((0, "est"), (1, "ctrl")):
            lat = A["msg_latency_s"][(A["msg_kind"] == code) & ~lost]
            out[f"latency_{key}_s_mean"] = float(lat.mean()) if lat.size else 0.0
            out[f"latency_{key}_s_max"] = float(lat.max()) if lat.size else 0.0
        out["messages_lost"] = int(lost.sum())  # never taken by the peer (it died, or lost)
        out["messages_lost_by_kind"] = {
            kind: int((lost & (A["msg_kind"] == code)).sum()) for kind, code in _KIND_CODE.items()
        }
        return out


class _Transport:
    def __init__(self, robot_stats: dict, operator_stats: dict) -> None:
        self.r, self.o = robot_stats, operator_stats

    def stats(self, episode_duration_s: float | None = None) -> dict[str, Any]:
        r, o = self.r, self.o
        out = dict(r)
        for key in ("messages_est", "messages_ctrl", "messages_receipt", "payload_bytes_ctrl"):
            out[key] = int(r.get(key, 0)) + int(o.get(key, 0))
        out["messages_receipt_robot"] = int(r.get("messages_receipt", 0))
        out["messages_receipt_operator"] = int(o.get("messages_receipt", 0))
        reasons: dict[str, int] = {}
        for s in (r, o):
            for reason, n in s.get("rejected_by_reason", {}).items():
                reasons[reason] = reasons.get(reason, 0) + n
        out["rejected_by_reason"] = dict(sorted(reasons.items()))
        out["rejected"] = int(sum(reasons.values()))
        out["transport"] = "can-live"
        return out


def merge_logs(
    task: Task, robot_dir: str | Path, operator_dir: str | Path, out_dir: str | Path
) -> EpisodeResult:
    """Read ``robot.npz/json`` and ``operator.npz/json``; write the merged episode folder."""
    robot_dir, operator_dir, out = Path(robot_dir), Path(operator_dir), Path(out_dir)
    try:
        R, rmeta = read_side_log(robot_dir, "robot")
        OP, ometa = read_side_log(operator_dir, "operator")
    except FileNotFoundError as err:
        raise EvteleError(f"cannot merge the live logs: {err.filename} is missing") from err
    K = min(int(rmeta["steps_run"]), int(ometa["steps_run"]))
    if K < 1:
        raise EvteleError("cannot merge the live logs: a node ran no step")
    ts = float(task.ts_s)
    A: dict[str, np.ndarray] = {}
    for name in (
        "x_hat",
        "P_hat",
        "u",
        "y",
        "gamma_est",
        "d_est_trigger",
        "retransmit_est",
        "in_flight_est",
        "bytes_est_msg",
        "watchdog",
    ):
        A[name] = R[name][:K]
    A["t"] = np.arange(K) * ts
    A["x_true"] = R["x_true"][: K + 1]
    for name in ("x_check", "P_check", "in_flight_ctrl"):
        A[name] = OP[name][:K]
    in_run = OP["ctrl_steps"] < K
    for name in (
        "ctrl_steps",
        "gamma_ctrl",
        "d_ctrl_trigger",
        "d_ctrl",
        "J_exec",
        "J_new",
        "ilqg_iterations",
        "replan_failed",
        "bytes_ctrl_msg",
        "policy_encoding",
        "k_valid_ctrl",
        "sent_steps",
        "replan_compute_s",
        "replan_late",
    ):
        A[name] = OP[name][in_run]
    A["x_goal"] = np.asarray(task.x_goal, dtype=float)
    A["ts_s"] = np.asarray(ts)
    div = make_divergence(task.divergence)
    d_est = np.empty(K)
    differ = np.zeros(K, dtype=np.int8)
    for k in range(K):
        p_hat = Gaussian(A["x_hat"][k], A["P_hat"][k], k)
        p_op = Gaussian(A["x_check"][k], A["P_check"][k], int(OP["k_check"][k]))
        d_est[k] = div(p_hat, p_op)
        differ[k] = not (
            np.array_equal(OP["x_check"][k], R["x_check_robot"][k])
            and np.array_equal(OP["P_check"][k], R["P_check_robot"][k])
            and np.array_equal(OP["u_pred"][k], R["u_pred_robot"][k])
        )
    A["d_est"] = d_est
    A["predictors_differ"] = differ
    events_r, events_o = _events(rmeta["desync_events"]), _events(ometa["desync_events"])
    A["desync"] = _desync_mask(K, events_r + events_o)
    A.update(_messages(rmeta, ometa, ts))
    for src in (R, OP):
        for name, v in src.items():
            if name.startswith(("robot_", "operator_")):
                A[name] = v[:K]
    tr = rmeta["transport"]
    model = LinkModel(
        bus_timing(
            bitrate=tr.get("bitrate", 500_000),
            data_bitrate=tr.get("data_bitrate") or 2_000_000,
            fd=bool(tr.get("fd", True)),
        ),
        acks=bool(tr.get("acks", True)),
    )
    setup = SimpleNamespace(
        n_steps=K,
        ts_s=ts,
        delta_est=task.delta_est,
        delta_ctrl=task.delta_ctrl,
        robot=SimpleNamespace(counters=_counters(rmeta["counters"]), desync_events=events_r),
        operator=SimpleNamespace(counters=_counters(ometa["counters"]), desync_events=events_o),
        joint_limits=position_limits(task.load_robot()),
        meta=dict(rmeta["meta"]),
        transport=_Transport(rmeta["transport"], ometa["transport"]),
    )
    realized = rmeta["realized_cost"]
    link = _LiveLink(A, model)
    wall = float(rmeta["loop_wall_s"])
    summary = _summarize(setup, A, realized if realized is not None else math.nan, wall, link)  # type: ignore[arg-type]
    summary.update(rmeta["deadlines"])
    summary.update(ometa["deadlines"])
    summary.update(
        {
            "live": True,
            "transport": "can-live",
            "link": "live",
            "complete": bool(rmeta["complete"] and ometa["complete"]),
            "steps_merged": K,
            "wall_time_s": wall,
            "loop_wall_s_robot": wall,
            "loop_wall_s_operator": float(ometa["loop_wall_s"]),
            "late_policies_operator": int(ometa["late_policies_operator"]),
            "replans_skipped": int(ometa["replans_skipped"]),
            "replan_errors": int(ometa["replan_errors"]),
            "replan_budget_s": float(ometa["replan_budget_s"]),
            "replan_compute_max_s": float(A["replan_compute_s"].max())
            if A["replan_compute_s"].size
            else 0.0,
            "first_replan_compute_s": float(ometa["first_replan_compute_s"]),
            "send_errors": int(rmeta["messages"]["send_errors"])
            + int(ometa["messages"]["send_errors"]),
            "link_latency_s": rmeta["link_latency_s"],
            "bus": rmeta["bus"],
        }
    )
    summary["versions"] = package_versions()
    res = EpisodeResult(A, summary)
    write_episode(res, out)
    can_log = robot_dir / "can.log"
    if can_log.is_file() and can_log.resolve() != (out / "can.log").resolve():
        shutil.copyfile(can_log, out / "can.log")
    return res
