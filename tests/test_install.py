"""evtele as a new user gets it: a non-editable install into a fresh venv, run from elsewhere.

The wheel is built from this checkout without build isolation (the test
environment has setuptools >= 77) and installed with ``--no-deps`` into a new
venv that sees this environment's site-packages through a ``.pth`` line, so the
test needs no network. What it proves: robots/ (the paper's URDF, every task
file) ships in the wheel and ``evtele.robot.SHIPPED_ROBOTS_DIR`` finds it there.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

import evtele
from evtele.robot import SHIPPED_ROBOTS_DIR

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def _run(cmd, **kw):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, **kw)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    r = _run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
        + ["-w", str(out), str(ROOT)]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("evtele-*.whl")
    return whl


def test_wheel_ships_robots_license_and_types(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ROOT.joinpath("robots").rglob("*"):
        if f.is_file():
            rel = f.relative_to(ROOT).as_posix()
            assert f"evtele/{rel}" in names, f"{rel} is not in the wheel"
    assert "evtele/py.typed" in names
    assert "evtele/native/pinloop.cpp" in names  # compiled on first use (evtele.native)
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    meta = (
        zipfile.ZipFile(wheel)
        .read(next(n for n in names if n.endswith(".dist-info/METADATA")))
        .decode()
    )
    assert "License-Expression: BSD-3-Clause" in meta


def test_checkout_finds_robots_at_the_top_of_the_repository():
    # This environment is an editable install (make venv): robots/ is read in place.
    assert SHIPPED_ROBOTS_DIR == ROOT / "robots"
    assert (SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml").is_file()


@pytest.mark.slow
def test_non_editable_install_runs_the_demo_from_another_folder(wheel, tmp_path):
    venv = tmp_path / "venv"
    r = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    assert r.returncode == 0, r.stderr
    py = venv / "bin" / "python"
    site = Path(
        _run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]
        ).stdout.strip()
    )
    # The dependencies come from this environment, after the venv's own site-packages;
    # addsitedir also runs its .pth files (cmeel's prefix, which holds pinocchio).
    deps = sysconfig.get_path("purelib")
    (site / "_evtele_test_deps.pth").write_text(f"import site; site.addsitedir({deps!r})\n")
    r = _run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps"]
        + [str(wheel)]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    evtele_bin = venv / "bin" / "evtele"

    r = _run(
        [str(py), "-c", "import evtele.robot as r; print(r.SHIPPED_ROBOTS_DIR)"], cwd=elsewhere
    )
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()) == site / "evtele" / "robots"

    r = _run([str(evtele_bin), "--version"], cwd=elsewhere)
    assert r.returncode == 0 and r.stdout.strip() == f"evtele {evtele.__version__}", r

    r = _run([str(evtele_bin), "run", "--robot", "ur5", "--duration", "0.2"], cwd=elsewhere)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "ur5-reach" in r.stdout  # the shipped task file, not the default task

    r = _run([str(evtele_bin), "demo", "--out", "X"], cwd=elsewhere)
    assert r.returncode == 0, r.stderr[-2000:]
    for f in ("episode.npz", "summary.json", "episode.png", "replay.html"):
        assert (elsewhere / "X" / f).is_file(), f
    assert "realised cost" in r.stdout


def _quickstart() -> str:
    text = README.read_text()
    m = re.search(r"<!-- quickstart -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md has no quickstart block after <!-- quickstart -->"
    return m.group(1)


def test_readme_quickstart_runs(tmp_path):
    code = _quickstart()
    assert 8 <= len(code.strip().splitlines()) <= 20
    r = _run([sys.executable, "-c", code], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "R_est" in r.stdout and "fact1_ok" in r.stdout
