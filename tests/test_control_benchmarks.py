"""evtele.control.benchmarks: Crocoddyl stays a test/benchmark-only dependency.

Its two functions are exercised where their problems are checked:
``crocoddyl_problem`` in test_control_crocoddyl.py, ``replanning_episode`` in
test_control_dynamics.py.
"""

from __future__ import annotations

import subprocess
import sys


def test_importing_the_controller_does_not_import_crocoddyl() -> None:
    # A fresh interpreter: this test process may have imported crocoddyl already.
    code = (
        "import sys, evtele.control, evtele.control.benchmarks; "
        "print(sorted(m for m in sys.modules if m.partition('.')[0] == 'crocoddyl'))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert proc.stdout.strip() == "[]"
