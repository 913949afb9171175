"""Sweeps and the reproduction machinery without the closed loop: metrics,
records, resumability, CSV files and figures, on a fake episode runner.

The fake episode (:func:`fake_episode`) returns arrays and a summary of the
shape the real runner returns, drawn from the seed and the thresholds, so every
part of :mod:`evtele.experiments` can be checked in milliseconds. The real
episodes are exercised in ``test_experiments_e2e.py``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evtele.cli import main as cli_main
from evtele.errors import ConfigError
from evtele.experiments import figures
from evtele.experiments.metrics import aggregate, binned_rate, gamma_matrix, mean_se, window_mean
from evtele.experiments.report import paper_checks
from evtele.experiments.reproduce import (
    PAPER_DELTA_CTRL,
    PAPER_DELTA_EST,
    ReproducePlan,
    reproduce,
    short_horizon,
)
from evtele.experiments.runner import run_episodes
from evtele.experiments.store import EpisodeKey, EpisodeStore, task_fingerprint
from evtele.experiments.sweep import parse_values, run_sweep
from evtele.experiments.tables import read_csv
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import EpisodeResult, write_episode
from evtele.sim.task import load_task

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


@pytest.fixture(scope="module")
def task():
    """The paper's task on a 2 s horizon (the fake episode only reads its sizes)."""
    return short_horizon(load_task(PAPER), 2.0)


# ------------------------------------------------------------ fake episodes
def fake_episode(task, seed, out_dir=None) -> EpisodeResult:
    """Arrays and summary like run_episode's, drawn from (seed, thresholds); no dynamics.

    More estimates in the noisy middle third and for small delta_est; d_est
    stays below delta_est (Fact 1), d_ctrl below delta_ctrl (Fact 2).
    """
    K, every, ts = task.n_steps, task.replan_every, task.ts_s
    de, dc = task.delta_est, task.delta_ctrl
    rng = np.random.default_rng([seed, int(de * 1000), int(dc * 1e9)])
    t = np.arange(K) * ts
    noisy = (t >= task.duration_s / 3) & (t < 2 * task.duration_s / 3)
    p = np.where(noisy, 0.6, 0.1) / (1.0 + de)
    gamma_est = (rng.random(K) < p).astype(np.int8) if de > 0 else np.ones(K, np.int8)
    d_est = np.where(gamma_est == 1, 0.0, rng.random(K) * de)
    ctrl_steps = np.arange(0, K, every)
    C = len(ctrl_steps)
    gamma_ctrl = (rng.random(C) < np.linspace(0.1, 0.9, C) / (1 + 1e6 * dc)).astype(np.int8)
    gamma_ctrl[0] = 1
    if dc == 0:
        gamma_ctrl[:] = 1
    d_ctrl = np.where(gamma_ctrl == 1, 0.0, rng.random(C) * dc)
    arrays = {
        "t": t,
        "x_true": (x := np.cumsum(rng.normal(size=(K + 1, 4)) * 1e-3, axis=0)),
        "x_hat": x[:-1] + 1e-3,
        "x_check": x[:-1] - 1e-3,
        "x_goal": np.asarray(task.x_goal),
        "u": rng.normal(size=(K, 2)),
        "gamma_est": gamma_est,
        "d_est_trigger": d_est + gamma_est * de,
        "d_est": d_est,
        "ctrl_steps": ctrl_steps,
        "gamma_ctrl": gamma_ctrl,
        "d_ctrl_trigger": np.where(np.arange(C) == 0, np.inf, d_ctrl + gamma_ctrl * dc),
        "d_ctrl": d_ctrl,
        "bytes_est_msg": gamma_est.astype(np.int64) * 90,
        "bytes_ctrl_msg": gamma_ctrl.astype(np.int64) * 4000,
        "ts_s": np.asarray(ts),
    }
    n_est, n_ctrl = int(gamma_est.sum()), int(gamma_ctrl.sum())
    summary = {
        "R_est": n_est / K,
        "P_est": float(d_est.mean()),
        "R_ctrl": n_ctrl / C,
        "P_ctrl": float(d_ctrl.mean()),
        "max_d_est": float(d_est.max()),
        "max_d_ctrl": float(d_ctrl.max()),
        "fact1_ok": True,
        "fact2_ok": True,
        "final_error": float(rng.random()),
        "realized_cost": float(rng.random() * 10),
        "n_est": n_est,
        "n_ctrl": n_ctrl,
        "n_steps": K,
        "n_decisions": C,
        "bytes_est": n_est * 90,
        "bytes_ctrl": n_ctrl * 4000,
        "wall_time_s": 0.001,
        "delta_est": de,
        "delta_ctrl": dc,
        "seed": int(seed),
        "task": task.name,
        "versions": {"python": sys.version.split()[0]},
    }
    res = EpisodeResult(arrays, summary)
    if out_dir is not None:
        write_episode(res, out_dir)
    return res


def failing_episode(task, seed, out_dir=None) -> EpisodeResult:
    if seed == 1:
        raise RuntimeError("solver blew up")
    return fake_episode(task, seed, out_dir)


# ------------------------------------------------------------------ metrics
def test_mean_se_matches_the_textbook_formula():
    x = [1.0, 2.0, 4.0, 7.0]
    ms = mean_se(x)
    assert ms.mean == pytest.approx(3.5)
    assert ms.se == pytest.approx(np.std(x, ddof=1) / 2.0)
    assert ms.n == 4
    assert math.isnan(mean_se([3.0]).se)
    with pytest.raises(ValueError):
        mean_se([])


def test_aggregate_groups_and_flags_facts():
    rows = [
        {
            "delta_est": d,
            "R_est": r,
            "P_est": 0.1,
            "R_ctrl": 0.5,
            "P_ctrl": 0.0,
            "final_error": 1.0,
            "bytes_est": 10,
            "bytes_ctrl": 5,
            "max_d_est": m,
            "max_d_ctrl": 0.0,
            "fact1_ok": ok,
            "fact2_ok": True,
        }
        for d, r, m, ok in [(1.0, 0.2, 0.5, True), (1.0, 0.4, 0.9, False), (0.0, 1.0, 0.0, True)]
    ]
    agg = aggregate(rows, lambda s: s["delta_est"])
    assert list(agg) == [0.0, 1.0]
    a = agg[1.0]
    assert a["n_runs"] == 2 and a["R_est_mean"] == pytest.approx(0.3)
    assert a["R_est_se"] == pytest.approx(np.std([0.2, 0.4], ddof=1) / math.sqrt(2))
    assert a["bytes_mean"] == 15 and a["max_d_est"] == 0.9
    assert a["fact1_ok"] is False and agg[0.0]["fact1_ok"] is True


def test_binned_rate_averages_over_runs_and_bins():
    g = gamma_matrix([[0, 1, 2, 3], [0], []], 25)
    assert g.shape == (3, 25) and g.sum() == 5
    t0, t1, rate = binned_rate(g, 0.01, 0.1)
    np.testing.assert_allclose(t0, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(t1, [0.1, 0.2, 0.25])
    np.testing.assert_allclose(rate, [5 / 30, 0.0, 0.0])
    assert window_mean(np.arange(5.0), np.arange(5.0), 1.0, 3.0) == 1.5
    assert math.isnan(window_mean(np.arange(5.0), np.arange(5.0), 10.0, 11.0))


# ----------------------------------------------------------- sweep arguments
@pytest.mark.parametrize(
    "text,msg",
    [
        ("", "comma-separated"),
        ("1,x", "'x' is not a number"),
        ("1,-2", ">= 0"),
        ("nan", "finite"),
        ("1,1", "appears twice"),
        ("1,,2", "empty entry"),
        ("inf", "finite"),
    ],
)
def test_parse_values_refuses_bad_lists(text, msg):
    with pytest.raises(ConfigError, match=msg):
        parse_values(text, "delta_est")


def test_parse_values_accepts_the_papers_list():
    assert parse_values("0,0.5,1,2,5,10,20,50,100") == list(PAPER_DELTA_EST)
    assert parse_values(" 0, 1e-7 ,3e-5") == [0.0, 1e-7, 3e-5]


@pytest.mark.parametrize(
    "extra,msg",
    [
        (["--values", "0,a"], "is not a number"),
        (["--values", "1", "--runs", "0"], "--runs must be >= 1"),
        (["--values", "1", "--runs", "-3"], "--runs must be >= 1"),
        (["--values", "1", "--jobs", "-1"], "--jobs"),
        (["--values", "1", "--seed0", "-1"], "--seed0"),
    ],
)
def test_sweep_cli_errors_are_one_line(tmp_path, capsys, extra, msg):
    argv = ["sweep", "--task", str(PAPER), "--param", "delta_est", "--out", str(tmp_path), *extra]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err and err.startswith("evtele: error:")
    assert not (tmp_path / "episodes").exists()


@pytest.mark.parametrize(
    "argv,msg",
    [
        (
            ["sweep", "--task", "no/such.toml", "--param", "delta_est", "--values", "1"],
            "does not exist",
        ),
        (["reproduce", "--runs", "0"], "--runs must be >= 1"),
        (["reproduce", "--runs", "2", "--duration", "-1"], "duration_s"),
    ],
)
def test_reproduce_and_task_errors_are_one_line(tmp_path, capsys, argv, msg):
    assert cli_main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err, err
    assert not (tmp_path / "o" / "episodes").exists()


# ---------------------------------------------------------------- the sweep
def test_sweep_writes_records_results_and_aggregates(tmp_path, task):
    res = run_sweep(
        task,
        "delta_est",
        [0.0, 2.0, 10.0],
        runs=4,
        out_dir=tmp_path,
        jobs=1,
        progress=False,
        episode_fn=fake_episode,
    )
    assert (res.stats.total, res.stats.skipped, res.stats.ran) == (12, 0, 12)
    assert len(list((tmp_path / "episodes").glob("*.json"))) == 12
    rows = read_csv(tmp_path / "results.csv")
    assert len(rows) == 12
    assert [(r["delta_est"], r["seed"]) for r in rows] == [
        (d, s) for d in (0.0, 2.0, 10.0) for s in range(4)
    ]
    assert all(r["delta_ctrl"] == task.delta_ctrl for r in rows)
    # every episode reproduces from its seed: the CSV equals a fresh run of that seed
    for r in rows[::5]:
        fresh = fake_episode(task.with_overrides(delta_est=r["delta_est"]), r["seed"]).summary
        assert r["R_est"] == fresh["R_est"] and r["P_est"] == fresh["P_est"]
        assert r["bytes"] == fresh["bytes_est"] + fresh["bytes_ctrl"]
    agg = read_csv(tmp_path / "aggregated.csv")
    assert [a["delta_est"] for a in agg] == [0.0, 2.0, 10.0]
    for a in agg:
        mine = [r for r in rows if r["delta_est"] == a["delta_est"]]
        for m in ("R_est", "P_est", "R_ctrl", "P_ctrl", "final_error", "bytes"):
            v = np.array([r[m] for r in mine], dtype=float)
            assert a[f"{m}_mean"] == pytest.approx(v.mean(), rel=1e-12)
            assert a[f"{m}_se"] == pytest.approx(v.std(ddof=1) / 2.0, rel=1e-12)
        assert a["n_runs"] == 4 and a["fact1_ok"] == 1
    assert agg[0]["R_est_mean"] == 1.0


def test_rerun_skips_stored_episodes_and_fills_gaps(tmp_path, task):
    kw = dict(runs=3, out_dir=tmp_path, jobs=1, progress=False, episode_fn=fake_episode)
    run_sweep(task, "delta_ctrl", [0.0, 1e-6], **kw)
    files = sorted((tmp_path / "episodes").glob("*.json"))
    mtimes = {f: f.stat().st_mtime_ns for f in files}
    again = run_sweep(task, "delta_ctrl", [0.0, 1e-6], **kw)
    assert (again.stats.skipped, again.stats.ran) == (6, 0)
    assert {f: f.stat().st_mtime_ns for f in files} == mtimes
    files[1].unlink()
    files[4].unlink()
    third = run_sweep(task, "delta_ctrl", [0.0, 1e-6], **kw)
    assert (third.stats.skipped, third.stats.ran) == (4, 2)
    log = (tmp_path / "sweep.log").read_text().splitlines()
    assert len(log) == 3 and "skipped=4 ran=2" in log[-1]
    # a larger sweep in the same folder reuses what is there
    bigger = run_sweep(task, "delta_ctrl", [0.0, 1e-6, 1e-5], **kw)
    assert (bigger.stats.skipped, bigger.stats.ran) == (6, 3)


def test_records_are_compact_and_refuse_another_task(tmp_path, task):
    run_sweep(
        task,
        "delta_est",
        [10.0],
        runs=1,
        out_dir=tmp_path,
        jobs=1,
        progress=False,
        episode_fn=fake_episode,
    )
    (rec_path,) = (tmp_path / "episodes").glob("*.json")
    rec = json.loads(rec_path.read_text())
    assert rec_path.stat().st_size < 4000
    assert rec["key"] == {"delta_est": 10.0, "delta_ctrl": task.delta_ctrl, "seed": 0}
    assert len(rec["gamma_ctrl"]) == len(rec["ctrl_steps"]) == -(-task.n_steps // task.replan_every)
    assert rec["summary"]["R_est"] == len(rec["est_steps"]) / task.n_steps
    other = task.with_overrides(duration_s=1.0)
    with pytest.raises(ConfigError, match="another task configuration"):
        run_sweep(
            other,
            "delta_est",
            [10.0],
            runs=1,
            out_dir=tmp_path,
            jobs=1,
            progress=False,
            episode_fn=fake_episode,
        )
    assert task_fingerprint(task) == task_fingerprint(task.with_overrides(delta_est=3.0))


def test_fingerprint_ignores_fields_at_their_default(task):
    """A Task field added later with a default must not orphan the stored sweeps."""
    from dataclasses import field, make_dataclass

    Old = make_dataclass("Old", [("a", float), ("b", dict, field(default_factory=dict))])
    New = make_dataclass("New", [("a", float), ("b", dict, field(default_factory=dict)),
                                 ("c", int | None, field(default=None))])  # fmt: skip
    assert task_fingerprint(Old(1.0)) == task_fingerprint(New(1.0))
    assert task_fingerprint(New(1.0)) != task_fingerprint(New(1.0, c=3))
    assert task_fingerprint(Old(1.0)) != task_fingerprint(Old(2.0))


def test_a_failing_episode_is_reported_not_stored_and_retried(tmp_path, task):
    keys = [EpisodeKey(1.0, 1e-6, s) for s in range(3)]
    st = run_episodes(task, keys, tmp_path, jobs=1, progress=False, episode_fn=failing_episode)
    assert st.ran == 2 and [k.seed for k, _ in st.failed] == [1]
    assert "solver blew up" in st.failed[0][1]
    store = EpisodeStore(tmp_path, task_fingerprint(task))
    assert [store.is_done(k) for k in keys] == [True, False, True]
    st2 = run_episodes(task, keys, tmp_path, jobs=1, progress=False, episode_fn=fake_episode)
    assert (st2.skipped, st2.ran, st2.failed) == (2, 1, [])


def test_worker_processes_give_the_same_records_as_one_process(tmp_path, task):
    keys = [EpisodeKey(de, 1e-6, s) for de in (0.5, 5.0) for s in range(3)]
    a, b = tmp_path / "one", tmp_path / "two"
    run_episodes(task, keys, a, jobs=1, progress=False, episode_fn=fake_episode)
    st = run_episodes(task, keys, b, jobs=2, progress=False, episode_fn=fake_episode)
    assert st.jobs == 2 and st.ran == 6
    fp = task_fingerprint(task)
    for k in keys:
        ra, rb = EpisodeStore(a, fp).load(k), EpisodeStore(b, fp).load(k)
        assert (
            ra["est_steps"] == rb["est_steps"] and ra["summary"]["P_est"] == rb["summary"]["P_est"]
        )


# ------------------------------------------------------------ reproduction
def test_plan_shares_the_fig6_point_between_fig7_and_fig8(task):
    plan = ReproducePlan(task, runs=3)
    n = len(PAPER_DELTA_EST) + len(PAPER_DELTA_CTRL) - 1
    assert len(plan.all_keys()) == 3 * n
    assert set(plan.fig6_keys) <= set(plan.fig7_keys) & set(plan.fig8_keys)
    assert plan.example_key == EpisodeKey(10.0, 1e-6, 0)


def test_short_horizon_variant_moves_the_noise_window(task):
    t = short_horizon(load_task(PAPER), 3.0)
    assert t.duration_s == 3.0 and t.replan_period_s == 0.5
    (w,) = t.noise_windows
    assert (w.start_s, w.end_s, w.scale) == (1.0, 2.0, 50.0)


def test_reproduce_writes_every_figure_and_the_csv_equals_the_plot(tmp_path, task):
    res = reproduce(
        runs=3, out_dir=tmp_path, jobs=1, task=task, progress=False, episode_fn=fake_episode
    )
    for name in (
        "fig5.png",
        "fig6.png",
        "fig7.png",
        "fig8.png",
        "report.md",
        "results.csv",
        "aggregated.csv",
        "fig6.csv",
        "fig7.csv",
        "fig8.csv",
    ):
        assert (tmp_path / name).stat().st_size > 100, name
    f7 = read_csv(tmp_path / "fig7.csv")
    assert [r["delta_est"] for r in f7] == list(PAPER_DELTA_EST)
    p7 = res.plotted["fig7"]
    np.testing.assert_array_equal(p7["R"], [r["R_est_mean"] for r in f7])
    np.testing.assert_array_equal(p7["P"], [r["P_est_mean"] for r in f7])
    np.testing.assert_array_equal(p7["bound"], [r["delta_est"] for r in f7])
    f8 = read_csv(tmp_path / "fig8.csv")
    assert [r["delta_ctrl"] for r in f8] == list(PAPER_DELTA_CTRL)
    p8 = res.plotted["fig8"]
    np.testing.assert_array_equal(p8["R"], [r["R_ctrl_mean"] for r in f8])
    np.testing.assert_array_equal(p8["P"], [r["P_ctrl_mean"] for r in f8])
    np.testing.assert_array_equal(p8["bound"], [r["delta_ctrl"] for r in f8])
    f6 = read_csv(tmp_path / "fig6.csv")
    est = [r for r in f6 if r["series"] == "gamma_est"]
    ctrl = [r for r in f6 if r["series"] == "gamma_ctrl"]
    p6 = res.plotted["fig6"]
    np.testing.assert_array_equal(p6["t_est_s"], [r["t_s"] for r in est])
    np.testing.assert_array_equal(p6["rate_est"], [r["mean"] for r in est])
    np.testing.assert_array_equal(p6["t_ctrl_s"], [r["t_s"] for r in ctrl])
    np.testing.assert_array_equal(p6["rate_ctrl"], [r["mean"] for r in ctrl])
    assert len(est) == task.n_steps // 10 and len(ctrl) == -(-task.n_steps // task.replan_every)
    # the Fig. 7 / 8 rows aggregate exactly the episodes of results.csv
    rows = read_csv(tmp_path / "results.csv")
    at2 = [r["P_est"] for r in rows if r["delta_est"] == 2.0 and r["delta_ctrl"] == 1e-6]
    assert len(at2) == 3 and f7[3]["P_est_mean"] == pytest.approx(np.mean(at2), rel=1e-12)
    # the Fig. 6 point is stored once and its first run kept whole for Fig. 5
    assert len(rows) == 3 * (len(PAPER_DELTA_EST) + len(PAPER_DELTA_CTRL) - 1)
    assert (
        tmp_path / "episodes" / f"{EpisodeKey(10.0, 1e-6, 0).stem}.full" / "episode.npz"
    ).is_file()
    report = (tmp_path / "report.md").read_text()
    assert "| Fig. 7, Sec. IV-D: R_est at δ_est = 2 | 0.19 |" in report
    assert "short-horizon" not in report  # the task was given as is
    assert all(c.verdict == ("PASS" if c.ok else "DIFFERS") for c in res.checks)
    bounds = [c for c in res.checks if c.kind == "bound"]
    assert len(bounds) == 4 and all(c.ok for c in bounds)  # Facts 1, 2: P and d each
    # a second call reuses every episode
    again = reproduce(
        runs=3, out_dir=tmp_path, jobs=1, task=task, progress=False, episode_fn=fake_episode
    )
    assert again.stats.ran == 0 and again.stats.skipped == again.stats.total


def _row7(de, R, P, se=0.01, maxd=None):
    return {
        "delta_est": de,
        "R_est_mean": R,
        "R_est_se": se,
        "P_est_mean": P,
        "P_est_se": se,
        "max_d_est": P if maxd is None else maxd,
    }


def _row8(dc, R, P, maxd=None):
    return {
        "delta_ctrl": dc,
        "R_ctrl_mean": R,
        "R_ctrl_se": 0.01,
        "P_ctrl_mean": P,
        "P_ctrl_se": 0.0,
        "max_d_ctrl": P if maxd is None else maxd,
    }


def test_report_verdicts_follow_their_criteria():
    fig7 = [_row7(0.0, 1.0, 0.0), _row7(2.0, 0.21, 0.6), _row7(10.0, 0.05, 3.0, maxd=12.0)]
    fig8 = [_row8(0.0, 1.0, 0.0), _row8(1e-6, 0.4, 2e-7)]
    win = {
        "est": {"before": 0.01, "during": 0.2, "after": 0.02},
        "ctrl": {
            "before": 0.1,
            "during": 0.3,
            "after": 0.5,
            "late": 0.6,
            "earlier": 0.2,
            "late_from_s": 15.0,
        },
    }
    checks = {
        c.statement: c
        for c in paper_checks(
            fig7, fig8, win, window_labels=("a", "b", "c"), rates_per_s={"est": 5.0, "ctrl": 0.4}
        )
    }
    assert checks["Fig. 7, Sec. IV-D: R_est at δ_est = 2"].ok  # 0.21 vs 0.19: within 25 %
    assert checks["Fig. 7, Sec. IV-D: P_est at δ_est = 2"].ok
    assert not checks["Fact 1 (14): d_est ≤ δ_est at every step of every run"].ok  # 12 > 10
    assert checks["Fact 1, Fig. 7: P_est ≤ δ_est at every δ_est"].ok
    fig7[1] = _row7(2.0, 0.5, 0.6)
    c2 = {
        c.statement: c
        for c in paper_checks(
            fig7, fig8, win, window_labels=("a", "b", "c"), rates_per_s={"est": 5.0, "ctrl": 0.4}
        )
    }
    assert c2["Fig. 7, Sec. IV-D: R_est at δ_est = 2"].verdict == "DIFFERS"


def test_fig5_fallback_draws_an_episode_folder(tmp_path, task):
    fake_episode(task.with_overrides(delta_est=10.0), 0, out_dir=tmp_path / "ep")
    png = figures.plot_fig5_fallback(tmp_path / "ep", tmp_path / "fig5.png")
    assert png.stat().st_size > 1000


def test_importing_experiments_loads_no_matplotlib():
    code = (
        "import sys, evtele.experiments, evtele.experiments.figures, evtele.experiments.reproduce;"
        "print('matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_figures_are_modest_pngs(tmp_path):
    d = np.array([0.0, 1.0, 10.0])
    drawn = figures.plot_fig7(
        d,
        [1.0, 0.3, 0.05],
        [0.0, 0.4, 3.0],
        [0.0, 0.01, 0.2],
        tmp_path / "f.png",
        runs=5,
        delta_ctrl=1e-6,
    )
    np.testing.assert_array_equal(drawn["bound"], d)
    assert Path(tmp_path / "f.png").stat().st_size < 300_000
