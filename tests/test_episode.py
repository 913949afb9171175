"""The event-based architecture end to end (Sec. III): Facts 1 and 2, the
predictor copy, the periodic baseline, the paper's scenario."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import NoiseWindow, default_task, load_task
from evtele.triggers import EstimationTrigger

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def short_arm_task(duration_s: float = 3.0, **kw):
    """The paper's task on a short horizon: the 50x window moved to the middle
    third and replanning every 0.5 s, so that a few seconds show every regime."""
    t = load_task(PAPER)
    return t.with_overrides(
        duration_s=duration_s,
        replan_period_s=0.5,
        noise_windows=(NoiseWindow(duration_s / 3, 2 * duration_s / 3, 50.0, True),),
        **kw,
    )


def _check_facts(res, delta_est, delta_ctrl):
    a, s = res.arrays, res.summary
    assert np.all(a["d_est"] <= delta_est), (a["d_est"].max(), delta_est)
    assert np.all(a["d_ctrl"] <= delta_ctrl), (a["d_ctrl"].max(), delta_ctrl)
    assert s["fact1_ok"] and s["fact2_ok"]
    assert s["predictors_agree"], s["predictor_mismatches"]
    # the trigger really fired whenever the signal reached the threshold (12), (16)
    assert np.array_equal(a["gamma_est"] == 1, a["d_est_trigger"] >= delta_est)
    assert np.array_equal(a["gamma_ctrl"] == 1, a["d_ctrl_trigger"] >= delta_ctrl)
    # and without a transmission the value after the decision is the trigger signal
    quiet = a["gamma_est"] == 0
    np.testing.assert_array_equal(a["d_est"][quiet], a["d_est_trigger"][quiet])


@pytest.mark.parametrize("delta_est,delta_ctrl", [(0.5, 1e-6), (2.0, 1e-4), (10.0, 1e-2)])
def test_facts_hold_on_every_step_of_the_arm(delta_est, delta_ctrl):
    task = short_arm_task(delta_est=delta_est, delta_ctrl=delta_ctrl)
    for seed in range(20):
        res = run_episode(task, seed)
        _check_facts(res, delta_est, delta_ctrl)


def test_facts_hold_on_a_second_robot():
    task = default_task("double_pendulum", duration_s=1.0, delta_est=2.0, delta_ctrl=1e-5)
    for seed in range(20):
        res = run_episode(task, seed)
        _check_facts(res, 2.0, 1e-5)


def test_periodic_baseline_sends_everything():
    res = run_episode(short_arm_task(delta_est=0.0, delta_ctrl=0.0), seed=3)
    s = res.summary
    assert s["R_est"] == 1.0 and s["P_est"] == 0.0
    assert s["R_ctrl"] == 1.0 and s["P_ctrl"] == 0.0
    assert s["fact1_ok"] and s["fact2_ok"]


def test_rate_falls_and_error_stays_bounded_as_delta_est_grows():
    deltas = [0.0, 0.5, 2.0, 10.0, 50.0]
    R, P = [], []
    for d in deltas:
        rs = [run_episode(short_arm_task(delta_est=d), seed).summary for seed in range(6)]
        R.append(np.mean([s["R_est"] for s in rs]))
        P.append(np.mean([s["P_est"] for s in rs]))
    assert R[0] == 1.0 and P[0] == 0.0
    assert all(R[i + 1] <= R[i] for i in range(len(R) - 1)), R
    assert all(p <= d for p, d in zip(P, deltas, strict=True)), (P, deltas)
    assert R[-1] < 0.5 * R[0], R


def test_episode_is_reproduced_from_its_seed():
    t = short_arm_task(duration_s=1.5)
    a = run_episode(t, 11).arrays
    b = run_episode(t, 11).arrays
    c = run_episode(t, 12).arrays
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["x_true"], c["x_true"])


def test_estimated_control_law_applies_the_policy_at_the_estimate():
    """(20) u_k = pi~(k, x_hat_k) against (19) u_k = pi~(k, x_check_k): with periodic
    estimates x_check_k = x_hat_k and the two laws apply the same inputs; with events
    the prediction lags the estimate between messages and the inputs differ."""
    for delta_est, same in ((0.0, True), (10.0, False)):
        pred = run_episode(short_arm_task(delta_est=delta_est), 0)
        est = run_episode(short_arm_task(delta_est=delta_est, control_law="estimated"), 0)
        assert est.summary["control_law"] == "estimated"
        assert np.array_equal(pred.arrays["u"], est.arrays["u"]) is same, delta_est
        assert est.summary["fact1_ok"] and est.summary["predictors_agree"]


@pytest.mark.slow
def test_paper_scenario_reaches_the_goal_with_event_driven_communication(tmp_path):
    """Sec. IV, Figs. 5-6: few estimates in 0-6 s, more in 6-12 s, and control
    decisions that lag the estimates and grow toward the end ("delayed
    decision making"): the same estimate rate across 6-12 s produces a
    control signal that rises as the remaining horizon shrinks."""
    task = load_task(PAPER)
    rate_early, rate_noisy = [], []
    t_est, t_ctrl = [], []
    d_mid, d_late = [], []
    for seed in range(6):
        res = run_episode(task, seed, out_dir=tmp_path / f"s{seed}" if seed == 0 else None)
        a, s = res.arrays, res.summary
        assert s["fact1_ok"] and s["fact2_ok"] and s["predictors_agree"]
        # the arm reaches the goal: small next to the start-goal distance
        assert s["final_error"] < 0.05 * s["start_goal_distance"], s["final_error"]
        t = a["t"]
        rate_early.append(a["gamma_est"][t < 6.0].mean())
        rate_noisy.append(a["gamma_est"][(t >= 6.0) & (t < 12.0)].mean())
        t_est.extend(t[a["gamma_est"] == 1])
        tc = a["ctrl_steps"] * task.ts_s
        sent = (a["gamma_ctrl"] == 1) & (tc > 0)
        t_ctrl.extend(tc[sent])
        # no policy after the first one before the noise starts
        assert not np.any(sent & (tc < 6.0)), tc[sent]
        d = a["d_ctrl_trigger"]
        d_mid.append(np.mean(np.log10(d[(tc >= 7.0) & (tc <= 9.0)])))
        d_late.append(np.mean(np.log10(d[(tc >= 10.0) & (tc <= 12.0)])))
    summary = json.loads((tmp_path / "s0" / "summary.json").read_text())
    assert summary["task"] == task.name
    # few estimates in 0-6 s, more in 6-12 s (Figs. 5, 6)
    assert np.mean(rate_noisy) > 0.05 and np.mean(rate_noisy) > 3 * np.mean(rate_early), (
        rate_early,
        rate_noisy,
    )
    # control updates happen, later than the estimates that cause them
    assert len(t_ctrl) >= 3, t_ctrl
    assert np.mean(t_ctrl) > np.mean(t_est), (np.mean(t_ctrl), np.mean(t_est))
    # and the control signal grows toward the end, at an unchanged estimate rate
    assert np.mean(d_late) > np.mean(d_mid) + 0.5, (d_mid, d_late)


def test_episode_files_are_complete(tmp_path):
    res = run_episode(short_arm_task(duration_s=1.0), 0, out_dir=tmp_path)
    with np.load(tmp_path / "episode.npz") as z:
        need = {
            "t",
            "x_true",
            "x_hat",
            "P_hat",
            "x_check",
            "P_check",
            "u",
            "gamma_est",
            "d_est_trigger",
            "d_est",
            "ctrl_steps",
            "gamma_ctrl",
            "d_ctrl_trigger",
            "d_ctrl",
            "J_exec",
            "bytes_est_msg",
            "bytes_ctrl_msg",
        }
        assert need <= set(z.files)
        K = len(z["t"])
        assert z["x_true"].shape[0] == K + 1 and z["x_hat"].shape[0] == K
        for k in need - {"x_true"}:
            np.testing.assert_array_equal(z[k], res.arrays[k])
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in (
        "R_est",
        "P_est",
        "R_ctrl",
        "P_ctrl",
        "max_d_est",
        "max_d_ctrl",
        "fact1_ok",
        "fact2_ok",
        "final_error",
        "realized_cost",
        "n_est",
        "n_ctrl",
        "bytes_est",
        "bytes_ctrl",
        "wall_time_s",
        "delta_est",
        "delta_ctrl",
        "seed",
        "task",
        "versions",
    ):
        assert key in s, key
    assert not list(tmp_path.glob(".*")), "temporary files left behind"


class _MuteTrigger(EstimationTrigger):
    """A broken trigger that never sends: the episode's own check must catch it."""

    def decide(self, p_hat, p_pred):
        return False, self.signal(p_hat, p_pred)


def test_an_episode_that_breaks_fact1_says_so_loudly(capsys):
    from evtele.sim.episode import build_setup, run_closed_loop

    setup = build_setup(short_arm_task(delta_est=0.5), seed=0)
    setup.robot.trigger = _MuteTrigger(0.5, setup.robot.trigger.divergence)
    res = run_closed_loop(setup)
    s = res.summary
    assert not s["fact1_ok"] and s["fact2_ok"]
    assert s["max_d_est"] > 0.5
    assert "FACT VIOLATION" in s["violation"]
    err = capsys.readouterr().err
    assert "FACT VIOLATION" in err and "fact1_ok=False" in err
