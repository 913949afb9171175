"""examples/ekf_tracking.py runs, as a script and through ``main(argv)``, and prints
sensible error statistics. (Its 2000-step default is what a user runs; here a
short horizon keeps the test fast. The EKF's consistency over 2000 steps is
asserted in test_estimation.py.)
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "examples" / "ekf_tracking.py"
ROW = re.compile(r"^(q1|q2|dq1|dq2)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)$", re.MULTILINE)


def _load_example():
    spec = importlib.util.spec_from_file_location("ekf_tracking_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _rows(output: str) -> dict[str, np.ndarray]:
    return {m[1]: np.array([float(v) for v in m.groups()[1:]]) for m in ROW.finditer(output)}


def test_script_prints_error_statistics():
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--steps", "300", "--seed", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "", proc.stderr
    out = proc.stdout
    assert "300 steps of 0.01 s, seed 1" in out
    rows = _rows(out)
    assert list(rows) == ["q1", "q2", "dq1", "dq2"], out
    # Sanity bounds only: over 300 steps of one seed the velocity errors are strongly
    # autocorrelated (one excursion can leave 3 sigma for ~50 steps), so tight
    # coverage bounds belong to the 20-seed test in test_estimation.py.
    for name, (rms, max_abs, mean_sigma, within) in rows.items():
        assert np.isfinite([rms, max_abs, mean_sigma]).all() and 0 < rms <= max_abs, name
        assert 0.5 <= within <= 1.0, f"{name}: only {within} of the steps within 3 sigma"
    meas_rms = float(re.search(r"measurement rms error: (\S+)", out)[1])
    assert meas_rms == pytest.approx(0.01, rel=0.2)  # the paper's joint-angle STD
    # filtering pays: the estimated angles are far better than the raw measurements
    assert rows["q1"][0] < 0.5 * meas_rms and rows["q2"][0] < 0.5 * meas_rms
    nees = float(re.search(r"NEES mean: (\S+)", out)[1])
    assert 1.0 < nees < 16.0, f"NEES {nees}, 4 expected for a consistent filter"
    assert re.search(r"EKF step \(predict \+ update\): \d+ us", out)


def test_main_is_reproducible_from_the_seed(capsys):
    example = _load_example()

    def run_and_capture(*argv: str) -> str:
        assert example.main(list(argv)) == 0
        out = capsys.readouterr().out
        return "\n".join(ln for ln in out.splitlines() if "EKF step" not in ln)  # wall time

    first = run_and_capture("--steps", "150", "--seed", "4")
    assert run_and_capture("--steps", "150", "--seed", "4") == first
    assert run_and_capture("--steps", "150", "--seed", "5") != first


@pytest.mark.parametrize("bad", ["0", "-3", "many"])
def test_bad_step_count_is_a_usage_error(capsys, bad):
    example = _load_example()
    with pytest.raises(SystemExit) as info:
        example.main(["--steps", bad])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--steps" in err and "positive integer" in err and "Traceback" not in err
