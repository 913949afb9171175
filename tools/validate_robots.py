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

Each record says which code produced it (``code``: the git commit, whether
the closed-loop sources differed from it, and ``digest``, a SHA-256 over the
closed-loop sources and the versions of the packages that compute the
dynamics, see :func:`code_state`), with its CPU time (``cpu_s``). The report
counts, per row, the records made by other code (a different digest, or none
recorded); ``--current-only`` leaves them out of the table and
``--rerun-other-code`` runs them again.

Usage::

    python tools/validate_robots.py                 # everything, 5 seeds, 3 s and 10 s
    python tools/validate_robots.py --tasks panda-reach xarm7 --seeds 2 --no-long
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import multiprocessing as mp
import os
import signal
import subprocess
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
    cpu_s: float = float("nan")  # CPU time of the process for this run (user + system)
    code: dict | None = None  # code_state() of the code that made the record (None: unknown)

    @property
    def ratio(self) -> float:
        return self.pos_err / max(self.dist, 1e-12)


# What the closed loop of an episode runs: the package (less what only presents
# or sweeps results), the shipped robots and tasks; and of this script the
# functions that build and run a task (the report code can change freely).
CLOSED_LOOP_SOURCES = ("evtele", "robots")
CLOSED_LOOP_FUNCTIONS = ("build_task", "run_one")
NOT_CLOSED_LOOP = ("evtele/viz", "evtele/cli.py", "evtele/experiments", "evtele/live")
DYNAMICS_PACKAGES = ("numpy", "numba", "pin", "proxsuite", "example-robot-data", "scipy")


def _closed_loop_files(root: Path) -> list[Path]:
    files = []
    for src in CLOSED_LOOP_SOURCES:
        p = root / src
        cands = [p] if p.is_file() else sorted(p.rglob("*")) if p.is_dir() else []
        for f in cands:
            rel = f.relative_to(root).as_posix()
            if (
                not f.is_file()
                or "__pycache__" in f.parts
                or f.suffix in (".pyc", ".nbi", ".nbc")
                or any(rel == x or rel.startswith(x + "/") for x in NOT_CLOSED_LOOP)
            ):
                continue
            files.append(f)
    return files


def _package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in DYNAMICS_PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


def code_state(root: Path = ROOT) -> dict:
    """Which code a run is made by: ``{"commit", "dirty", "digest"}``.

    ``digest``: SHA-256 (first 16 hex digits) over the path and bytes of every
    closed-loop source (``CLOSED_LOOP_SOURCES`` less ``NOT_CLOSED_LOOP``), the
    source of this script's ``CLOSED_LOOP_FUNCTIONS`` and the versions of
    ``DYNAMICS_PACKAGES``; two records with the same digest
    come from the same closed loop. ``commit``: ``git rev-parse HEAD`` (or
    ``"unknown"``); ``dirty``: the closed-loop sources differ from it.
    """
    h = hashlib.sha256()
    for f in _closed_loop_files(root):
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(f.read_bytes()).digest())
    for name in CLOSED_LOOP_FUNCTIONS:
        h.update(inspect.getsource(globals()[name]).encode())
    h.update(json.dumps(_package_versions(), sort_keys=True).encode())

    def git(*a: str) -> str:
        try:
            r = subprocess.run(["git", *a], cwd=root, capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return ""
        return r.stdout.strip() if r.returncode == 0 else ""

    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = bool(git("status", "--porcelain", "--", *CLOSED_LOOP_SOURCES))
    return {"commit": commit, "dirty": dirty, "digest": h.hexdigest()[:16]}


def same_code(r: Run, state: dict) -> bool:
    return bool(r.code) and r.code.get("digest") == state["digest"]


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
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = run_episode(t, seed)
    except Exception as err:  # a failed run is a result here, not the end of the check
        msg = f"{type(err).__name__}: {err}".splitlines()[0][:200]
        return Run(
            task.name, mode, duration_s, seed, False, np.nan, np.nan, np.nan, -1, np.nan,
            time.perf_counter() - t0, msg, time.process_time() - c0,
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
        time.perf_counter() - t0, "", time.process_time() - c0,
    )  # fmt: skip


def record_path(out: Path, task: str, mode: str, duration_s: float, seed: int) -> Path:
    return out / "runs" / f"{task}__{mode}__{duration_s:g}s__seed{seed}.json"


def write_record(path: Path, r: Run) -> None:
    """One run, written atomically: a record either exists complete or not at all.

    The caller sets ``r.code`` (:func:`code_state` of the code that ran it).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(r.__dict__ | {"ratio": r.ratio}, allow_nan=True) + "\n")
    os.replace(tmp, path)


def _read(p: Path) -> Run:
    d = json.loads(p.read_text())
    d.pop("ratio", None)
    return Run(**d)


def read_records(out: Path) -> list[Run]:
    """Every record in ``out/runs``; one written before records had ``code`` has ``None``."""
    return [_read(p) for p in sorted((out / "runs").glob("*.json"))]


def _job(args: tuple, state: dict) -> Run:
    """One run in a worker process (one thread: the machine is shared)."""
    name, mode, dur, seed, tol, path = args
    task = build_task(name, shipped_tasks())
    r = run_one(task, mode, dur, seed, tol)
    r.code = state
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
    cost = _recorded_cost(Path(args.out)) if args.cheap_first else {}

    def key(j: tuple) -> tuple:
        return (j[3] if args.seed_major else 0, cost.get(j[0], np.inf) if cost else 0)

    if args.seed_major or args.cheap_first:  # sorted() is stable: otherwise the plan's order
        jobs_short.sort(key=key)
        jobs_long.sort(key=key)
    return jobs_short + jobs_long


def _recorded_cost(out: Path) -> dict[str, float]:
    """Median seconds of the recorded runs per task (CPU if recorded, else wall), by robot name
    and by task name; what ``--cheap-first`` orders by (unrecorded tasks last)."""
    per: dict[str, list[float]] = {}
    for r in read_records(out) if (out / "runs").is_dir() else []:
        c = r.cpu_s if np.isfinite(r.cpu_s) else r.wall_s
        per.setdefault(r.task, []).append(c / max(r.duration_s, 1e-9))
    cost = {task: float(np.median(v)) for task, v in per.items()}
    for task, c in list(cost.items()):
        cost.setdefault(task.removesuffix("-default-reach"), c)
    return cost


def print_run(r: Run) -> None:
    tag = "ok  " if r.ok else "FAIL"
    print(
        f"{tag} {r.task:32s} {r.mode:8s} {r.duration_s:5.1f} s seed {r.seed}: |dq| "
        f"{r.pos_err:.3g} rad of {r.dist:.3g} ({100 * r.ratio:.1f} %), |dv| "
        f"{r.vel_err:.3g} rad/s, replan_failed {r.replan_failed}, "
        f"{r.wall_s:.1f} s {r.error}",
        flush=True,
    )


def table(runs: list[Run], state: dict | None = None) -> list[dict]:
    """One row per task, mode and duration; ``n_other_code``: records not made by ``state``."""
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
                "n_other_code": sum(not same_code(r, state) for r in rs) if state else 0,
                "cpu_s_median": _median([r.cpu_s for r in rs]),
            }
        )
    return rows


HEADER = (
    "| task | mode | T (s) | runs | failed | start-goal dist (rad) | max pos err (rad) "
    "| max pos err (% dist) | max vel err (rad/s) | replans failed | limit violation (rad) "
    "| CPU s per run (median) | other code |"
)


def _median(values: list[float]) -> float:
    """Median of the finite values (records written before ``cpu_s`` have NaN), else NaN."""
    v = [x for x in values if np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


def row_line(w: dict) -> str:
    cpu = f"{w['cpu_s_median']:.1f}" if np.isfinite(w["cpu_s_median"]) else ""
    return (
        f"| {w['task']} | {w['mode']} | {w['duration_s']:g} | {w['n_runs']} | {w['n_failed']} "
        f"| {w['dist']:.3g} | {w['max_pos_err']:.3g} | {w['max_ratio_pct']:.1f} "
        f"| {w['max_vel_err']:.3g} | {w['replan_failed']} | {w['limit_violation']:.3g} "
        f"| {cpu} "
        f"| {w['n_other_code'] or ''} |"
    )


def markdown(
    rows: list[dict], missing: list[tuple], seeds: int, state: dict, current_only: bool = False
) -> str:
    n_other = sum(w["n_other_code"] for w in rows)
    n_all = sum(w["n_runs"] for w in rows)
    dirty = " plus uncommitted changes to the closed-loop sources" if state["dirty"] else ""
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
        "load: law (20), the policy applied to the robot's own estimate). *CPU s per run* is",
        "the median CPU time (user + system, one thread) of a run, over the records that",
        "have it (records from before it was recorded have none).",
        "",
        f"**Code state.** This table was written for the closed-loop code with digest "
        f"`{state['digest']}` (commit `{state['commit'][:12]}`{dirty}; the digest covers the "
        "closed-loop sources and the dynamics packages' versions, see "
        "`code_state` in the script). "
        + (
            "Only records made by that code are counted (`--current-only`)."
            if current_only
            else (
                f"{n_all - n_other} of the {n_all} records were made by it; the column "
                "*other code* counts, per row, the records made by other code (another "
                "digest, or none recorded): those rows are not evidence for this code "
                "(`--rerun-other-code` runs them again)."
                if n_other
                else f"All {n_all} records were made by it."
            )
        ),
        "",
        HEADER,
        "|" + "---|" * 13,
    ]
    for w in rows:
        lines.append(row_line(w))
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
    ap.add_argument(
        "--cheap-first",
        action="store_true",
        help="run the tasks whose recorded runs cost least per second first",
    )
    ap.add_argument("--report", action="store_true", help="only write the table from the records")
    ap.add_argument("--md", help="write the Markdown table here (e.g. docs/ROBOTS.md)")
    ap.add_argument(
        "--rerun-other-code",
        action="store_true",
        help="run again the runs whose record was made by other code (see code_state)",
    )
    ap.add_argument(
        "--current-only",
        action="store_true",
        help="count only records made by the current code (the others count as not run)",
    )
    args = ap.parse_args()

    state = code_state()
    shipped = shipped_tasks()
    names = args.tasks or (list(shipped) + in_scope())
    jobs = plan(args, names, shipped)
    out = Path(args.out)

    def recorded(j: tuple, current: bool) -> bool:
        p = Path(j[-1])
        if not p.exists():
            return False
        return not current or same_code(_read(p), state)

    todo = [j for j in jobs if args.rerun or not recorded(j, args.rerun_other_code)]
    t_all = time.perf_counter()
    print(
        f"code: digest {state['digest']}, commit {state['commit'][:12]}"
        + (" (closed-loop sources changed since)" if state["dirty"] else "")
    )
    if not args.report:
        print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already recorded in {args.out}")
        if args.workers <= 1:
            _init_worker()
            for j in todo:
                print_run(_job(j, state))
        else:
            ctx = mp.get_context("spawn")
            ex = ProcessPoolExecutor(args.workers, ctx, initializer=_init_worker)
            # SIGTERM (kill PID) ends the workers too: they would go on writing records
            signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
            try:
                futs = [ex.submit(_job, j, state) for j in todo]
                for f in as_completed(futs):
                    print_run(f.result())
            finally:
                for proc in list(getattr(ex, "_processes", {}).values()):
                    proc.terminate()
                ex.shutdown(wait=False, cancel_futures=True)
    order = {p: i for i, p in enumerate(j[-1] for j in jobs)}
    runs = [
        r
        for r in read_records(out)
        if str(record_path(out, r.task, r.mode, r.duration_s, r.seed)) in order
        and (same_code(r, state) or not args.current_only)
    ]
    runs.sort(key=lambda r: order[str(record_path(out, r.task, r.mode, r.duration_s, r.seed))])
    missing = [j for j in jobs if not recorded(j, args.current_only)]
    rows = table(runs, state)
    print()
    print(HEADER)
    for w in rows:
        print(row_line(w) + (f" {w['errors']}" if w["errors"] else ""))
    if args.md:
        Path(args.md).write_text(markdown(rows, missing, args.seeds, state, args.current_only))
    n_fail = sum(not r.ok for r in runs)
    n_other = sum(not same_code(r, state) for r in runs)
    print(
        json.dumps(
            {
                "n_runs": len(runs),
                "n_failed": n_fail,
                "n_not_run": len(missing),
                "n_other_code": n_other,
                "code_digest": state["digest"],
                "commit": state["commit"],
                "failed": sorted({f"{r.task}/{r.mode}/{r.duration_s:g}" for r in runs if not r.ok}),
                "wall_s": round(time.perf_counter() - t_all, 1),
            }
        )
    )
    return 0 if n_fail == 0 and not missing and not n_other else 1


if __name__ == "__main__":
    sys.exit(main())
