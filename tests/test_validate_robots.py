"""A representative subset of tools/validate_robots.py (the full check is long, outside make test).

The three tasks that failed before the robust controller (issue 13): the
shipped Panda task (ProxSuite stopped at its iteration limit), xarm7's
default task (the initial rollout diverged) and z1's (final errors of 15-560
rad), at delta_est = 0 and at the default thresholds, one seed each; and
asr_twodof at the default thresholds, which drifted off its goal under the
control law (19) that its default task used before.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def validate():
    spec = importlib.util.spec_from_file_location(
        "validate_robots", ROOT / "tools" / "validate_robots.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize(
    "name,mode,seed",
    [
        ("panda-reach", "periodic", 0),
        ("xarm7", "periodic", 0),
        ("z1", "periodic", 0),
        ("xarm7", "event", 0),
        # Under law (19) this seed ended 12 % of the distance away: the robot coasted at
        # 0.08 rad/s and the KL trigger did not report it; its default task now uses (20)
        ("asr_twodof", "event", 3),
    ],
)
def test_robot_reaches_its_goal(validate, name: str, mode: str, seed: int) -> None:
    task = validate.build_task(name, validate.shipped_tasks())
    r = validate.run_one(task, mode, task.duration_s, seed, 0.10)
    assert r.error == ""
    assert r.ok, (r.pos_err, r.dist)
    assert r.replan_failed == 0
    assert r.vel_err < 0.5  # rad/s: at rest at the end, not passing through


def test_default_task_laws_agree_when_periodic() -> None:
    """asr_twodof's default task uses law (20) (no gravity load), Panda's (19); at
    delta_est = 0 the two give the same episode bit for bit."""
    import numpy as np

    from evtele.sim.episode import run_episode
    from evtele.sim.task import default_task

    assert default_task("panda").control_law == "predicted"
    t = default_task("asr_twodof").with_overrides(delta_est=0.0, duration_s=0.5)
    assert t.control_law == "estimated"
    a = run_episode(t, 1).arrays
    b = run_episode(t.with_overrides(control_law="predicted"), 1).arrays
    for key in ("x_true", "x_hat", "x_check", "u"):
        assert np.array_equal(a[key], b[key]), key


def test_code_state_digest_covers_the_closed_loop_sources_only(validate, tmp_path) -> None:
    files = {
        "evtele/control/ilqg.py": "x = 1\n",
        "evtele/viz/scene.py": "y = 1\n",
        "robots/arm/reach.toml": "a = 1\n",
        "tools/bench_control.py": "z = 1\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    d0 = validate.code_state(tmp_path)
    assert d0["commit"] == "unknown" and len(d0["digest"]) == 16
    (tmp_path / "evtele/viz/scene.py").write_text("y = 2\n")  # display code: same closed loop
    (tmp_path / "tools/bench_control.py").write_text("z = 2\n")
    (tmp_path / "evtele/control/__pycache__").mkdir()
    (tmp_path / "evtele/control/__pycache__/ilqg.nbi").write_bytes(b"\0")
    assert validate.code_state(tmp_path)["digest"] == d0["digest"]
    for rel in ("evtele/control/ilqg.py", "robots/arm/reach.toml"):
        (tmp_path / rel).write_text("changed\n")
        d1 = validate.code_state(tmp_path)["digest"]
        assert d1 != d0["digest"], rel
        d0["digest"] = d1


def test_report_flags_records_made_by_other_code(validate) -> None:
    state = {"commit": "c" * 40, "dirty": False, "digest": "0123456789abcdef"}
    base = dict(task="t", mode="event", duration_s=3.0, ok=True, pos_err=0.01, dist=1.0,
                vel_err=0.0, replan_failed=0, limit_violation=0.0, wall_s=1.0)  # fmt: skip
    runs = [
        validate.Run(seed=0, code=dict(state), **base),
        validate.Run(seed=1, code=None, **base),  # a record from before records had code
        validate.Run(seed=2, code=dict(state, digest="fedcba9876543210"), **base),
    ]
    (row,) = validate.table(runs, state)
    assert row["n_runs"] == 3 and row["n_other_code"] == 2
    md = validate.markdown([row], [], 3, state)
    assert "0123456789abcdef" in md and "1 of the 3 records were made by it" in md
    assert md.splitlines()[-3].endswith("| 2 |")
    (row,) = validate.table(runs[:1], state)
    assert row["n_other_code"] == 0
    assert "All 1 records were made by it" in validate.markdown([row], [], 1, state)
