"""The code base stays clean under the project's ruff rules (pyproject.toml)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _ruff() -> list[str]:
    exe = Path(sys.executable).with_name("ruff")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("ruff")
    if found is None:
        pytest.fail("ruff is not installed; it is in the test extras: pip install -e '.[test]'")
    return [found]


def test_ruff_check_is_clean():
    r = subprocess.run(
        [*_ruff(), "check", "--output-format", "concise", "evtele", "tests", "tools", "examples"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
