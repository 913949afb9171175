"""The example scripts run as a user would run them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_paper_scenario_example(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            str(EXAMPLES / "paper_scenario.py"),
            "--duration",
            "2",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "bytes saved" in r.stdout and "Fact 1 held: True, Fact 2 held: True" in r.stdout
    assert (tmp_path / "episode.npz").is_file() and (tmp_path / "summary.json").is_file()


def test_cli_run_prints_the_summary_table(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "evtele.cli", "run", "--duration", "1", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    for needle in ("estimates sent (R_est)", "Fact 1 / Fact 2", "held / held", "final error"):
        assert needle in r.stdout, r.stdout
