"""The watchdog's safe action holds every in-scope robot near its pose under gravity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evtele.control.policies import AffinePolicy
from evtele.control.safe import Watchdog, default_damping_time_s, policy_covers, safe_action
from evtele.errors import ConfigError
from evtele.sim.task import _default_start_goal

ROOT = Path(__file__).resolve().parents[1]
IN_SCOPE = [
    ln.strip()
    for ln in (ROOT / "tests" / "robots_in_scope.txt").read_text().splitlines()
    if ln.strip() and not ln.startswith("#")
]
HOLD_S = 2.0
V0 = 0.2  # rad/s (m/s) on every joint at the start: the robot is moving when the link drops


@pytest.mark.parametrize("name", IN_SCOPE)
def test_safe_action_holds_the_pose_for_2_s(robot_loader, name: str) -> None:
    robot = robot_loader(name)
    q0, _ = _default_start_goal(robot)  # a pose its torque limits can hold
    nq = robot.nq
    x0 = np.concatenate([q0, np.zeros(robot.nv)])
    n = int(round(HOLD_S / robot.ts_s))
    tau = default_damping_time_s(robot)

    def run(law, v0):
        x = x0.copy()
        x[nq:] = v0
        worst = 0.0
        for _ in range(n):
            u = law(x)
            assert np.all(np.abs(u) <= robot.u_max)  # clipped like every applied torque
            x = robot.step(x, u)
            if not np.all(np.isfinite(x)):
                return np.inf, np.inf
            worst = max(worst, float(np.max(np.abs(x[:nq] - q0))))
        return worst, float(np.max(np.abs(x[nq:])))

    # at rest it stays put; moving, it stops within about tau * v0 (Coriolis aside)
    drift_rest, v_rest = run(lambda x: safe_action(robot, x), 0.0)
    assert drift_rest < 1e-6 and v_rest < 1e-6, (drift_rest, v_rest)
    drift, v_end = run(lambda x: safe_action(robot, x), V0)
    assert drift <= 3.5 * tau * V0, drift
    assert v_end < 1e-4, v_end
    # without it the robot falls or coasts away: the safe action is what holds it
    g = np.abs(robot.gravity_torque(q0))
    if np.max(g) > 1e-3:
        drift_zero, _ = run(lambda x: np.zeros(robot.nu), 0.0)
        assert drift_zero > 10 * max(drift, 1e-3), (drift_zero, drift)
    drift_coast, _ = run(lambda x: robot.clip_torque(robot.gravity_torque(x[:nq])), V0)
    assert drift_coast > 3 * drift, (drift_coast, drift)


def test_damping_time_must_keep_the_euler_step_stable(robot_loader) -> None:
    robot = robot_loader("two_link_arm")
    x = np.array([0.1, 0.2, 0.3, 0.4])
    with pytest.raises(ConfigError, match="unstable"):
        safe_action(robot, x, damping_time_s=0.004)
    u = safe_action(robot, x, damping_time_s=0.5)
    M = robot.mass_matrix(x[:2])
    assert np.allclose(u, robot.gravity_torque(x[:2]) - M @ x[2:] / 0.5)


def _pol(k0: int, M: int) -> AffinePolicy:
    return AffinePolicy(k0=k0, F=np.zeros((M, 1, 2)), r=np.zeros((M, 1)), u_min=None, u_max=None)


def test_watchdog_engages_when_no_policy_covers_the_step() -> None:
    wd = Watchdog(ts_s=0.01)
    assert wd.check(0, None) == "no_policy"
    p = _pol(5, 10)  # covers 5 .. 14
    assert [policy_covers(p, k) for k in (4, 5, 14, 15)] == [False, True, True, False]
    assert wd.check(4, p) == "policy_not_started"
    assert wd.check(5, p) is None and wd.check(14, p) is None
    assert wd.check(15, p) == "policy_ended"
    held = _pol(3, 1)  # a constant-gain policy is held
    assert wd.check(10_000, held) is None
    assert wd.engaged_steps == 3
    assert wd.reasons == {"no_policy": 1, "policy_not_started": 1, "policy_ended": 1}


def test_watchdog_silence_rule_is_off_by_default_and_counts_steps() -> None:
    p = _pol(0, 1000)
    quiet = Watchdog(ts_s=0.01)
    assert all(quiet.check(k, p) is None for k in range(1000))  # the paper's silent link
    wd = Watchdog(ts_s=0.01, silence_s=0.5)  # 50 steps
    assert wd.check(50, p) is None and wd.check(51, p) == "silence"
    wd.heard(60)
    assert wd.check(110, p) is None and wd.check(111, p) == "silence"
    with pytest.raises(ConfigError, match="watchdog_silence_s"):
        Watchdog(ts_s=0.01, silence_s=0.0)
