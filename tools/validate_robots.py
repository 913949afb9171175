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
import sys
import time
import traceback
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", help="robot names or shipped task names (default: all)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--modes", nargs="*", default=["periodic", "event"])
    ap.add_argument("--long-duration", type=float, default=10.0)
    ap.add_argument("--no-long", action="store_true", help="only the tasks' own durations")
    ap.add_argument("--only-long", action="store_true", help="only --long-duration")
    ap.add_argument("--tol", type=float, default=0.10, help="pass: pos_err <= tol * distance")
    ap.add_argument("--jsonl", help="append each run as one JSON line to this file")
    args = ap.parse_args()

    shipped = shipped_tasks()
    names = args.tasks or (list(shipped) + in_scope())
    runs: list[Run] = []
    t_all = time.perf_counter()
    for name in names:
        try:
            task = build_task(name, shipped)
        except Exception as err:
            print(f"{name}: cannot build its task ({err})", file=sys.stderr)
            runs.append(Run(name, "-", 0, 0, False, *[np.nan] * 3, -1, np.nan, 0.0, str(err)))
            continue
        durations = [] if args.only_long else [task.duration_s]
        if not args.no_long and args.long_duration not in durations:
            durations.append(args.long_duration)
        for dur in durations:
            for mode in args.modes:
                for seed in range(args.seeds):
                    try:
                        r = run_one(task, mode, dur, seed, args.tol)
                    except Exception:  # pragma: no cover - a bug in this script
                        traceback.print_exc()
                        raise
                    runs.append(r)
                    tag = "ok  " if r.ok else "FAIL"
                    print(
                        f"{tag} {r.task:32s} {mode:8s} {dur:5.1f} s seed {seed}: |dq| "
                        f"{r.pos_err:.3g} rad of {r.dist:.3g} ({100 * r.ratio:.1f} %), |dv| "
                        f"{r.vel_err:.3g} rad/s, replan_failed {r.replan_failed}, "
                        f"{r.wall_s:.1f} s {r.error}",
                        flush=True,
                    )
                    if args.jsonl:
                        with open(args.jsonl, "a") as f:
                            f.write(json.dumps(r.__dict__ | {"ratio": r.ratio}) + "\n")
    print()
    print(
        f"{'task':32s} {'mode':8s} {'T s':>5s} {'runs':>4s} {'fail':>4s} {'max|dq| rad':>11s} "
        f"{'max %dist':>9s} {'max|dv| rad/s':>13s} {'replan_fail':>11s} {'lim viol rad':>12s}"
    )
    groups: dict[tuple, list[Run]] = {}
    for r in runs:
        groups.setdefault((r.task, r.mode, r.duration_s), []).append(r)
    for (task, mode, dur), rs in groups.items():
        pe = np.array([r.pos_err for r in rs])
        ratio = np.array([r.ratio for r in rs])
        ve = np.array([r.vel_err for r in rs])
        nfail = sum(not r.ok for r in rs)
        rf = sum(max(r.replan_failed, 0) for r in rs)
        lv = np.nanmax([r.limit_violation for r in rs]) if rs else np.nan
        print(
            f"{task:32s} {mode:8s} {dur:5.1f} {len(rs):4d} {nfail:4d} {np.nanmax(pe):11.3g} "
            f"{100 * np.nanmax(ratio):9.1f} {np.nanmax(ve):13.3g} {rf:11d} {lv:12.3g}"
        )
    n_fail = sum(not r.ok for r in runs)
    print(
        json.dumps(
            {
                "n_runs": len(runs),
                "n_failed": n_fail,
                "failed": sorted({f"{r.task}/{r.mode}/{r.duration_s:g}" for r in runs if not r.ok}),
                "wall_s": round(time.perf_counter() - t_all, 1),
            }
        )
    )
    return 0 if n_fail == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
