"""``evtele run --robot NAME`` for every robot in scope; a clear refusal for the rest.

The robots in scope (example-robot-data names with a fixed base and ``nq == nv``)
are those in ``tests/robots_in_scope.txt``, which ``tools/list_robots.py``
generates from :func:`evtele.robot.in_scope_robots`. Computing that list loads
every robot of example-robot-data, about a minute, so it is not done when the
tests are collected. :func:`test_in_scope_list_is_current` (last in this file)
checks the file instead without loading any robot twice: the first episode
starts a background process that loads every robot *not* in the list and must
find each refused; each episode that runs shows its robot in scope; the check
loads whatever listed robot no episode has run (all of them under ``-k``).

The episodes run through the command line's ``main`` in this process (a
subprocess per robot would spend most of its time importing and compiling);
the refusals run in a subprocess, where a traceback would really show.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import example_robot_data as erd
import numpy as np
import pytest

from evtele.cli import main
from evtele.robot import SHIPPED_ROBOTS_DIR, robot_scope
from evtele.sim.task import default_task

ROOT = Path(__file__).resolve().parents[1]
LIST_PATH = ROOT / "tests" / "robots_in_scope.txt"
DURATION_S = "0.3"


def _kept_list() -> list[str]:
    lines = LIST_PATH.read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]


IN_SCOPE = _kept_list()
# A robot with a shipped reach.toml runs that task by default; its default task too.
RUNS = [(name, False) for name in IN_SCOPE] + [
    (name, True) for name in IN_SCOPE if (SHIPPED_ROBOTS_DIR / name / "reach.toml").is_file()
]


# Robots that an episode below has loaded and run: in scope, no need to load them again.
_RAN: set[str] = set()

_REFUSALS = """
import json, sys
from evtele.robot import robot_scope
with open(sys.argv[1], "w") as f:
    json.dump(robot_scope(sys.argv[2:]), f)
"""


@pytest.fixture(scope="module")
def refusals_in_background(tmp_path_factory) -> Iterator[tuple[subprocess.Popen, Path, Path]]:
    """:func:`robot_scope` of every example-robot-data name not in the list, computed
    in a background process while the episodes run; its JSON goes to a file."""
    tmp = tmp_path_factory.mktemp("scope")
    out, log = tmp / "refusals.json", tmp / "stderr.txt"
    unlisted = [n for n in erd.ROBOTS if n not in IN_SCOPE]
    with log.open("w") as err:  # a file, not a pipe: nobody reads it while it runs
        proc = subprocess.Popen(
            [sys.executable, "-c", _REFUSALS, str(out), *unlisted],
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
    yield proc, out, log
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _row(out: str, label: str) -> str:
    m = re.search(rf"^\s*{re.escape(label)}\s+(.*)$", out, re.M)
    assert m, f"no {label!r} row in the output:\n{out}"
    return m.group(1)


@pytest.mark.parametrize(
    "name,default_task", RUNS, ids=[f"{n}{'-default' if d else ''}" for n, d in RUNS]
)
def test_run_robot(name, default_task, refusals_in_background, capsys):
    argv = ["run", "--robot", name, "--duration", DURATION_S]
    rc = main(argv + (["--default-task"] if default_task else []))
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert _row(out, "Fact 1 / Fact 2") == "held / held"
    final = _row(out, "final error |x_K - x_goal|")
    assert re.fullmatch(r"\S+ \(start-goal \S+\)", final), final
    if default_task or not (SHIPPED_ROBOTS_DIR / name / "reach.toml").is_file():
        assert _row(out, "task") == f"{name}-default-reach"
    _row(out, "wall time")
    _RAN.add(name)


@pytest.mark.parametrize(
    "name,moves",
    [
        # neutral 0 is outside [0.263, 1.396] on the thumb's first joint (index 4)
        ("allegro_right_hand", {4: 0.5}),
        # joints 3 and 7 have 0 as their upper limit: they move by -0.5
        ("talos_arm", {2: -0.5, 6: -0.5, 0: 0.5}),
        # joint 4 in [-3.07, -0.07] (neutral 0 outside); the fingers, prismatic in
        # [0, 0.04] m, fit +-0.1 m neither way: 5 % to 95 % of their range
        ("panda_collision", {3: -0.5, 7: 0.04 * 0.9, 8: 0.04 * 0.9}),
        # limits 0, 0 are URDF's "unspecified": no limit
        ("double_pendulum", {0: 0.5, 1: 0.5}),
    ],
)
def test_default_task_starts_and_ends_inside_the_joint_limits(name, moves):
    task = default_task(name)
    robot = task.load_robot()
    nq = robot.nq
    q0, qg = np.asarray(task.x0[:nq]), np.asarray(task.x_goal[:nq])
    lo, hi = robot.model.lowerPositionLimit, robot.model.upperPositionLimit
    limited = hi > lo
    for q in (q0, qg):
        assert np.all((q[limited] > lo[limited]) & (q[limited] < hi[limited])), (q, lo, hi)
    assert np.all(qg != q0)
    for i, dq in moves.items():
        assert qg[i] - q0[i] == pytest.approx(dq, abs=1e-9), (i, q0[i], qg[i])
    assert task.x0[nq:] == task.x_goal[nq:] == (0.0,) * robot.nv


def test_default_goal_with_unbounded_limits_is_finite():
    """Pinocchio's "no limit" is +-DBL_MAX, whose range overflows to inf."""
    from evtele.robot import load_robot
    from evtele.sim.task import _default_start_goal

    robot = load_robot("double_pendulum")
    big = np.finfo(float).max
    robot.model.lowerPositionLimit = np.full(2, -big)
    robot.model.upperPositionLimit = np.full(2, big)
    with np.errstate(all="raise"):
        q0, qg = _default_start_goal(robot)
    np.testing.assert_array_equal(q0, [0.0, 0.0])
    np.testing.assert_array_equal(qg, [0.5, 0.5])


@pytest.mark.parametrize(
    "name,joint",
    [("solo12", "root_joint"), ("double_pendulum_continuous", "joint1")],
)
def test_out_of_scope_robot_is_one_line_naming_robot_and_joint(name, joint):
    r = subprocess.run(
        [sys.executable, "-m", "evtele.cli", "run", "--robot", name],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert f"robot {name!r}" in lines[0] and f"joint {joint!r}" in lines[0], lines[0]
    assert r.stdout == ""


def test_robot_scope_gives_the_reason():
    scope = robot_scope(["solo12", "double_pendulum_continuous", "ur5"])
    assert scope["ur5"] is None
    assert scope["solo12"] == "joint 'root_joint' (JointModelFreeFlyer) has nq=7 != nv=6"
    assert scope["double_pendulum_continuous"].startswith("joint 'joint1' (JointModelRUBX)")


def test_robots_lists_fast_and_check_marks_scope(monkeypatch, capsys):
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "ur5" in out and "solo12" in out and "evtele robots --check" in out
    import evtele.robot

    few = {"two_link_arm": "shipped URDF", "ur5": "example-robot-data", "solo12": "x"}
    monkeypatch.setattr(evtele.robot, "available_robots", lambda: few)
    assert main(["robots", "--check"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^\s*two_link_arm\s+shipped URDF\s+in scope$", out, re.M), out
    assert re.search(r"^\s*ur5\s+example-robot-data\s+in scope$", out, re.M), out
    assert re.search(r"^\s*solo12\s+x\s+out: joint 'root_joint' \(JointModelFreeFlyer\)", out, re.M)


def test_in_scope_list_is_current(refusals_in_background):
    proc, out, log = refusals_in_background
    assert proc.wait(timeout=600) == 0, log.read_text()
    missing = [n for n, why in json.loads(out.read_text()).items() if why is None]
    not_ran = [n for n in IN_SCOPE if n not in _RAN]
    wrong = {n: why for n, why in robot_scope(not_ran).items() if why is not None}
    stale = f"{LIST_PATH.name} is stale; run python tools/list_robots.py"
    assert not missing, f"{stale}: in scope but not listed: {missing}"
    assert not wrong, f"{stale}: listed but out of scope: {wrong}"
    assert IN_SCOPE == [n for n in erd.ROBOTS if n in IN_SCOPE], f"{stale}: order or duplicates"


@pytest.mark.parametrize("name", ["ur5", "panda", "baxter", "double_pendulum", "finger_edu"])
def test_default_task_reaches_toward_its_goal(name):
    """On the full 3 s default task the robot ends much nearer its goal than it
    started: under gravity (the gravity-holding first guess and the running
    state cost), with torque limits, and for Baxter, whose neutral pose its
    limits cannot hold (the start is moved)."""
    from evtele.sim.episode import run_episode
    from evtele.sim.task import default_task as make_default

    task = make_default(name)
    robot = task.load_robot()
    q0 = np.asarray(task.x0[: robot.nq])
    assert np.all(np.abs(robot.gravity_torque(q0)) <= 0.9 * robot.u_max)
    s = run_episode(task, 0).summary
    assert s["fact1_ok"] and s["fact2_ok"]
    assert s["final_error"] < 0.4 * s["start_goal_distance"], (s["final_error"], s)
