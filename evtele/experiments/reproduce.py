"""The paper's Sec. IV end to end: ``evtele reproduce [--runs 50] [--out DIR]``.

One pool of episodes serves every figure (a point shared by two figures runs once):

- Fig. 7: delta_ctrl = 1e-6, delta_est in {0, 0.5, 1, 2, 5, 10, 20, 50, 100};
- Fig. 8: delta_est = 10, delta_ctrl in {0, 1e-7, 1e-6, 1e-5, 3e-5, 1e-4};
- Fig. 6: the runs of (delta_est, delta_ctrl) = (10, 1e-6), a point of both;
- Fig. 5: the first of those runs, whose complete log is kept.

Seeds are ``seed0 .. seed0+runs-1`` at every point. Written to DIR:
``episodes/`` (resumable records), ``results.csv`` (one row per episode),
``aggregated.csv`` (every point), ``fig6.csv``, ``fig7.csv``, ``fig8.csv`` (the
numbers each figure plots), ``fig5.png`` .. ``fig8.png`` and ``report.md``.

``--duration D`` (D different from the task's 20 s) runs a short-horizon
variant for quick checks: duration D, the 50x noise window moved to the middle
third [D/3, 2D/3), and replanning every min(1 s, D/6) so that several control
decisions happen. Its numbers are not the paper's and the report says so.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evtele.experiments.metrics import binned_rate, gamma_matrix, window_mean
from evtele.experiments.runner import RunStats, run_episodes
from evtele.experiments.store import EpisodeKey, EpisodeStore, summary_of, task_fingerprint
from evtele.experiments.sweep import (
    aggregated_columns,
    aggregated_rows,
    check_runs,
    code_version,
    log_line,
)
from evtele.experiments.tables import RESULT_COLUMNS, result_row, write_csv

__all__ = [
    "PAPER_DELTA_EST",
    "PAPER_DELTA_CTRL",
    "FIG7_DELTA_CTRL",
    "FIG8_DELTA_EST",
    "FIG6_BIN_S",
    "ReproducePlan",
    "ReproduceResult",
    "paper_task",
    "short_horizon",
    "reproduce",
    "reproduce_main",
]

PAPER_DELTA_EST: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
PAPER_DELTA_CTRL: tuple[float, ...] = (0.0, 1e-7, 1e-6, 1e-5, 3e-5, 1e-4)
FIG7_DELTA_CTRL = 1e-6
FIG8_DELTA_EST = 10.0
FIG6_BIN_S = 0.1  # Fig. 6: gamma_est averaged over runs and over 0.1 s bins

FIG7_COLUMNS = aggregated_columns()
FIG8_COLUMNS = aggregated_columns()
FIG6_COLUMNS = ("series", "t_s", "bin_s", "mean", "n_runs")


def paper_task():
    """robots/two_link_arm/reach.toml, the paper's Sec. IV."""
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.task import load_task

    return load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")


def short_horizon(task, duration_s: float):
    """The test-sized variant: ``duration_s``, noise window in the middle third,
    replanning every ``min(replan_period_s, duration_s / 6)``."""
    from evtele.sim.task import NoiseWindow

    w = task.noise_windows[0] if task.noise_windows else NoiseWindow(0.0, 0.0, 50.0, True)
    d = float(duration_s)
    return task.with_overrides(
        duration_s=d,
        noise_windows=(NoiseWindow(d / 3, 2 * d / 3, w.scale, w.robot_knows),),
        replan_period_s=min(task.replan_period_s, d / 6),
    )


@dataclass(frozen=True)
class ReproducePlan:
    """Which episodes each figure uses."""

    task: Any
    runs: int
    seed0: int = 0
    delta_est: tuple[float, ...] = PAPER_DELTA_EST
    delta_ctrl: tuple[float, ...] = PAPER_DELTA_CTRL

    @property
    def seeds(self) -> range:
        return range(self.seed0, self.seed0 + self.runs)

    @property
    def fig7_keys(self) -> list[EpisodeKey]:
        return [EpisodeKey(de, FIG7_DELTA_CTRL, s) for de in self.delta_est for s in self.seeds]

    @property
    def fig8_keys(self) -> list[EpisodeKey]:
        return [EpisodeKey(FIG8_DELTA_EST, dc, s) for dc in self.delta_ctrl for s in self.seeds]

    @property
    def fig6_keys(self) -> list[EpisodeKey]:
        return [EpisodeKey(FIG8_DELTA_EST, FIG7_DELTA_CTRL, s) for s in self.seeds]

    @property
    def example_key(self) -> EpisodeKey:
        return self.fig6_keys[0]

    def all_keys(self) -> list[EpisodeKey]:
        return sorted(set(self.fig7_keys) | set(self.fig8_keys) | set(self.fig6_keys))


@dataclass
class ReproduceResult:
    out_dir: Path
    stats: RunStats
    files: dict[str, Path]
    checks: list
    plotted: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


def _noise_window(task) -> tuple[float, float]:
    if task.noise_windows:
        w = max(task.noise_windows, key=lambda w: w.scale)
        return w.start_s, w.end_s
    return task.duration_s / 3, 2 * task.duration_s / 3


def fig6_data(task, records: Sequence[dict], bin_s: float = FIG6_BIN_S) -> dict[str, np.ndarray]:
    """gamma_est averaged over runs and time bins (at the bin centres), and gamma_ctrl
    averaged over runs at each decision step."""
    K, ts = records[0]["n_steps"], records[0]["ts_s"]
    g_est = gamma_matrix([r["est_steps"] for r in records], K)
    t0, t1, rate = binned_rate(g_est, ts, bin_s)
    ctrl_steps = np.asarray(records[0]["ctrl_steps"])
    g_ctrl = np.asarray([r["gamma_ctrl"] for r in records], dtype=float)
    return {
        "t_est_s": (t0 + t1) / 2,
        "bin_est_s": t1 - t0,
        "rate_est": rate,
        "per_step_est": g_est.mean(axis=0),
        "t_ctrl_s": ctrl_steps * ts,
        "rate_ctrl": g_ctrl.mean(axis=0),
        "ts_s": np.asarray(ts),
        "replan_s": np.asarray(task.replan_period_s),
    }


def fig6_windows(
    task, d: dict[str, np.ndarray]
) -> tuple[dict[str, dict[str, float]], tuple[str, str, str]]:
    """Mean trigger rates before, during and after the high-noise window.

    Control rates leave out the first decision (it always sends); ``ctrl`` also
    holds ``"late"``, the mean over the last quarter of the decisions, and
    ``"earlier"``, the mean over the decisions before them (the late ramp of Fig. 6).
    """
    a, b = _noise_window(task)
    T = task.duration_s
    t_steps = np.arange(len(d["per_step_est"])) * float(d["ts_s"])
    est = {
        "before": window_mean(t_steps, d["per_step_est"], 0.0, a),
        "during": window_mean(t_steps, d["per_step_est"], a, b),
        "after": window_mean(t_steps, d["per_step_est"], b, T),
    }
    tc, rc = d["t_ctrl_s"][1:], d["rate_ctrl"][1:]  # the first decision always sends
    ctrl = {
        "before": window_mean(tc, rc, 0.0, a),
        "during": window_mean(tc, rc, a, b),
        "after": window_mean(tc, rc, b, T + 1.0),
    }
    n_late = max(1, len(rc) // 4)
    ctrl["late"] = float(rc[-n_late:].mean()) if len(rc) else float("nan")
    ctrl["earlier"] = float(rc[:-n_late].mean()) if len(rc) > n_late else float("nan")
    ctrl["late_from_s"] = float(tc[-n_late]) if len(tc) else float("nan")
    labels = (f"0–{a:g} s", f"{a:g}–{b:g} s", f"{b:g}–{T:g} s")
    return {"est": est, "ctrl": ctrl}, labels


def _fig6_rows(d: dict[str, np.ndarray], runs: int) -> list[dict[str, Any]]:
    rows = [
        {
            "series": "gamma_est",
            "t_s": float(t),
            "bin_s": float(w),
            "mean": float(v),
            "n_runs": runs,
        }
        for t, w, v in zip(d["t_est_s"], d["bin_est_s"], d["rate_est"], strict=True)
    ]
    rows += [
        {
            "series": "gamma_ctrl",
            "t_s": float(t),
            "bin_s": float(d["replan_s"]),
            "mean": float(v),
            "n_runs": runs,
        }
        for t, v in zip(d["t_ctrl_s"], d["rate_ctrl"], strict=True)
    ]
    return rows


def _col(rows, name) -> np.ndarray:
    return np.asarray([float(r[name]) for r in rows])


def reproduce(
    *,
    runs: int = 50,
    out_dir: str | Path = "out/reproduce",
    jobs: int = 0,
    duration_s: float | None = None,
    seed0: int = 0,
    progress: bool = True,
    task=None,
    episode_fn=None,
    scheduler: str | None = None,
) -> ReproduceResult:
    """Run (or complete) every episode of Sec. IV, then write CSVs, figures and report.md.

    ``task`` replaces the paper's task file, ``episode_fn`` the episode runner
    (see :func:`~evtele.experiments.runner.run_episodes`).
    """
    from evtele.experiments import figures
    from evtele.experiments.report import paper_checks, render_report

    check_runs(runs, seed0, jobs)
    # Import now what the end needs, so that the parent runs the same code as the
    # workers it spawns (a tree edited during a long run cannot break the end).
    import evtele.sim.episode  # noqa: F401

    fig5 = figures.fig5_plotter()
    base = task if task is not None else paper_task()
    variant = duration_s is not None and float(duration_s) != base.duration_s
    if variant:
        base = short_horizon(base, float(duration_s))
    out = Path(out_dir)
    plan = ReproducePlan(base, runs, seed0)
    t_start = time.perf_counter()
    code = code_version()  # of the code the workers import now, not after the run
    stats = run_episodes(
        base,
        plan.all_keys(),
        out,
        jobs=jobs,
        full_keys=[plan.example_key],
        progress=progress,
        desc="reproduce",
        episode_fn=episode_fn,
        scheduler=scheduler,
    )
    what = f"reproduce runs={runs} duration_s={base.duration_s:g}"
    with open(Path(out) / "sweep.log", "a") as f:
        f.write(log_line(stats, what, code) + "\n")
    if stats.failed:
        key, err = stats.failed[0]
        from evtele.errors import EvteleError

        raise EvteleError(
            f"{len(stats.failed)} episode(s) failed, e.g. {key.stem}: "
            f"{err.splitlines()[0]}; rerun to retry them"
        )
    store = EpisodeStore(out, task_fingerprint(base))
    records = {k: store.load(k) for k in plan.all_keys()}
    summaries = {k: summary_of(r) for k, r in records.items()}
    files: dict[str, Path] = {}
    all_sorted = [summaries[k] for k in sorted(summaries)]
    files["results"] = write_csv(
        out / "results.csv", [result_row(s) for s in all_sorted], RESULT_COLUMNS
    )
    files["aggregated"] = write_csv(
        out / "aggregated.csv", aggregated_rows(all_sorted, plan.all_keys()), aggregated_columns()
    )

    fig7_rows = aggregated_rows([summaries[k] for k in plan.fig7_keys], plan.fig7_keys)
    fig8_rows = aggregated_rows([summaries[k] for k in plan.fig8_keys], plan.fig8_keys)
    files["fig7.csv"] = write_csv(out / "fig7.csv", fig7_rows, FIG7_COLUMNS)
    files["fig8.csv"] = write_csv(out / "fig8.csv", fig8_rows, FIG8_COLUMNS)
    d6 = fig6_data(base, [records[k] for k in plan.fig6_keys])
    files["fig6.csv"] = write_csv(out / "fig6.csv", _fig6_rows(d6, runs), FIG6_COLUMNS)

    plotted: dict[str, dict[str, np.ndarray]] = {}
    c7 = [_col(fig7_rows, c) for c in ("delta_est", "R_est_mean", "P_est_mean", "P_est_se")]
    plotted["fig7"] = figures.plot_fig7(
        *c7, out / "fig7.png", runs=runs, delta_ctrl=FIG7_DELTA_CTRL
    )
    c8 = [_col(fig8_rows, c) for c in ("delta_ctrl", "R_ctrl_mean", "P_ctrl_mean", "P_ctrl_se")]
    plotted["fig8"] = figures.plot_fig8(*c8, out / "fig8.png", runs=runs, delta_est=FIG8_DELTA_EST)
    plotted["fig6"] = figures.plot_fig6(
        d6["t_est_s"], d6["rate_est"], d6["t_ctrl_s"], d6["rate_ctrl"], out / "fig6.png",
        runs=runs, bin_s=FIG6_BIN_S, noise_windows=[_noise_window(base)],
    )  # fmt: skip
    files["fig6.png"], files["fig7.png"], files["fig8.png"] = (
        out / f"fig{i}.png" for i in (6, 7, 8)
    )
    files["fig5.png"] = figures.plot_fig5(
        store.full_dir(plan.example_key), out / "fig5.png", plotter=fig5
    )

    windows, labels = fig6_windows(base, d6)
    ex = summaries[plan.fig6_keys[0]]
    T = base.duration_s
    fig6_s = [summaries[k] for k in plan.fig6_keys]
    rates = {
        "est": float(np.mean([s["n_est"] for s in fig6_s])) / T,
        "ctrl": float(np.mean([s["n_ctrl"] for s in fig6_s])) / T,
    }
    checks = paper_checks(fig7_rows, fig8_rows, windows, window_labels=labels, rates_per_s=rates)
    wall = time.perf_counter() - t_start
    walls = np.asarray([s["wall_time_s"] for s in summaries.values()], dtype=float)
    history = (out / "sweep.log").read_text().splitlines()
    header = _header(base, plan, stats, wall, variant, ex, walls, history)
    text = render_report(
        checks, header=header, fig7=fig7_rows, fig8=fig8_rows, notes=_notes(variant)
    )
    from evtele.sim.episode import atomic_write_bytes

    atomic_write_bytes(out / "report.md", text.encode())
    files["report"] = out / "report.md"
    return ReproduceResult(out, stats, files, checks, plotted)


def _header(
    task,
    plan: ReproducePlan,
    stats: RunStats,
    wall_s: float,
    variant: bool,
    ex: dict,
    episode_walls: np.ndarray,
    history: Sequence[str],
) -> list[str]:
    a, b = _noise_window(task)
    what = (
        "**short-horizon variant** (not the paper's configuration)"
        if variant
        else ("the paper's configuration")
    )
    cfg = (
        f"{what}: {task.duration_s:g} s, 50× process noise in {a:g}–{b:g} s, "
        f"replanning every {task.replan_period_s:g} s"
    )
    v = ex.get("versions", {})
    names = ("python", "evtele", "pin", "numpy", "proxsuite", "numba")
    vers = ", ".join(f"{k} {v[k]}" for k in names if k in v)
    seeds = f"{plan.seed0}..{plan.seed0 + plan.runs - 1}"
    return [
        f"Task `{task.name}` ({cfg}); {plan.runs} runs per point, seeds {seeds}; "
        f"task fingerprint `{task_fingerprint(task)}`.",
        "",
        f"{stats.total} episodes; this invocation reused {stats.skipped} and ran {stats.ran} "
        f"on {stats.jobs} process(es) in {wall_s:.0f} s. One episode took "
        f"{np.mean(episode_walls):.2f} s on average (median {np.median(episode_walls):.2f} s, "
        f"max {np.max(episode_walls):.2f} s; {np.sum(episode_walls):.0f} s in all).",
        "",
        "Runs that filled this folder (`sweep.log`; `code` is the git commit of the workers):",
        "",
        *[f"    {line}" for line in history],
        "",
        f"Versions: {vers}." if vers else "",
        "",
        f"Figures: `fig5.png` (example run, seed {plan.example_key.seed}), `fig6.png`, "
        "`fig7.png`, `fig8.png`; plotted numbers in `fig6.csv`, `fig7.csv`, `fig8.csv`; "
        "every episode in `results.csv`.",
    ]


_NOTES = (
    "R and P are the paper's Sec. IV-D metrics: R = messages / opportunities, P = mean over "
    "runs of the time-average of d_est (per step) or d_ctrl (per decision); ± is one standard "
    "error over the runs.",
    "The paper leaves several choices unstated (README, robot model). A sensitivity study at "
    "delta_est = 2 (docs/REPRODUCTION.md, 20 runs per variant) found that the initial "
    "covariance, the centres of mass, the float format and the replanning period move R_est "
    "by at most 0.002, while the measurement noise and the argument order of the KL "
    "divergence move R_est and P_est far more; the paper's two numbers are compared with a "
    "tolerance.",
    "The first control decision always sends (the robot has no policy yet); the Fig. 6 "
    "control pattern is measured on the later decisions.",
)
_VARIANT_NOTE = (
    "This is the short-horizon variant (--duration): its numbers are not comparable with the "
    "paper's; only the machinery and the bounds are checked."
)


def _notes(variant: bool) -> list[str]:
    return ([_VARIANT_NOTE] if variant else []) + list(_NOTES)


def reproduce_main(args) -> int:
    """``evtele reproduce``: exit 0 when the report's bound checks (Facts 1, 2) pass."""
    from evtele.transport.config import with_link_flags

    linked = with_link_flags(args, paper_task())
    encoding = getattr(args, "policy_encoding", None)
    if encoding is not None:
        linked = linked.with_overrides(policy_encoding=encoding)
    res = reproduce(
        task=None if linked.link is None and encoding is None else linked,
        runs=args.runs,
        out_dir=args.out,
        jobs=args.jobs,
        duration_s=args.duration,
        seed0=getattr(args, "seed0", 0),
        progress=not getattr(args, "no_progress", False),
        scheduler=getattr(args, "scheduler", None),
    )
    print(
        f"reproduce: {res.stats.total} episodes ({res.stats.skipped} reused, {res.stats.ran} run)"
    )
    w = max(len(c.statement) for c in res.checks)
    for c in res.checks:
        print(f"  {c.verdict:<8} {c.statement:<{w}}  {c.measured}")
    print(f"  report: {res.files['report']}")
    bounds = [c for c in res.checks if c.kind == "bound"]
    facts_ok = bool(bounds) and all(c.ok for c in bounds)  # no bound checked: not a pass
    if not facts_ok:
        print("evtele: a bound of Fact 1 or Fact 2 failed; see the report", file=sys.stderr)
    return 0 if facts_ok else 1
