"""The same nodes, unchanged, run a KF + LQR on a linear double integrator."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from linear_fixtures import double_integrator_setup

from evtele.control import LQRController
from evtele.estimation import KalmanFilter
from evtele.nodes import OperatorNode, RobotNode
from evtele.sim.episode import run_closed_loop

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "linear_double_integrator.py"


def _setup(seed, delta_est, delta_ctrl=1e-6, steps=600):
    return double_integrator_setup(
        n_steps=steps, replan_every=100, delta_est=delta_est, delta_ctrl=delta_ctrl, seed=seed
    )


def test_the_nodes_are_the_generic_ones():
    s = _setup(0, 1.0)
    assert type(s.robot) is RobotNode and type(s.operator) is OperatorNode
    assert isinstance(s.robot.estimator, KalmanFilter)
    assert isinstance(s.operator.controller, LQRController)


@pytest.mark.parametrize("delta_est", [0.0, 0.5, 2.0, 8.0])
def test_facts_hold_with_kf_and_lqr(delta_est):
    for seed in range(5):
        res = run_closed_loop(_setup(seed, delta_est))
        s, a = res.summary, res.arrays
        assert s["fact1_ok"] and s["fact2_ok"] and s["predictors_agree"]
        assert np.all(a["d_est"] <= delta_est)
        if delta_est == 0.0:
            assert s["R_est"] == 1.0 and s["P_est"] == 0.0
        else:
            assert s["R_est"] < 0.2
        # a constant-gain LQR does not change between decisions: sent once
        assert s["n_ctrl"] == 1
        assert s["final_error"] < 0.2 * s["start_goal_distance"]


def test_example_script_runs():
    r = subprocess.run(
        [sys.executable, str(EXAMPLE), "--steps", "300"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "KF + LQR" in r.stdout and "Fact 1: True, Fact 2: True" in r.stdout


def test_the_robots_predictor_input_follows_every_change_of_its_record() -> None:
    """input_for_predictor answers a repeated question from its memo, and only then: a new
    segment, a corrected one, a new copy or another timeline give the new input."""
    from evtele.control.policies import AffinePolicy
    from evtele.nodes.timeline import PolicyTimeline
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import build_setup
    from evtele.sim.task import load_task

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    rn = build_setup(task.with_overrides(duration_s=0.2), 0).robot
    k = rn.p_check.k
    zero = rn.input_for_predictor(k)
    assert rn.input_for_predictor(k) is zero and not zero.any()  # no policy yet: the memo
    pol = AffinePolicy(0, np.zeros((5, 2, 4)), np.full((5, 2), 0.25))
    rn.timeline.add(0, 0, 0, pol)
    assert np.array_equal(rn.input_for_predictor(k), [0.25, 0.25])
    rn.timeline.correct(0, 0, None)  # removed again: zero torque
    assert not rn.input_for_predictor(k).any()
    other = PolicyTimeline(2)
    other.add(0, 0, 0, AffinePolicy(0, np.zeros((5, 2, 4)), np.full((5, 2), -0.5)))
    other.correct(0, 0, 0)  # the same switch step: a change of the record all the same
    assert other.version == rn.timeline.version
    rn.timeline = other  # another record at the same version as the first
    assert np.array_equal(rn.input_for_predictor(k), [-0.5, -0.5])
    rn.p_check = rn.p_check.with_step(k)  # a new copy (same numbers): asked again
    assert np.array_equal(rn.input_for_predictor(k), [-0.5, -0.5])
