"""mypy passes on the package with the configuration in pyproject.toml: strict on the
maths (robot, estimation, divergence, control, triggers) and the nodes, lenient elsewhere;
the nodes, the transports and the wire are checked, never ignored."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MATHS = [
    "evtele.robot",
    "evtele.estimation.*",
    "evtele.divergence",
    "evtele.control.*",
    "evtele.triggers",
    "evtele.nodes.*",
]
CHECKED = ["evtele.nodes.*", "evtele.transport.*", "evtele.wire"]


def _overrides() -> list[dict]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mypy"]["overrides"]


def test_the_maths_is_in_the_strict_set_and_never_ignored():
    strict = [o for o in _overrides() if o.get("disallow_untyped_defs")]
    assert len(strict) == 1 and set(MATHS) <= set(strict[0]["module"])
    assert strict[0].get("disallow_untyped_calls") and strict[0].get("check_untyped_defs")
    ignored = {m for o in _overrides() if o.get("ignore_errors") for m in o["module"]}
    assert not ignored & set(MATHS)
    assert not ignored & set(CHECKED)
    assert not any(m.startswith(("evtele.nodes", "evtele.transport")) for m in ignored)


@pytest.mark.slow
def test_mypy_passes():
    r = subprocess.run(
        [sys.executable, "-m", "mypy", "--no-error-summary"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
