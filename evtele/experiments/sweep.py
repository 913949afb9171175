"""Monte-Carlo sweep over one threshold (Sec. IV-D): ``evtele sweep``.

    evtele sweep --task FILE --param delta_est --values 0,0.5,1,2 --runs 50 [--jobs N] --out DIR

For every value and every seed ``seed0 .. seed0+runs-1`` one episode runs with
that threshold (the other one as in the task file). The output folder holds

- ``episodes/<key>.json``: one record per finished episode (resumable; see
  :mod:`evtele.experiments.store`);
- ``results.csv``: one row per episode (:data:`~evtele.experiments.tables.RESULT_COLUMNS`);
- ``aggregated.csv``: per value, mean and standard error over the runs of
  R_est, P_est, R_ctrl, P_ctrl, final error and bytes, the largest d_est and
  d_ctrl seen, and whether Facts 1 and 2 held in every run;
- ``sweep.log``: one line per invocation (episodes total / skipped / run / failed).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evtele.errors import ConfigError
from evtele.experiments.metrics import AGGREGATED_METRICS, aggregate
from evtele.experiments.runner import RunStats, run_episodes
from evtele.experiments.store import EpisodeKey, EpisodeStore, summary_of, task_fingerprint
from evtele.experiments.tables import RESULT_COLUMNS, result_row, write_csv

__all__ = [
    "PARAMS",
    "SweepResult",
    "parse_values",
    "sweep_keys",
    "run_sweep",
    "load_summaries",
    "aggregated_rows",
    "aggregated_columns",
    "check_runs",
    "resolve_task",
    "sweep_main",
]

PARAMS = ("delta_est", "delta_ctrl")


@dataclass
class SweepResult:
    stats: RunStats
    summaries: list[dict[str, Any]]  # one per episode, sorted by (value, seed)
    aggregated: dict[float, dict[str, Any]]  # value -> aggregated metrics
    results_csv: Path
    aggregated_csv: Path


def parse_values(text: str, param: str = "value") -> list[float]:
    """``"0,0.5,1"`` -> ``[0.0, 0.5, 1.0]``; each value a finite number >= 0, no repeats."""
    parts = [p.strip() for p in str(text).split(",")]
    if not text or not any(parts):
        raise ConfigError(f"--values: give a comma-separated list of {param} values, e.g. 0,0.5,1")
    out: list[float] = []
    for p in parts:
        if not p:
            raise ConfigError(f"--values {text!r}: empty entry; use e.g. 0,0.5,1")
        try:
            v = float(p)
        except ValueError:
            raise ConfigError(f"--values {text!r}: {p!r} is not a number") from None
        if not math.isfinite(v) or v < 0:
            raise ConfigError(f"--values {text!r}: {param} must be finite and >= 0, got {p}")
        if v in out:
            raise ConfigError(f"--values {text!r}: {p} appears twice")
        out.append(v)
    return out


def check_runs(runs: int, seed0: int = 0, jobs: int = 0) -> None:
    if runs <= 0:
        raise ConfigError(f"--runs must be >= 1, got {runs}")
    if seed0 < 0:
        raise ConfigError(f"--seed0 must be >= 0, got {seed0}")
    if jobs < 0:
        raise ConfigError(f"--jobs must be >= 0 (0 = all cores), got {jobs}")


def sweep_keys(
    task, param: str, values: Sequence[float], runs: int, seed0: int = 0
) -> list[EpisodeKey]:
    """The episodes of a sweep: every value of ``param`` times seeds ``seed0 .. seed0+runs-1``."""
    if param not in PARAMS:
        raise ConfigError(f"--param {param!r} is unknown; use one of {', '.join(PARAMS)}")
    keys = []
    for v in values:
        de = v if param == "delta_est" else task.delta_est
        dc = v if param == "delta_ctrl" else task.delta_ctrl
        keys.extend(EpisodeKey(de, dc, seed0 + i) for i in range(runs))
    return keys


def load_summaries(task, keys: Sequence[EpisodeKey], out_dir: str | Path) -> list[dict[str, Any]]:
    """Episode summaries of the stored ``keys``, in the order given (missing ones left out)."""
    store = EpisodeStore(out_dir, task_fingerprint(task))
    return [summary_of(store.load(k)) for k in keys if store.is_done(k)]


def aggregated_columns(first: Sequence[str] = ()) -> list[str]:
    cols = list(first) + ["delta_est", "delta_ctrl", "n_runs"]
    for m in AGGREGATED_METRICS:
        cols += [f"{m}_mean", f"{m}_se"]
    return cols + [
        "max_d_est",
        "max_d_ctrl",
        "fact1_ok",
        "fact2_ok",
        "fact1_settled_ok",
        "predictors_agree",
        "desync_events",
    ]


def aggregated_rows(summaries: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (delta_est, delta_ctrl) pair, sorted, with means and standard errors."""
    agg = aggregate(summaries, lambda s: (float(s["delta_est"]), float(s["delta_ctrl"])))
    return [{"delta_est": de, "delta_ctrl": dc, **a} for (de, dc), a in agg.items()]


def _append_log(out: Path, line: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "sweep.log", "a") as f:
        f.write(line + "\n")


def code_version() -> str:
    """``git`` HEAD of the evtele checkout, ``+dirty`` if evtele/ has local changes."""
    root = Path(__file__).resolve().parents[2]
    git = ["git", "--no-optional-locks", "-C", str(root)]
    try:
        head = subprocess.run(
            [*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            [*git, "status", "--porcelain", "--", "evtele"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (head or "unknown") + ("+dirty" if dirty else "")


def log_line(stats: RunStats, what: str, code: str | None = None) -> str:
    """One line of sweep.log: when, what, how many episodes ran or were skipped, code version."""
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
    return (
        f"{stamp} {what}: total={stats.total} skipped={stats.skipped} ran={stats.ran} "
        f"failed={len(stats.failed)} jobs={stats.jobs} wall_s={stats.wall_s:.1f} "
        f"code={code or code_version()}"
    )


def run_sweep(
    task,
    param: str,
    values: Sequence[float],
    *,
    runs: int,
    out_dir: str | Path,
    jobs: int = 0,
    seed0: int = 0,
    progress: bool = True,
    episode_fn=None,
) -> SweepResult:
    """Run (or complete) a sweep and write results.csv and aggregated.csv.

    ``episode_fn`` replaces the episode runner
    (see :func:`~evtele.experiments.runner.run_episodes`).
    """
    check_runs(runs, seed0, jobs)
    import evtele.sim.episode  # noqa: F401  (now: the code the workers get, see reproduce)

    out = Path(out_dir)
    keys = sweep_keys(task, param, values, runs, seed0)
    code = code_version()  # of the code the workers import now, not after the sweep
    stats = run_episodes(
        task, keys, out, jobs=jobs, progress=progress, desc=f"sweep {param}", episode_fn=episode_fn
    )
    what = f"sweep {param}={','.join(repr(v) for v in values)} runs={runs}"
    _append_log(out, log_line(stats, what, code))
    summaries = load_summaries(task, keys, out)
    summaries.sort(key=lambda s: (s[param], s["seed"]))
    res_csv = write_csv(out / "results.csv", [result_row(s) for s in summaries], RESULT_COLUMNS)
    rows = aggregated_rows(summaries)
    agg_csv = write_csv(out / "aggregated.csv", rows, aggregated_columns())
    return SweepResult(
        stats=stats,
        summaries=summaries,
        aggregated={r[param]: r for r in rows},
        results_csv=res_csv,
        aggregated_csv=agg_csv,
    )


def resolve_task(name: str, duration_s: float | None = None):
    """A task file path, or a path relative to the shipped ``robots/`` folder."""
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.task import load_task

    p = Path(name)
    if not p.is_file() and (SHIPPED_ROBOTS_DIR / name).is_file():
        p = SHIPPED_ROBOTS_DIR / name
    return load_task(p).with_overrides(duration_s=duration_s)


def sweep_main(args) -> int:
    """``evtele sweep``: exit 0 if every episode ran and held Facts 1 and 2, else 1."""
    values = parse_values(args.values, args.param)
    check_runs(args.runs, args.seed0, args.jobs)
    from evtele.cli import with_link_flags

    task = with_link_flags(args, resolve_task(args.task, args.duration))
    res = run_sweep(
        task,
        args.param,
        values,
        runs=args.runs,
        out_dir=args.out,
        jobs=args.jobs,
        seed0=args.seed0,
        progress=not getattr(args, "no_progress", False),
    )
    st = res.stats
    print(
        f"sweep {args.param}: {st.total} episodes ({st.skipped} skipped, {st.ran} run, "
        f"{len(st.failed)} failed) in {st.wall_s:.1f} s on {st.jobs} process(es)"
    )
    w = max(len(args.param), 8)
    print(f"  {args.param:>{w}}  {'R_est':>7} {'P_est':>10} {'R_ctrl':>7} {'P_ctrl':>10}  facts")
    for v, a in res.aggregated.items():
        ok = "held" if a["fact1_ok"] and a["fact2_ok"] else "VIOLATED"
        print(
            f"  {v:>{w}g}  {a['R_est_mean']:7.3f} {a['P_est_mean']:10.4g} "
            f"{a['R_ctrl_mean']:7.3f} {a['P_ctrl_mean']:10.4g}  {ok}"
        )
    print(f"  results in {res.results_csv} and {res.aggregated_csv}")
    for key, err in st.failed:
        print(f"evtele: episode {key.stem} failed: {err.splitlines()[0]}", file=sys.stderr)
    facts = all(a["fact1_ok"] and a["fact2_ok"] for a in res.aggregated.values())
    return 0 if facts and not st.failed else 1
