"""Closed-loop validation of every in-scope robot and every shipped task (not a test; long).

For each robot of ``tests/robots_in_scope.txt`` (its default task, built by
``evtele.sim.task.default_task``) and each shipped task ``robots/*/*.toml``,
run ``--seeds`` episodes in each mode:

- ``periodic``: delta_est = 0 (the paper's baseline: an estimate every step);
- ``event``: the task's own thresholds;

at the task's duration and, with ``--long``, also at ``--long-duration`` s
(10 s by default). A run passes when it finishes (no exception) and its final
joint-position error ``|q_K - q_goal|`` is at most ``--tol`` (10 %) of the
start-goal distance ``|q_0 - q_goal|``. The table gives, per task and mode,
the worst position error (rad, or m for prismatic joints, as a Euclidean norm
over the joints), its ratio to the start-goal distance, the worst final
joint-velocity error (rad/s), the replans that failed (kept the previous
policy) and the joint-limit violation. The last line is one JSON object.

Usage::

    python tools/validate_robots.py                 # everything, 5 seeds, 3 s and 10 s
    python tools/validate_robots.py --tasks panda-reach xarm7 --seeds 2 --no-long
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Run:
    task: str
    mode: str
    duration_s: float
    seed: int
    ok: bool
    pos_err: float
    dist: float
    vel_err: float
    replan_failed: int
    limit_violation: float
    wall_s: float
    error: str = ""

    @property
    def ratio(self) -> float:
        return self.pos_err / max(self.dist, 1e-12)


def shipped_tasks() -> dict[str, Path]:
    from evtele.sim.task import load_task

    out = {}
    for p in sorted((ROOT / "robots").glob("*/*.toml")):
        out[load_task(p).name] = p
    return out


def in_scope() -> list[str]:
    lines = (ROOT / "tests" / "robots_in_scope.txt").read_text().splitlines()
    return [s.strip() for s in lines if s.strip() and not s.startswith("#")]


def build_task(name: str, shipped: dict[str, Path]):
    """A shipped task by its name (e.g. ``panda-reach``), else the robot's default task."""
    from evtele.sim.task import default_task, load_task

    if name in shipped:
        return load_task(shipped[name])
    return default_task(name)


def run_one(task, mode: str, duration_s: float, seed: int, tol: float) -> Run:
    from evtele.sim.episode import run_episode

    over = {"duration_s": duration_s}
    if mode == "periodic":
        over["delta_est"] = 0.0
    t = task.with_overrides(**over)
    t0 = time.perf_counter()
    try:
        res = run_episode(t, seed)
    except Exception as err:  # a failed run is a result here, not the end of the check
        msg = f"{type(err).__name__}: {err}".splitlines()[0][:200]
        return Run(
            task.name, mode, duration_s, seed, False, np.nan, np.nan, np.nan, -1, np.nan,
            time.perf_counter() - t0, msg,
        )  # fmt: skip
    A, s = res.arrays, res.summary
    nq = len(task.x0) // 2  # in-scope robots have nq = nv
    xK, xg, x0 = A["x_true"][-1], np.asarray(task.x_goal), A["x_true"][0]
    pos_err = float(np.linalg.norm(xK[:nq] - xg[:nq]))
    dist = float(np.linalg.norm(x0[:nq] - xg[:nq]))
    vel_err = float(np.linalg.norm(xK[nq:] - xg[nq:]))
    ok = bool(np.isfinite(pos_err) and pos_err <= tol * dist)
    return Run(
        task.name, mode, duration_s, seed, ok, pos_err, dist, vel_err,
        int(s.get("replan_failed", 0)), float(s.get("joint_limit_violation", 0.0)),
        time.perf_counter() - t0,
    )  # fmt: skip


def record_path(out: Path, task: str, mode: str, duration_s: float, seed: int) -> Path:
    return out / "runs" / f"{task}__{mode}__{duration_s:g}s__seed{seed}.json"


def write_record(path: Path, r: Run) -> None:
    """One run, written atomically: a record either exists complete or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(r.__dict__ | {"ratio": r.ratio}, allow_nan=True) + "\n")
    os.replace(tmp, path)


def read_records(out: Path) -> list[Run]:
    runs = []
    for p in sorted((out / "runs").glob("*.json")):
        d = json.loads(p.read_text())
        d.pop("ratio", None)
        runs.append(Run(**d))
    return runs


def _job(args: tuple) -> Run:
    """One run in a worker process (one thread: the machine is shared)."""
    name, mode, dur, seed, tol, path = args
    task = build_task(name, shipped_tasks())
    r = run_one(task, mode, dur, seed, tol)
    write_record(Path(path), r)
    return r


def _init_worker() -> None:
    for k in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(k, "1")


def plan(args, names: list[str], shipped: dict[str, Path]) -> list[tuple]:
    """All runs, the tasks' own durations first, then --long-duration (the order they run in)."""
    jobs_short, jobs_long = [], []
    for name in names:
        task = build_task(name, shipped)
        durs = [] if args.only_long else [task.duration_s]
        if not args.no_long and args.long_duration not in durs:
            durs.append(args.long_duration)
        for dur in durs:
            dest = jobs_long if dur == args.long_duration and dur != task.duration_s else jobs_short
            for mode in args.modes:
                for seed in range(args.seeds):
                    path = record_path(Path(args.out), task.name, mode, dur, seed)
                    dest.append((name, mode, dur, seed, args.tol, str(path)))
    if args.seed_major:  # every task gets seed 0, then seed 1, ...: a cut-off run covers them all
        jobs_short.sort(key=lambda j: j[3])
        jobs_long.sort(key=lambda j: j[3])
    return jobs_short + jobs_long


def print_run(r: Run) -> None:
    tag = "ok  " if r.ok else "FAIL"
    print(
        f"{tag} {r.task:32s} {r.mode:8s} {r.duration_s:5.1f} s seed {r.seed}: |dq| "
        f"{r.pos_err:.3g} rad of {r.dist:.3g} ({100 * r.ratio:.1f} %), |dv| "
        f"{r.vel_err:.3g} rad/s, replan_failed {r.replan_failed}, "
        f"{r.wall_s:.1f} s {r.error}",
        flush=True,
    )


def table(runs: list[Run]) -> list[dict]:
    groups: dict[tuple, list[Run]] = {}
    for r in runs:
        groups.setdefault((r.task, r.mode, r.duration_s), []).append(r)
    rows = []
    for (task, mode, dur), rs in groups.items():
        pe = np.array([r.pos_err for r in rs], float)
        rows.append(
            {
                "task": task,
                "mode": mode,
                "duration_s": dur,
                "n_runs": len(rs),
                "n_failed": sum(not r.ok for r in rs),
                "dist": float(np.nanmax([r.dist for r in rs])),
                "max_pos_err": float(np.nanmax(pe)) if np.isfinite(pe).any() else np.nan,
                "max_ratio_pct": 100 * float(np.nanmax([r.ratio for r in rs])),
                "max_vel_err": float(np.nanmax([r.vel_err for r in rs])),
                "replan_failed": sum(max(r.replan_failed, 0) for r in rs),
                "limit_violation": float(np.nanmax([r.limit_violation for r in rs])),
                "errors": sorted({r.error for r in rs if r.error}),
            }
        )
    return rows


HEADER = (
    "| task | mode | T (s) | runs | failed | start-goal dist (rad) | max pos err (rad) "
    "| max pos err (% dist) | max vel err (rad/s) | replans failed | limit violation (rad) |"
)


def markdown(rows: list[dict], missing: list[tuple], seeds: int) -> str:
    lines = [
        "# Closed-loop validation of every robot",
        "",
        "Written by `python tools/validate_robots.py --report --md docs/ROBOTS.md` from the",
        "per-run records (`out/validate_robots/runs/*.json`) that",
        "`python tools/validate_robots.py --workers 2` writes (it resumes: a run already",
        "recorded is not run again); do not edit by hand. Each row is one task, mode",
        f"and duration over seeds 0..{seeds - 1}. `periodic` is delta_est = 0 (an estimate every",
        "step, the paper's baseline); `event` is the task's own thresholds. A run passes when",
        "it finishes and its final joint-position error |q_K - q_goal| (Euclidean norm over",
        "the joints, rad; m for prismatic joints) is at most 10 % of the start-goal distance",
        "|q_0 - q_goal|. The velocity error is |v_K - v_goal| (rad/s; m/s for prismatic",
        "joints) at the end of the run. The tasks are the shipped `robots/*/*.toml` and each",
        "in-scope robot's default task (`evtele.sim.task.default_task`; law (19), the",
        "policy applied to the predicted state, except asr_twodof, which gravity does not",
        "load: law (20), the policy applied to the robot's own estimate).",
        "",
        HEADER,
        "|" + "---|" * 11,
    ]
    for w in rows:
        lines.append(
            f"| {w['task']} | {w['mode']} | {w['duration_s']:g} | {w['n_runs']} | {w['n_failed']} "
            f"| {w['dist']:.3g} | {w['max_pos_err']:.3g} | {w['max_ratio_pct']:.1f} "
            f"| {w['max_vel_err']:.3g} | {w['replan_failed']} | {w['limit_violation']:.3g} |"
        )
    n = sum(w["n_runs"] for w in rows)
    nf = sum(w["n_failed"] for w in rows)
    lines += ["", f"{n} runs, {nf} failed."]
    if missing:
        lines += ["", f"Not run ({len(missing)} runs):", ""]
        grouped: dict[tuple, list[int]] = {}
        for name, mode, dur, seed, *_ in missing:
            grouped.setdefault((name, mode, dur), []).append(seed)
        for (name, mode, dur), seeds_ in grouped.items():
            lines.append(f"- {name} {mode} {dur:g} s: seeds {', '.join(map(str, seeds_))}")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", help="robot names or shipped task names (default: all)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--modes", nargs="*", default=["periodic", "event"])
    ap.add_argument("--long-duration", type=float, default=10.0)
    ap.add_argument("--no-long", action="store_true", help="only the tasks' own durations")
    ap.add_argument("--only-long", action="store_true", help="only --long-duration")
    ap.add_argument("--tol", type=float, default=0.10, help="pass: pos_err <= tol * distance")
    ap.add_argument("--workers", type=int, default=1, help="processes running episodes")
    ap.add_argument(
        "--out",
        default=str(ROOT / "out" / "validate_robots"),
        help="folder of the per-run records (runs/*.json); runs already recorded are skipped",
    )
    ap.add_argument("--rerun", action="store_true", help="run again runs already recorded")
    ap.add_argument(
        "--seed-major", action="store_true", help="run seed 0 of every task first, then seed 1..."
    )
    ap.add_argument("--report", action="store_true", help="only write the table from the records")
    ap.add_argument("--md", help="write the Markdown table here (e.g. docs/ROBOTS.md)")
    args = ap.parse_args()

    shipped = shipped_tasks()
    names = args.tasks or (list(shipped) + in_scope())
    jobs = plan(args, names, shipped)
    todo = [j for j in jobs if args.rerun or not Path(j[-1]).exists()]
    t_all = time.perf_counter()
    if not args.report:
        print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already recorded in {args.out}")
        if args.workers <= 1:
            _init_worker()
            for j in todo:
                print_run(_job(j))
        else:
            ctx = mp.get_context("spawn")
            ex = ProcessPoolExecutor(args.workers, ctx, initializer=_init_worker)
            # SIGTERM (kill PID) ends the workers too: they would go on writing records
            signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
            try:
                futs = [ex.submit(_job, j) for j in todo]
                for f in as_completed(futs):
                    print_run(f.result())
            finally:
                for proc in list(getattr(ex, "_processes", {}).values()):
                    proc.terminate()
                ex.shutdown(wait=False, cancel_futures=True)
    wanted = {j[-1] for j in jobs}
    runs = [r for r in read_records(Path(args.out))]
    runs = [
        r
        for r in runs
        if str(record_path(Path(args.out), r.task, r.mode, r.duration_s, r.seed)) in wanted
    ]
    order = {p: i for i, p in enumerate(j[-1] for j in jobs)}
    runs.sort(
        key=lambda r: order[str(record_path(Path(args.out), r.task, r.mode, r.duration_s, r.seed))]
    )
    missing = [j for j in jobs if not Path(j[-1]).exists()]
    rows = table(runs)
    print()
    print(HEADER)
    for w in rows:
        print(
            f"| {w['task']} | {w['mode']} | {w['duration_s']:g} | {w['n_runs']} | {w['n_failed']} "
            f"| {w['dist']:.3g} | {w['max_pos_err']:.3g} | {w['max_ratio_pct']:.1f} "
            f"| {w['max_vel_err']:.3g} | {w['replan_failed']} | {w['limit_violation']:.3g} |"
            + (f" {w['errors']}" if w["errors"] else "")
        )
    if args.md:
        Path(args.md).write_text(markdown(rows, missing, args.seeds))
    n_fail = sum(not r.ok for r in runs)
    print(
        json.dumps(
            {
                "n_runs": len(runs),
                "n_failed": n_fail,
                "n_not_run": len(missing),
                "failed": sorted({f"{r.task}/{r.mode}/{r.duration_s:g}" for r in runs if not r.ok}),
                "wall_s": round(time.perf_counter() - t_all, 1),
            }
        )
    )
    return 0 if n_fail == 0 and not missing else 1


if __name__ == "__main__":
    sys.exit(main())
