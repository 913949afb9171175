"""An episode over the virtual CAN bus is the same episode as in memory.

Both transports go through the same codec, so with the same seed every
logged array must be equal; can.log must hold exactly the messages of the
episode, and they must decode to what was sent.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import NoiseWindow, load_task
from evtele.transport.can import read_can_log
from evtele.transport.link import LinkSettings
from evtele.wire import EstimateMsg, PolicyMsg


def _arm_task():
    t = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    return t.with_overrides(
        duration_s=3.0,
        replan_period_s=0.5,
        delta_est=2.0,
        noise_windows=(NoiseWindow(1.0, 2.0, 50.0, True),),
    )


def _ur5_task():
    # the shipped UR5 task: 12-dimensional estimates, policies of up to 300 steps
    return load_task(SHIPPED_ROBOTS_DIR / "ur5" / "reach.toml").with_overrides(delta_est=2.0)


CASES = [
    pytest.param(_arm_task, False, id="arm-classic"),
    pytest.param(_arm_task, True, id="arm-fd"),
    pytest.param(_ur5_task, False, id="ur5-classic"),
    pytest.param(_ur5_task, True, id="ur5-fd"),
]


@pytest.mark.parametrize("make_task,fd", CASES)
def test_can_episode_equals_memory_episode_and_its_log(tmp_path, make_task, fd):
    task = make_task()
    mem = run_episode(task, 7)
    can = run_episode(
        task,
        7,
        transport="can",
        transport_options={"fd": fd},
        out_dir=tmp_path,
        link=LinkSettings("ideal"),  # the CAN transport's own default is the timed link
    )
    assert set(mem.arrays) == set(can.arrays)
    for key, a in mem.arrays.items():
        np.testing.assert_array_equal(a, can.arrays[key], err_msg=key)
    s = can.summary
    assert s["n_est"] > 0 and s["n_ctrl"] > 0
    assert s["rejected"] == 0 and s["fact1_ok"] and s["fact2_ok"]
    assert s["frames_est"] > 0 and s["frames_ctrl"] > 0 and s["bus_load"] > 0
    assert json.loads((tmp_path / "summary.json").read_text())["fd"] is fd

    # can.log holds exactly the episode's messages, and they decode to what was sent
    msgs = read_can_log(tmp_path / "can.log")
    est = [m for m in msgs if isinstance(m, EstimateMsg)]
    pol = [m for m in msgs if isinstance(m, PolicyMsg)]
    assert len(est) == s["n_est"] and len(pol) == s["n_ctrl"]
    a = can.arrays
    sent_steps = np.flatnonzero(a["gamma_est"])
    assert [m.step for m in est] == sent_steps.tolist()
    for m, k in zip(est, sent_steps, strict=True):
        # the robot adopts the decoded estimate, so the log equals the logged belief
        np.testing.assert_array_equal(m.mean, a["x_hat"][k])
        np.testing.assert_array_equal(m.cov, a["P_hat"][k])
    pol_steps = a["ctrl_steps"][a["gamma_ctrl"] == 1]
    assert [m.k0 for m in pol] == pol_steps.tolist()
    assert [m.horizon for m in pol] == (task.n_steps - pol_steps).tolist()
