"""The episode record: one definition of ``episode.npz`` and ``summary.json``.

Every array the episode writer logs and every summary key it writes is a
:class:`Field` here, with its shape (in the episode's sizes ``K`` steps, ``C``
decision steps, ``M`` messages on the link, ``nx``, ``nu``, ``ny``), its unit
and its meaning. The writer
checks what it writes against this table (:func:`check_arrays`), the viewer
reads shapes from it, the README's field tables are generated from it
(:func:`markdown_table`, kept current by a test), and the tests compare a real
episode with it, listing any array or key that one side lacks.

Units: a state ``x = (q, v)`` is in rad and rad/s for a revolute joint, m and
m/s for a prismatic one; ``u`` in N m (N). Costs are in the task's cost units.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Field",
    "EPISODE_ARRAYS",
    "SUMMARY_KEYS",
    "array_field",
    "expected_shape",
    "check_arrays",
    "check_summary",
    "markdown_table",
    "README_MARKERS",
]


@dataclass(frozen=True)
class Field:
    """One logged array (``shape`` like ``"[K, nx]"``) or one summary key (``shape`` is
    its JSON type: ``float``, ``int``, ``bool``, ``str``, ``dict`` or ``float|null``)."""

    name: str
    shape: str
    unit: str
    meaning: str
    dtype: str = "float64"
    required: bool = True  # summary keys: False for keys written only in some runs


_STATE = "rad, m / rad/s, m/s"
A = Field
EPISODE_ARRAYS: tuple[Field, ...] = (
    A("t", "[K]", "s", "time k·Ts of step k"),
    A("x_true", "[K+1, nx]", _STATE, "true state x_k of the plant, k = 0..K"),
    A("x_hat", "[K, nx]", _STATE, "robot's estimate mean of p̂_k|k, after this step's decisions"),
    A("P_hat", "[K, nx, nx]", "(state units)²", "robot's estimate covariance"),
    A("x_check", "[K, nx]", _STATE, "operator's prediction mean of p̌_k, after the decisions"),
    A("P_check", "[K, nx, nx]", "(state units)²", "operator's prediction covariance"),
    A("u", "[K, nu]", "N m, N", "input applied at step k (19) or (20)"),
    A("y", "[K, ny]", "rad, m", "measurement y_k (2)"),
    A("gamma_est", "[K]", "0/1", "estimation trigger γ_est (12)", "int8"),
    A("d_est_trigger", "[K]", "nat (KL)", "the signal compared with δ_est, before the decision"),
    A("d_est", "[K]", "nat (KL)", "d_est(p̂_k|k, p̌_k) after the decision: what Fact 1 bounds"),
    A("bytes_est_msg", "[K]", "byte", "bytes of the estimate message sent at k (0: none)", "int64"),
    A("ctrl_steps", "[C]", "step", "the decision steps, every replanning period", "int64"),
    A("gamma_ctrl", "[C]", "0/1", "control trigger γ_ctrl (16) at each decision", "int8"),
    A("d_ctrl_trigger", "[C]", "cost", "|J_π_k − J_π̃| before the decision (inf at the first)"),
    A("d_ctrl", "[C]", "cost", "d_ctrl(π_k, π̃_k) after the decision: what Fact 2 bounds"),
    A("J_exec", "[C]", "cost", "J_π̃(k, x̌_k) of the executed policy"),
    A("J_new", "[C]", "cost", "J_π_k(k, x̌_k) of the new policy"),
    A("ilqg_iterations", "[C]", "-", "iLQG iterations of each replan", "int64"),
    A(
        "replan_failed",
        "[C]",
        "0/1",
        "every step of the recovery chain failed: the robot kept its policy, nothing was sent",
        "int8",
    ),
    A("bytes_ctrl_msg", "[C]", "byte", "bytes of the policy message sent (0: none)", "int64"),
    A(
        "policy_encoding",
        "[C]",
        "-",
        "encoding of the new policy at each decision, sent or not (what auto picked)",
        "<U24",
    ),
    A("x_goal", "[nx]", _STATE, "goal state"),
    A("ts_s", "[]", "s", "sampling time Ts"),
    # the link (issue 10): per step, then per message (M messages on the link)
    A(
        "k_valid_ctrl",
        "[C]",
        "step",
        "first step of the policy sent at each decision (-1: none)",
        "int64",
    ),
    A("in_flight_est", "[K]", "0/1", "an estimate unconfirmed at the robot", "int8"),
    A(
        "in_flight_ctrl",
        "[K]",
        "0/1",
        "a policy segment due but unconfirmed at the operator",
        "int8",
    ),
    A("retransmit_est", "[K]", "0/1", "an estimate sent while one was unconfirmed", "int8"),
    A(
        "predictors_differ",
        "[K]",
        "0/1",
        "the operator's predictor differs from the robot's copy",
        "int8",
    ),
    A("desync", "[K]", "0/1", "a desync found by a node covers step k (PROTOCOL.md)", "int8"),
    A(
        "watchdog",
        "[K]",
        "0/1",
        "no valid policy covered step k: the robot applied the safe action (issue 11)",
        "int8",
    ),
    A("msg_kind", "[M]", "-", "0 estimate, 1 policy, 2 receipt, 3 other", "int8"),
    A(
        "msg_from_robot",
        "[M]",
        "0/1",
        "sent by the robot (else the operator); one row per message handed to the link",
        "int8",
    ),
    A("msg_sent_step", "[M]", "step", "step at which the message was sent", "int64"),
    A("msg_delivered_step", "[M]", "step", "step at which it was delivered (-1: lost)", "int64"),
    A("msg_latency_s", "[M]", "s", "delivery time − send time (nan: lost)"),
    A("msg_bytes", "[M]", "byte", "bytes of the message", "int64"),
    A("msg_bus_time_s", "[M]", "s", "bus time of its frames"),
)

S = Field
_T = False  # written by the transports' accounting (memory models a bus, can measures it)
SUMMARY_KEYS: tuple[Field, ...] = (
    S("R_est", "float", "-", "estimates sent / steps (Sec. IV-D)"),
    S("R_ctrl", "float", "-", "policies sent / decisions (Sec. IV-D)"),
    S("P_est", "float", "nat", "time-average of d_est over the steps"),
    S("P_ctrl", "float", "cost", "average of d_ctrl over the decisions"),
    S("max_d_est", "float", "nat", "largest d_est"),
    S("max_d_ctrl", "float", "cost", "largest d_ctrl"),
    S("fact1_ok", "bool", "-", "d_est ≤ δ_est at every step (Fact 1)"),
    S("fact2_ok", "bool", "-", "d_ctrl ≤ δ_ctrl at every decision (Fact 2)"),
    S(
        "predictors_agree",
        "bool",
        "-",
        "operator's predictor equals the robot's copy at every settled step",
    ),
    S("predictor_mismatches", "int", "step", "settled steps where they differ"),
    S("final_error", "float", "mixed", "‖x_true[K] − x_goal‖ over positions and velocities"),
    S("start_goal_distance", "float", "mixed", "‖x_true[0] − x_goal‖"),
    S("realized_cost", "float", "cost", "task cost (9) of the true trajectory and applied inputs"),
    S("n_est", "int", "message", "estimates sent"),
    S("n_ctrl", "int", "message", "policies sent"),
    S("n_steps", "int", "step", "K"),
    S("n_decisions", "int", "decision", "C"),
    S("bytes_est", "int", "byte", "bytes of all estimate messages"),
    S("bytes_ctrl", "int", "byte", "bytes of all policy messages"),
    S("wall_time_s", "float", "s", "wall-clock time of the episode loop"),
    S("delta_est", "float", "nat", "estimation threshold δ_est (12)"),
    S("delta_ctrl", "float", "cost", "control threshold δ_ctrl (16)"),
    S("ilqg_iterations_total", "int", "-", "iLQG iterations over all replans"),
    S("replan_failed", "int", "decision", "decisions whose replan failed (policy kept)"),
    S(
        "joint_limit_violation",
        "float",
        "rad, m",
        "largest excess of x_true past the URDF position limits (0: none)",
        required=False,
    ),
    S(
        "joint_limit_violation_steps",
        "int",
        "step",
        "steps with a joint past its limit",
        required=False,
    ),
    S(
        "joint_limit_violation_joint",
        "int",
        "-",
        "index of the joint of the largest excess (-1: none)",
        required=False,
    ),
    S("seed", "int", "-", "seed of the episode's generator"),
    S("task", "str", "-", "task name"),
    S("task_source", "str", "-", "task file (or default:ROBOT)"),
    S("robot", "str", "-", "robot name or URDF path"),
    S("transport", "str", "-", "transport name (memory, can)"),
    S("control_law", "str", "-", "predicted (19) or estimated (20)"),
    S("float_format", "str", "-", "numbers on the wire"),
    S("policy_encoding", "str", "-", "the task's policy encoding (auto, full, knots16z, ...)"),
    S("policy_tolerance", "float", "-", "relative J tolerance auto uses"),
    S("policy_encodings_sent", "dict", "message", "policies sent per encoding"),
    S("j_pi", "str", "-", "the control trigger's J_pi, if not nominal ([control] j_pi)", "", False),
    S("friction_viscous", "list", "N m s/rad", "joint viscous friction ([friction])", "", False),
    S("friction_coulomb", "list", "N m", "joint Coulomb friction ([friction])", "", False),
    S("friction_smoothing_velocity", "float", "rad/s", "Coulomb smoothing scale", "", False),
    S(
        "friction_in_model",
        "bool",
        "-",
        "the models have the friction too (else the plant only)",
        "",
        False,
    ),
    S(
        "policies_sent",
        "list",
        "-",
        "per policy sent: decision step k, bytes, modelled bus time_s (acks included), encoding",
    ),
    S("rejected", "int", "message", "messages rejected by the transport and the nodes"),
    S("rejected_by_node", "dict", "message", "rejections per node and reason"),
    S("rejected_by_reason", "dict", "message", "transport rejections per reason", required=_T),
    S("versions", "dict", "-", "Python and package versions"),
    S("violation", "str", "-", "description of a Fact violation (only then)", required=False),
    S("acks", "bool", "-", "the link acknowledges transfers", required=_T),
    S("bitrate", "int", "bit/s", "nominal bit rate", required=_T),
    S("data_bitrate", "int|null", "bit/s", "CAN FD data-phase bit rate (null: classic)", "", _T),
    S("fd", "bool", "-", "CAN FD frames", required=_T),
    S("bus_load", "float", "-", "bus time / episode time", required=_T),
    S("bus_time_est_s", "float", "s", "bus time of the estimate frames", required=_T),
    S("bus_time_ctrl_s", "float", "s", "bus time of the policy frames", required=_T),
    S("bus_time_other_s", "float", "s", "bus time of other frames (acks, flow control)", "", _T),
    S("bus_time_source", "str", "-", "model (memory) or measured (can)", required=_T),
    S("episode_duration_s", "float", "s", "K·Ts", required=_T),
    S("frames_est", "int", "frame", "CAN frames of estimates", required=_T),
    S("frames_ctrl", "int", "frame", "CAN frames of policies", required=_T),
    S("frames_other", "int", "frame", "other CAN frames", required=_T),
    S("messages_est", "int", "message", "estimate messages the transport carried", required=_T),
    S("messages_ctrl", "int", "message", "policy messages the transport carried", required=_T),
    S("payload_bytes_est", "int", "byte", "payload bytes of estimates", required=_T),
    S("payload_bytes_ctrl", "int", "byte", "payload bytes of policies", required=_T),
    S("messages_receipt", "int", "message", "receipt messages the transport carried", "", _T),
    # the link (issue 10)
    S("fact1_settled_ok", "bool", "-", "d_est ≤ δ_est at every settled step"),
    S("settled_steps", "int", "step", "steps with nothing in flight and no desync"),
    S("max_d_est_in_flight", "float", "nat", "largest d_est at an unsettled step"),
    S("steps_in_flight_est", "int", "step", "steps with an estimate on its way"),
    S("retransmissions", "int", "message", "retransmitted messages, both directions"),
    S("retransmissions_est", "int", "message", "retransmitted estimates"),
    S("retransmissions_ctrl", "int", "message", "retransmitted policies"),
    S("late_policies", "int", "message", "policies that arrived after the step they start"),
    S(
        "expired_policies",
        "int",
        "message",
        "policy segments that arrived after their last step: answered REFUSED, never in force",
    ),
    S("authenticated", "bool", "-", "every message carried a MAC and freshness (a key)"),
    S("accepted_est", "int", "message", "estimates the operator accepted"),
    S("accepted_ctrl", "int", "message", "policies the robot accepted"),
    S("sent_est", "int", "message", "estimates sent, retransmissions included"),
    S("sent_ctrl", "int", "message", "policies sent, retransmissions included"),
    S("watchdog_steps", "int", "step", "steps the robot spent on the watchdog's safe action"),
    S("desync_events", "int", "-", "desyncs the nodes found"),
    S("desync_steps", "int", "step", "steps spent in a desync"),
    S("desync_max_steps", "int", "step", "longest desync"),
    S("desync_unresolved", "int", "-", "desyncs still open at the end"),
    S("replan_period_s", "float", "s", "decision period"),
    S("link", "str", "-", "link model: ideal (lockstep, the paper) or timed"),
    S("link_latency_s", "float|null", "s", "fixed latency of the timed link"),
    S("link_jitter_s", "float|null", "s", "uniform jitter of the timed link"),
    S("link_loss", "float|null", "-", "frame loss probability"),
    S("link_burst_length", "float|null", "frame", "mean loss burst length (Gilbert-Elliott)"),
    S("link_seed", "int|null", "-", "seed of the link's draws"),
    S("latency_est_s_mean", "float", "s", "mean latency of the delivered estimates"),
    S("latency_est_s_max", "float", "s", "largest latency of a delivered estimate"),
    S("latency_ctrl_s_mean", "float", "s", "mean latency of the delivered policies"),
    S("latency_ctrl_s_max", "float", "s", "largest latency of a delivered policy"),
    S("max_bus_time_ctrl_msg_s", "float", "s", "bus time of the longest policy message"),
    S("messages_lost", "int", "message", "messages the link lost"),
    S("messages_destroyed", "int", "message", "delivered by the link model, destroyed on the bus"),
    S("messages_lost_by_kind", "dict", "message", "lost messages per kind"),
    S("frames_lost", "int", "frame", "frames the link lost"),
    S("frames_link", "int", "frame", "frames the timed link sent", required=False),
    S(
        "messages_coalesced",
        "int",
        "message",
        "resends that found their earlier copy still waiting in the sender's queue",
        required=False,
    ),
    S("link_bus_time_s", "float", "s", "bus time the link model ran"),
    S("link_bus_load", "float", "-", "link bus time / episode time"),
)
del A, S

_BY_NAME = {f.name: f for f in EPISODE_ARRAYS}


def array_field(name: str) -> Field:
    return _BY_NAME[name]


def expected_shape(f: Field, dims: Mapping[str, int]) -> tuple[int, ...] | None:
    """The shape of array ``f`` for the sizes ``dims`` (``K``, ``C``, ``nx``, ``nu``,
    ``ny``); ``None`` for a size not given (that axis is not checked: -1 is returned)."""
    inner = f.shape.strip("[]").strip()
    if not inner:
        return ()
    out = []
    for part in inner.split(","):
        m = re.fullmatch(r"\s*(\w+)\s*(?:\+\s*(\d+))?\s*", part)
        if m is None:
            raise ValueError(f"bad shape {f.shape!r} of {f.name}")
        size = dims.get(m.group(1))
        out.append(-1 if size is None else size + int(m.group(2) or 0))
    return tuple(out)


def episode_dims(arrays: Mapping[str, Any]) -> dict[str, int]:
    """The sizes K, C, nx, nu, ny read off the arrays that define them."""
    dims: dict[str, int] = {}
    for name, axis, dim in (
        ("t", 0, "K"),
        ("ctrl_steps", 0, "C"),
        ("x_goal", 0, "nx"),
        ("msg_kind", 0, "M"),
    ):
        a = arrays.get(name)
        if a is not None and np.ndim(a) > axis:
            dims[dim] = int(np.shape(a)[axis])
    for name, dim in (("u", "nu"), ("y", "ny")):
        a = arrays.get(name)
        if a is not None and np.ndim(a) == 2:
            dims[dim] = int(np.shape(a)[1])
    return dims


def check_arrays(
    arrays: Mapping[str, Any], names: tuple[str, ...] | None = None, *, missing_ok: bool = False
) -> list[str]:
    """Problems of ``arrays`` against the record: missing arrays (unless ``missing_ok``)
    and wrong shapes, one line each (empty: all good). ``names``: check only these.
    Arrays the record does not know are not problems."""
    wanted = [f for f in EPISODE_ARRAYS if names is None or f.name in names]
    dims = episode_dims(arrays)
    problems = []
    for f in wanted:
        if f.name not in arrays:
            if not missing_ok:
                problems.append(f"array {f.name!r} {f.shape} is missing")
            continue
        want = expected_shape(f, dims)
        got = np.shape(arrays[f.name])
        if want is not None and (
            len(got) != len(want) or any(w not in (-1, g) for w, g in zip(want, got, strict=True))
        ):
            sizes = ", ".join(f"{k}={v}" for k, v in dims.items())
            exp = f.shape if -1 in want else f"{want} = {f.shape}"
            problems.append(f"array {f.name!r} has shape {got}, expected {exp} ({sizes})")
    return problems


_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "float": (float, int),
    "int": (int,),
    "bool": (bool,),
    "str": (str,),
    "dict": (dict,),
    "list": (list,),
}


def check_summary(summary: Mapping[str, Any]) -> list[str]:
    """Problems of ``summary`` against the record: required keys missing and values of
    the wrong type. Keys the record does not know are not problems."""
    problems = []
    for f in SUMMARY_KEYS:
        if f.name not in summary:
            if f.required:
                problems.append(f"summary key {f.name!r} ({f.shape}) is missing")
            continue
        v = summary[f.name]
        types = tuple(t for part in f.shape.split("|") for t in _JSON_TYPES.get(part, ()))
        if v is None and "null" in f.shape:
            continue
        bad_bool = isinstance(v, bool) and bool not in types
        if isinstance(v, np.generic):
            v = v.item()
        if not isinstance(v, types) or bad_bool:
            problems.append(f"summary key {f.name!r} is {type(v).__name__}, expected {f.shape}")
    return problems


README_MARKERS = {
    "arrays": ("<!-- record:episode-arrays -->", "<!-- /record:episode-arrays -->"),
    "summary": ("<!-- record:summary-keys -->", "<!-- /record:summary-keys -->"),
}


def _md(text: str) -> str:
    return text.replace("|", "\\|")


def markdown_table(which: str) -> str:
    """The README table of ``"arrays"`` (episode.npz) or ``"summary"`` (summary.json)."""
    if which == "arrays":
        head = "| array | shape | dtype | unit | meaning |\n|---|---|---|---|---|\n"
        rows = [
            f"| `{f.name}` | {f.shape} | {f.dtype} | {f.unit} | {_md(f.meaning)} |"
            for f in EPISODE_ARRAYS
        ]
    elif which == "summary":
        head = "| key | type | unit | meaning |\n|---|---|---|---|\n"
        rows = [
            f"| `{f.name}` | {_md(f.shape)} | {f.unit} | {_md(f.meaning)}"
            + ("" if f.required else " (not always written)")
            + " |"
            for f in SUMMARY_KEYS
        ]
    else:
        raise ValueError(which)
    return head + "\n".join(rows) + "\n"


def update_readme(text: str) -> str:
    """``text`` with the tables between the :data:`README_MARKERS` regenerated."""
    for which, (begin, end) in README_MARKERS.items():
        i, j = text.index(begin) + len(begin), text.index(end)
        text = text[:i] + "\n" + markdown_table(which) + text[j:]
    return text


if __name__ == "__main__":  # python -m evtele.sim.record README.md: regenerate the tables
    import sys
    from pathlib import Path

    path = Path(sys.argv[1] if len(sys.argv) > 1 else "README.md")
    path.write_text(update_readme(path.read_text()))
