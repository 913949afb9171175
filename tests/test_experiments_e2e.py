"""Sweeps and the reproduction with real episodes: a sweep killed half-way
resumes without redoing finished episodes, and ``evtele reproduce`` in a
test-sized configuration produces every figure and a report whose figures show
exactly the numbers of the CSV files."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evtele.experiments.reproduce import PAPER_DELTA_CTRL, PAPER_DELTA_EST, reproduce
from evtele.experiments.tables import read_csv
from evtele.robot import SHIPPED_ROBOTS_DIR

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
REPO = Path(__file__).resolve().parents[1]


def _records(out: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}


def _children(pid: int) -> list[int]:
    """Every descendant of ``pid``: the workers are the fork server's children."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    kids = [int(c) for c in text.split()]
    return kids + [g for c in kids for g in _children(c)]


# 2 x RUNS episodes: enough that the sweep cannot finish between the first record and the
# signal even when the machine is idle and the episodes are fast
RUNS = 10
N_EPISODES = 2 * RUNS


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _start_sweep(out: Path) -> subprocess.Popen:
    argv = [
        sys.executable,
        "-m",
        "evtele.cli",
        "sweep",
        "--task",
        str(PAPER),
        "--param",
        "delta_est",
        "--values",
        "2,10",
        "--runs",
        str(RUNS),
        "--duration",
        "3",  # long enough that the signals land before the sweep ends, even on a loaded machine
        "--jobs",
        "2",
        "--out",
        str(out),
        "--no-progress",
    ]
    # SIGINT as at a terminal even when the suite itself runs in the background (a shell
    # starts background jobs with SIGINT ignored, and Python then keeps ignoring it)
    return subprocess.Popen(
        argv,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_for_records(proc: subprocess.Popen, out: Path, n: int, timeout_s: float = 120.0) -> None:
    t_end = time.monotonic() + timeout_s
    while len(_records(out)) < n:
        if proc.poll() is not None:
            pytest.fail(f"sweep ended before {n} records: {proc.communicate()[1][-2000:]}")
        if time.monotonic() > t_end:
            proc.kill()
            pytest.fail(f"no {n} records after {timeout_s} s")
        time.sleep(0.05)


def _skipped(stderr: str) -> tuple[int, int, int]:
    m = re.search(r"(\d+) episodes, (\d+) already done \(skipped\), running (\d+)", stderr)
    assert m, stderr
    return int(m[1]), int(m[2]), int(m[3])


@pytest.mark.slow
def test_a_killed_sweep_resumes_without_redoing_finished_episodes(tmp_path):
    out = tmp_path / "sweep"
    # 1. Ctrl-C: the parent terminates its workers and exits 130
    proc = _start_sweep(out)
    _wait_for_records(proc, out, 1)
    workers = _children(proc.pid)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    # 2. SIGKILL: nobody cleans up; the workers notice the parent is gone and quit
    n1 = len(_records(out))
    proc = _start_sweep(out)
    _wait_for_records(proc, out, n1 + 1)
    workers = [w for w in _children(proc.pid) if w]
    assert len(workers) >= 3, workers  # the fork server and its two workers at least
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    t_end = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < t_end:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "orphaned workers still running"
    before = _records(out)
    assert 1 <= len(before) < N_EPISODES
    # 3. the rerun runs only the missing episodes and leaves the others untouched
    proc = _start_sweep(out)
    stdout, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert _skipped(err) == (N_EPISODES, len(before), N_EPISODES - len(before))
    after = _records(out)
    assert len(after) == N_EPISODES
    assert {p: after[p] for p in before} == before
    assert len(read_csv(out / "results.csv")) == N_EPISODES
    log = (out / "sweep.log").read_text().splitlines()
    assert f"skipped={len(before)} ran={N_EPISODES - len(before)} failed=0" in log[-1]


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """``reproduce`` in the test-sized configuration: 2 runs per point, 3 s episodes."""
    out = tmp_path_factory.mktemp("reproduce")
    res = reproduce(runs=2, out_dir=out, jobs=0, duration_s=3.0, progress=False)
    return out, res


@pytest.mark.slow
def test_reproduce_in_test_size_produces_every_figure_and_the_report(reproduced):
    out, res = reproduced
    for name in ("fig5.png", "fig6.png", "fig7.png", "fig8.png"):
        size = (out / name).stat().st_size
        assert 5_000 < size < 300_000, (name, size)
    report = (out / "report.md").read_text()
    assert "short-horizon variant" in report
    assert report.count("**PASS**") + report.count("**DIFFERS**") == len(res.checks)
    # the bounds hold with real episodes, and delta_est = 0 is full communication
    bounds = [c for c in res.checks if c.kind == "bound"]
    assert len(bounds) == 4 and all(c.ok for c in bounds), report
    f7 = read_csv(out / "fig7.csv")
    assert f7[0]["delta_est"] == 0.0 and f7[0]["R_est_mean"] == 1.0 and f7[0]["P_est_mean"] == 0.0
    rows = read_csv(out / "results.csv")
    assert len(rows) == 2 * (len(PAPER_DELTA_EST) + len(PAPER_DELTA_CTRL) - 1)
    assert all(r["fact1_ok"] == 1 and r["fact2_ok"] == 1 for r in rows)


@pytest.mark.slow
def test_reproduce_figures_plot_exactly_the_csv(reproduced):
    out, res = reproduced
    f7, f8, f6 = (read_csv(out / f"fig{i}.csv") for i in (7, 8, 6))
    np.testing.assert_array_equal(res.plotted["fig7"]["R"], [r["R_est_mean"] for r in f7])
    np.testing.assert_array_equal(res.plotted["fig7"]["P"], [r["P_est_mean"] for r in f7])
    np.testing.assert_array_equal(res.plotted["fig7"]["bound"], [r["delta_est"] for r in f7])
    np.testing.assert_array_equal(res.plotted["fig8"]["R"], [r["R_ctrl_mean"] for r in f8])
    np.testing.assert_array_equal(res.plotted["fig8"]["P"], [r["P_ctrl_mean"] for r in f8])
    np.testing.assert_array_equal(res.plotted["fig8"]["bound"], [r["delta_ctrl"] for r in f8])
    est = [r for r in f6 if r["series"] == "gamma_est"]
    ctrl = [r for r in f6 if r["series"] == "gamma_ctrl"]
    np.testing.assert_array_equal(res.plotted["fig6"]["rate_est"], [r["mean"] for r in est])
    np.testing.assert_array_equal(res.plotted["fig6"]["rate_ctrl"], [r["mean"] for r in ctrl])
    # the Fig. 7 means are the means of the episodes in results.csv
    rows = read_csv(out / "results.csv")
    for r7 in f7:
        mine = [
            r["P_est"]
            for r in rows
            if r["delta_est"] == r7["delta_est"] and r["delta_ctrl"] == 1e-6
        ]
        assert r7["P_est_mean"] == pytest.approx(np.mean(mine), rel=1e-12, abs=0)


@pytest.mark.slow
def test_reproduce_command_reuses_the_episodes(reproduced):
    out, _ = reproduced
    before = {p: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    argv = [
        sys.executable,
        "-m",
        "evtele.cli",
        "reproduce",
        "--runs",
        "2",
        "--duration",
        "3",
        "--out",
        str(out),
        "--no-progress",
    ]
    env = dict(os.environ)
    p = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 0, p.stderr
    n = len(before)
    assert f"{n} episodes, {n} already done (skipped), running 0" in p.stderr
    assert "report:" in p.stdout and "PASS" in p.stdout
    assert {q: q.stat().st_mtime_ns for q in (out / "episodes").glob("*.json")} == before
