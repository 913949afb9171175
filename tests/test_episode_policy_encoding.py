"""Episodes with compact policies: the operator triggers on, and adopts, what the robot decodes."""

from __future__ import annotations

import numpy as np
import pytest

from evtele.nodes.convert import policy_from_wire, policy_msg
from evtele.policy_codec import make_encoding
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import build_setup, run_closed_loop
from evtele.sim.task import NoiseWindow, load_task

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def _task(encoding: str, duration_s: float = 3.0, **kw):
    return load_task(PAPER).with_overrides(
        duration_s=duration_s,
        replan_period_s=0.5,
        noise_windows=(NoiseWindow(duration_s / 3, 2 * duration_s / 3, 50.0, True),),
        policy_encoding=encoding,
        **kw,
    )


def _run(task):
    setup = build_setup(task, 3)
    op, rn = setup.operator, setup.robot
    held = []

    def on_step(k, *_):
        # what the robot holds is, array for array, what the operator evaluates J on
        assert (rn.policy is None) == (op.policy is None)
        if rn.policy is not None:
            held.append(
                np.array_equal(rn.policy.F, op.policy.F)
                and np.array_equal(rn.policy.r, op.policy.r)
            )

    res = run_closed_loop(setup, on_step=on_step)
    return setup, res, held


@pytest.mark.parametrize("encoding", ["knots16z", "auto"])
def test_compact_episode_keeps_fact2_on_what_the_robot_holds(encoding: str) -> None:
    task = _task(encoding, delta_ctrl=1e-6)
    setup, res, held = _run(task)
    a, s = res.arrays, res.summary
    assert held and all(held)
    assert s["fact2_ok"] and s["fact1_ok"] and s["predictors_agree"]
    sent = a["gamma_ctrl"] == 1
    assert a["bytes_ctrl_msg"][sent].max() < 0.25 * (20 + 4 * 300 * 2 * 5)  # full M=300: 12 kB
    assert all(e.startswith("knots") for e in a["policy_encoding"][sent])
    assert sum(s["policy_encodings_sent"].values()) == s["n_ctrl"]
    assert [p["bytes"] for p in s["policies_sent"]] == a["bytes_ctrl_msg"][sent].tolist()
    assert all(p["bus_time_s"] > 0 for p in s["policies_sent"])
    # J_exec at the last sending decision is the cost of the decoded policy the robot holds
    c = int(np.flatnonzero(sent)[-1])
    k = int(a["ctrl_steps"][c])
    J = setup.operator.controller.cost_of(setup.robot.policy, k, a["x_check"][k])
    assert J == a["J_exec"][c]


def test_trigger_compares_decoded_policies() -> None:
    """At a decision that does not send, J_new is J of the decoded compact pi_k, not of pi_k."""
    task = _task("knots16z", delta_ctrl=1e3)  # only the first decision sends
    setup = build_setup(task, 3)
    op = setup.operator
    designed = {}
    design = op.controller.design

    def recording_design(k, x):
        pol = design(k, x)
        designed[k] = (pol, np.array(op.controller.last_result.xs), np.array(x))
        return pol

    op.controller.design = recording_design
    a = run_closed_loop(setup).arrays
    assert a["gamma_ctrl"].tolist() == [1] + [0] * (len(a["ctrl_steps"]) - 1)
    c = len(a["ctrl_steps"]) - 1
    k = int(a["ctrl_steps"][c])
    pol, xs, x = designed[k]
    codec = setup.transport.codec
    decoded = codec.preview(policy_msg(pol, x_ref=xs), make_encoding("knots16z"))
    J_decoded = op.controller.cost_of(policy_from_wire(decoded, op.u_min, op.u_max), k, x)
    J_plain = op.controller.cost_of(pol, k, x)
    assert a["J_new"][c] == J_decoded != J_plain
    assert a["d_ctrl_trigger"][c] == abs(J_decoded - a["J_exec"][c])


def test_full_encoding_is_todays_wire() -> None:
    task = _task("full", duration_s=1.0)
    _, res, held = _run(task)
    a = res.arrays
    sent = a["gamma_ctrl"] == 1
    M = task.n_steps - a["ctrl_steps"][sent]
    assert a["bytes_ctrl_msg"][sent].tolist() == (20 + 4 * M * 2 * 5).tolist()
    assert set(a["policy_encoding"][sent]) == {"full"} and all(held)


def test_a_compact_policy_takes_effect_sooner_on_a_timed_link() -> None:
    from evtele.sim.episode import run_episode
    from evtele.transport.link import LinkSettings

    lead = {}
    for encoding in ("full", "knots16z"):
        a = run_episode(_task(encoding, duration_s=2.0), 1, link=LinkSettings(kind="timed")).arrays
        first = int(np.flatnonzero(a["gamma_ctrl"])[0])
        lead[encoding] = int(a["k_valid_ctrl"][first] - a["ctrl_steps"][first])
    # 200 steps of the arm: 8,020 B in full, about 0.3 s at 500 kbit/s; compact about 1 kB
    assert lead["full"] >= 20 and 0 <= lead["knots16z"] <= lead["full"] // 2, lead
