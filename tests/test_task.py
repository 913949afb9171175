"""Task files: the shipped ones load; bad ones fail with one line naming the key."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from evtele.errors import ConfigError
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.task import default_task, find_tasks, load_task

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def test_paper_task_is_sec_iv():
    t = load_task(PAPER)
    assert t.n_steps == 2000 and t.ts_s == 0.01 and t.replan_every == 100
    assert t.x0 == pytest.approx((0.0, 3.141592653589793, 0.0, 0.0))
    assert t.x_goal == pytest.approx((1.5707963267948966, 0.0, 0.0, 0.0))
    assert t.delta_est == 10.0 and t.delta_ctrl == 1e-6
    assert t.process_std == (2e-4,) * 4 and t.measurement_std == (0.01, 0.01)
    assert t.terminal_weights == (1e4, 1e4, 1e3, 1e3) and t.control_weight == (1e-4, 1e-4)
    (w,) = t.noise_windows
    assert (w.start_s, w.end_s, w.scale, w.robot_knows) == (6.0, 12.0, 50.0, True)
    assert t.solver["max_iters"] == 20


def test_every_shipped_task_loads():
    tasks = find_tasks()
    assert {"two_link_arm", "ur5", "panda"} <= set(tasks)
    for files in tasks.values():
        for f in files:
            t = load_task(f)
            r = t.load_robot()
            assert len(t.x0) == r.nx == len(t.x_goal)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "t.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "old,new,key",
    [
        ("delta_est = 10.0", "delta_est = -1.0", "triggers.delta_est"),
        ("delta_ctrl = 1e-6", "delta_ctrl = -1e-6", "triggers.delta_ctrl"),
        ("process_std = 2e-4", "proces_std = 2e-4", "noise.proces_std"),
        (
            "x_goal = [1.5707963267948966, 0.0, 0.0, 0.0]",
            "x_goal = [1.57, 0.0, 0.0]",
            "scenario.x_goal",
        ),
        ("x_goal = [1.5707963267948966, 0.0, 0.0, 0.0]", "", "scenario.x_goal"),
        ('law = "predicted"', 'law = "psychic"', "control.law"),
        ("ts_s = 0.01", "ts_s = 0", "robot.ts_s"),
        ('model = "two_link_arm"', 'model = "no_such_robot"', "robot.model"),
        ("[cost]", "[costs]", "costs"),
    ],
)
def test_bad_task_names_the_key(tmp_path, old, new, key):
    text = PAPER.read_text()
    assert old in text
    p = _write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(ConfigError) as ei:
        load_task(p)
    msg = str(ei.value)
    assert key in msg and "\n" not in msg, msg


def test_misspelt_key_suggests_the_right_one(tmp_path):
    p = _write(tmp_path, PAPER.read_text().replace("delta_est = 10.0", "delta_ets = 10.0"))
    with pytest.raises(ConfigError, match="did you mean 'delta_est'"):
        load_task(p)


def test_missing_task_file():
    with pytest.raises(ConfigError, match="does not exist"):
        load_task("no/such/task.toml")


def test_default_task_for_any_robot_in_scope():
    t = default_task("double_pendulum")
    r = t.load_robot()
    assert len(t.x0) == r.nx and len(t.x_goal) == r.nx
    assert t.x_goal != t.x0


def test_override_is_validated():
    t = load_task(PAPER)
    with pytest.raises(ConfigError, match="delta_est"):
        t.with_overrides(delta_est=-3.0)
    assert t.with_overrides(delta_est=2.0).delta_est == 2.0


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["run", "--task", "no/such.toml"], "does not exist"),
        (["run", "--robot", "solo12"], "solo12"),
        (["run", "--robot", "definitely_not_a_robot"], "definitely_not_a_robot"),
        (["run", "--delta-est", "-1"], "delta_est"),
    ],
)
def test_cli_errors_are_one_line_without_traceback(argv, needle):
    r = subprocess.run(
        [sys.executable, "-m", "evtele.cli", *argv], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr and needle in lines[0], r.stderr
