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
        assert np.array_equal(limited[k], free[k], equal_nan=True), k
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
