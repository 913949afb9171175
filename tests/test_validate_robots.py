"""A representative subset of tools/validate_robots.py (the full check is long, outside make test).

The three tasks that failed before the robust controller (issue 13): the
shipped Panda task (ProxSuite stopped at its iteration limit), xarm7's
default task (the initial rollout diverged) and z1's (final errors of 15-560
rad), at delta_est = 0 and at the default thresholds, one seed each.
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
    "name,mode",
    [("panda-reach", "periodic"), ("xarm7", "periodic"), ("z1", "periodic"), ("xarm7", "event")],
)
def test_robot_reaches_its_goal(validate, name: str, mode: str) -> None:
    task = validate.build_task(name, validate.shipped_tasks())
    r = validate.run_one(task, mode, task.duration_s, 0, 0.10)
    assert r.error == ""
    assert r.ok, (r.pos_err, r.dist)
    assert r.replan_failed == 0
    assert r.vel_err < 0.5  # rad/s: at rest at the end, not passing through
