"""Torque limits: the paper's arm has limits that never bind; a CAN run needs limits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evtele.cli import main
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import load_task

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


@pytest.mark.slow
def test_the_arms_torque_limits_leave_its_episode_bit_for_bit_unchanged() -> None:
    """The limits of reach.toml against none at all (the paper's arm), same seed.

    A shorter episode with the paper's noise window inside it; with u_max =
    1e3 instead, iLQG's trial rollouts hit the limit and this test fails.
    """
    task = load_task(PAPER)
    assert task.u_max == (1e4, 1e4)
    short = task.with_overrides(duration_s=8.0)
    limited = run_episode(short, 3).arrays
    free = run_episode(dataclasses.replace(short, u_max=None), 3).arrays
    assert limited.keys() == free.keys()
    for k in limited:
        nan_ok = np.asarray(limited[k]).dtype.kind in "fc"  # policy_encoding holds strings
        assert np.array_equal(limited[k], free[k], equal_nan=nan_ok), k
    assert np.max(np.abs(limited["u"])) < 1e-2 * 1e4


def test_a_can_run_refuses_a_robot_without_torque_limits(tmp_path, capsys) -> None:
    text = PAPER.read_text().replace("u_max = [1.0e4, 1.0e4]", "")
    assert "u_max" not in text.split("[security]")[0]
    p = tmp_path / "nolimit.toml"
    p.write_text(
        text.replace(
            'model = "two_link_arm"',
            f'model = "{SHIPPED_ROBOTS_DIR}/two_link_arm/two_link_arm.urdf"',
        )
    )
    rc = main(["run", "--task", str(p), "--transport", "can", "--duration", "0.05"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "needs a torque limit on every joint" in err and "[robot] u_max" in err
    assert err.count("\n") == 1


def _task_with(tmp_path, table: str):
    text = PAPER.read_text().split("[security]")[0] + "[security]\n" + table
    text = text.replace(
        'model = "two_link_arm"', f'model = "{SHIPPED_ROBOTS_DIR}/two_link_arm/two_link_arm.urdf"'
    )
    p = tmp_path / "sub" / "t.toml"
    p.parent.mkdir(exist_ok=True)
    p.write_text(text)
    return p


def test_security_table_of_a_task(tmp_path) -> None:
    from evtele.errors import ConfigError

    t = load_task(
        _task_with(
            tmp_path,
            'key_file = "keys/robot.key"\nmax_gain = 5e4\nmax_offset = 6e4\n'
            "watchdog_silence_s = 0.5\ndamping_time_s = 0.2\n",
        )
    )
    assert t.security == {
        "key_file": str(tmp_path / "sub" / "keys" / "robot.key"),  # relative to the task file
        "max_gain": 5e4,
        "max_offset": 6e4,
        "watchdog_silence_s": 0.5,
        "damping_time_s": 0.2,
    }
    assert load_task(PAPER).security == {"max_gain": 1e5, "max_offset": 1e5}
    for table, key in [
        ("max_gain = -1.0\n", "security.max_gain"),
        ("max_offset = 0.0\n", "security.max_offset"),
        ("watchdog_silence_s = nan\n", "security.watchdog_silence_s"),
        ('max_gain = "big"\n', "security.max_gain"),
        ("key_fiel = 'x'\n", "security.key_fiel"),
    ]:
        with pytest.raises(ConfigError) as ei:
            load_task(_task_with(tmp_path, table))
        assert key in str(ei.value), (table, str(ei.value))
