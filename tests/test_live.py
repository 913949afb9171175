"""Live operation (issue 16): the two nodes as processes, in real time, over a shared bus.

The bus is a python-can-remote bridge on 127.0.0.1 (SocketCAN's vcan cannot be
created here). These tests assert behaviour, never speed: the processes end
cleanly, the logs merge into an episode folder that the plot and the replay
read, the Facts are decided on the merged logs, the message counts are those
of the simulator's range, and a killed peer leaves the other node to end
with its log. Every process a test starts is ended by the launcher's
``close`` even when the test fails. Timing is measured by tools/bench_live.py.
"""

from __future__ import annotations

import json
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from evtele.cli import main as cli_main
from evtele.errors import ConfigError
from evtele.live.clock import DeadlineLog, StepClock
from evtele.live.common import BusOptions, live_link, read_side_log, write_side_log
from evtele.live.launch import LiveRun
from evtele.live.merge import merge_logs
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import load_task

pytestmark = pytest.mark.timeout(300)

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
DURATION_S = 2.0


def _task(duration_s: float = DURATION_S):
    return load_task(TASK).with_overrides(duration_s=duration_s)


def _node_args(duration_s: float, seed: int = 0) -> list[str]:
    return ["--task", str(TASK), "--duration", str(duration_s), "--seed", str(seed)]


@pytest.fixture(scope="module")
def live_episode(tmp_path_factory):
    """``evtele live`` on the paper scenario, 2 s, seed 0 (in this process: its launcher
    ends the bridge and both nodes whatever happens)."""
    out = tmp_path_factory.mktemp("live") / "ep"
    code = cli_main(["live", *_node_args(DURATION_S), "--out", str(out)])
    return code, out


def test_live_episode_merges_both_logs_and_checks_the_facts(live_episode):
    code, out = live_episode
    assert code == 0
    K = int(round(DURATION_S / 0.01))
    with np.load(out / "episode.npz") as z:
        A = {k: z[k] for k in z.files}
    s = json.loads((out / "summary.json").read_text())
    # both sides' logs, merged step by step
    assert A["x_true"].shape == (K + 1, 4) and A["x_check"].shape == (K, 4)
    assert A["robot_step_compute_s"].shape == (K,) == A["operator_missed_deadline"].shape
    assert np.all(A["robot_step_compute_s"] > 0) and np.all(A["operator_step_compute_s"] > 0)
    for key in (
        "missed_deadlines_robot",
        "missed_deadlines_operator",
        "step_compute_p99_s_robot",
        "step_compute_p99_s_operator",
    ):
        assert key in s
    assert s["complete"] and s["steps_merged"] == K
    # decided on the merged logs by the simulator's own summary
    assert s["fact1_settled_ok"] and s["fact2_ok"] and s["predictors_agree"]
    assert "violation" not in s
    assert s["settled_steps"] > K // 2
    # it ran against the wall clock: it cannot be faster than real time
    assert s["wall_time_s"] >= DURATION_S - 0.02
    # the robot ran the operator's policy, not its watchdog
    assert s["accepted_ctrl"] >= 1 and s["watchdog_steps"] < K // 4
    assert (out / "can.log").stat().st_size > 0


def test_live_message_counts_are_in_the_simulators_range(live_episode):
    _, out = live_episode
    s = json.loads((out / "summary.json").read_text())
    opts = BusOptions(url="ws://unused/").transport_options()
    task = _task()
    ref = run_episode(task, 0, transport="memory", transport_options=opts, link=live_link(task))
    sim = ref.summary
    assert sim["n_ctrl"] <= s["n_ctrl"] <= sim["n_ctrl"] + 2
    assert abs(s["n_est"] - sim["n_est"]) <= max(3, sim["n_est"] // 2)
    assert s["sent_ctrl"] <= sim["sent_ctrl"] + 3  # resends only if a receipt was late
    # the same plant noise for the same seed: the estimates describe the same robot
    assert np.array_equal(np.load(out / "episode.npz")["y"][:3], ref.arrays["y"][:3])


def test_plot_and_replay_read_the_merged_folder(live_episode):
    _, out = live_episode
    assert cli_main(["plot", str(out)]) == 0
    assert (out / "episode.png").stat().st_size > 0
    assert cli_main(["replay", str(out)]) == 0
    assert (out / "replay.html").stat().st_size > 0


def test_merge_finds_predictors_that_disagree_at_a_settled_step(live_episode, tmp_path):
    _, out = live_episode
    for side in ("robot", "operator"):
        shutil.copytree(out / side, tmp_path / side)
    A, meta = read_side_log(tmp_path / "operator", "operator")
    with np.load(out / "episode.npz") as z:
        settled = (z["in_flight_est"] == 0) & (z["in_flight_ctrl"] == 0) & (z["desync"] == 0)
    k = int(np.flatnonzero(settled)[-1])
    A["x_check"][k, 0] += 1e-9  # what the robot's copy does not hold
    write_side_log(tmp_path / "operator", "operator", A, meta)
    s = merge_logs(_task(), tmp_path / "robot", tmp_path / "operator", tmp_path / "m").summary
    assert not s["predictors_agree"] and s["predictor_mismatches"] == 1
    assert "violation" in s


def _run_and_kill(tmp_path: Path, victim: str, robot_args: list[str] = ()):
    duration = 2.0
    with LiveRun(
        _task(duration), tmp_path, _node_args(duration), robot_args=list(robot_args)
    ) as run:
        run.start()
        time.sleep(0.5 + 0.7)  # the start lead, then 0.7 s of the episode
        run.children[victim].proc.send_signal(signal.SIGKILL)
        codes = run.wait(duration + 60.0)
    return codes


def test_killed_operator_leaves_the_robot_held_by_its_watchdog(tmp_path):
    codes = _run_and_kill(tmp_path, "operator", ["--watchdog-silence", "0.2"])
    assert codes["operator"] == -signal.SIGKILL
    assert codes["robot"] == 0
    A, meta = read_side_log(tmp_path / "robot", "robot")
    assert meta["complete"] and meta["stopped_by_signal"] is None
    K = meta["n_steps"]
    # from 0.2 s after the kill on (at the latest), the safe action holds the arm
    assert A["watchdog"][int(0.6 * K) :].all()
    assert np.abs(A["x_true"][-1, 2:]).max() < 0.05  # joint velocities, rad/s
    assert not (tmp_path / "operator" / "operator.json").exists()


def test_killed_robot_leaves_the_operator_to_end_cleanly(tmp_path):
    codes = _run_and_kill(tmp_path, "robot")
    assert codes["robot"] == -signal.SIGKILL
    assert codes["operator"] == 0
    A, meta = read_side_log(tmp_path / "operator", "operator")
    assert meta["complete"] and meta["steps_run"] == meta["n_steps"]
    assert A["operator_step_compute_s"].shape == (meta["n_steps"],)


def test_deadline_log_flags_a_late_phase_and_not_an_early_one():
    log = DeadlineLog(2)
    late = StepClock(time.monotonic() - 1.0, 0.01, (0.0,), log)  # step 0 was due 1 s ago
    late.phase(0, 0)
    late.done()
    assert log.missed[0] == 1 and log.lateness_s[0] >= 1.0
    log2 = DeadlineLog(1)
    clock = StepClock(time.monotonic(), 60.0, (0.0,), log2)
    clock.phase(0, 0)
    clock.done()
    assert log2.missed[0] == 0 and log2.compute_s[0] < 60.0
    assert log.stats("robot", 1)["missed_deadlines_robot"] == 1


def test_a_node_without_a_bus_says_which_flags_to_give(capsys):
    assert cli_main(["robot", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "--bus ws://127.0.0.1:PORT/" in err and "--can-channel" in err
    with pytest.raises(ConfigError):
        BusOptions(url="ws://127.0.0.1:1/", channel="vcan0")


def test_socketcan_live_transport():
    if not Path("/sys/class/net/vcan0").exists():
        pytest.skip(
            "no vcan0: SocketCAN's vcan cannot be created on this machine "
            "(elsewhere: modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)"
        )
    from evtele.estimation.belief import Gaussian
    from evtele.live.bus import LiveCanTransport
    from evtele.nodes.convert import estimate_msg

    r = LiveCanTransport("robot", channel="vcan0")
    o = LiveCanTransport("operator", channel="vcan0")
    try:
        r.endpoint("robot").send(estimate_msg(Gaussian(np.zeros(4), np.eye(4), 7)))
        deadline = time.monotonic() + 10.0
        got: list = []
        while not got and time.monotonic() < deadline:
            got = o.endpoint("operator").receive()
            time.sleep(0.01)
        assert got and got[0].step == 7
    finally:
        r.close()
        o.close()


def _sizes(folder: Path, side: str, kind: str) -> set[int]:
    """The wire sizes of the ``kind`` messages that ``side`` sent."""
    _, meta = read_side_log(folder / side, side)
    return {int(n) for (k, *_), _, n in meta["messages"]["sent"] if k == kind}


def test_an_authenticated_live_episode_keeps_each_sides_freshness_in_its_own_process(
    tmp_path, live_episode
):
    """With ``[security] key_file`` each node authenticates with its own side of the key:
    both processes run at once, each holding (and locking) only its freshness file, and
    every message on the bus carries the MAC and freshness trailer."""
    from evtele.security.secoc import TRAILER_BYTES

    key = tmp_path / "link.key"
    assert cli_main(["keygen", str(key)]) == 0
    text = TASK.read_text().replace("[security]\n", f'[security]\nkey_file = "{key}"\n', 1)
    task_file = tmp_path / "reach.toml"
    task_file.write_text(text)
    out = tmp_path / "ep"
    args = ["--task", str(task_file), "--duration", str(DURATION_S), "--seed", "0"]
    assert cli_main(["live", *args, "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["fact1_settled_ok"] and s["predictors_agree"]
    assert s["accepted_ctrl"] >= 1
    # each side's counters were kept, in its own file
    state = Path(str(key) + ".state")
    assert (state / "robot.json").stat().st_size > 0
    assert (state / "operator.json").stat().st_size > 0
    # each side verified what the other sent: nothing was refused
    for side in ("robot", "operator"):
        _, meta = read_side_log(out / side, side)
        assert meta["transport"]["rejected"] == 0, meta["transport"]["rejected_by_reason"]
    # every receipt paid for its trailer (the unauthenticated episode's sizes + trailer)
    plain = _sizes(live_episode[1], "robot", "receipt")
    assert plain and _sizes(out, "robot", "receipt") == {n + TRAILER_BYTES for n in plain}
