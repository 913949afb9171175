#!/usr/bin/env python3
"""Wall time of one paper episode (Sec. IV: two-link arm, 20 s, delta_est = 10,
delta_ctrl = 1e-6), in-process, memory transport.

Also times a fixed Pinocchio reference workload in the same run (2000 ABA
derivative calls on the arm) so that numbers from different machines can be
compared as a ratio. Last line: one JSON object.

    python tools/bench_episode.py [--runs 3] [--duration 20]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import pinocchio as pin

from evtele.robot import SHIPPED_ROBOTS_DIR, load_robot
from evtele.sim.episode import run_episode
from evtele.sim.task import load_task


def reference_workload_s() -> float:
    r = load_robot("two_link_arm")
    m, d = r.model, r.model.createData()
    q, v, tau = np.zeros(2), np.zeros(2), np.zeros(2)
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(2000):
            pin.computeABADerivatives(m, d, q, v, tau)
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=None)
    args = ap.parse_args()
    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml").with_overrides(
        duration_s=args.duration
    )
    # warm-up: numba compile cache, imports
    run_episode(task.with_overrides(duration_s=2.0), seed=999)
    times, iters = [], []
    for seed in range(args.runs):
        t = time.perf_counter()
        res = run_episode(task, seed=seed)
        times.append(time.perf_counter() - t)
        iters.append(res.summary["ilqg_iterations_total"])
        s = res.summary
        print(
            f"seed {seed}: {times[-1]:.3f} s  n_est={s['n_est']} n_ctrl={s['n_ctrl']} "
            f"iLQG iterations={iters[-1]} final_error={s['final_error']:.3g}"
        )
    ref = reference_workload_s()
    out = {
        "episode_wall_s_mean": statistics.mean(times),
        "episode_wall_s_min": min(times),
        "episode_wall_s_max": max(times),
        "runs": args.runs,
        "steps": task.n_steps,
        "ilqg_iterations_mean": statistics.mean(iters),
        "reference_2000_aba_derivatives_s": ref,
        "episode_over_reference": statistics.mean(times) / ref,
    }
    mean, best = out["episode_wall_s_mean"], out["episode_wall_s_min"]
    print(f"episode wall time: mean {mean:.3f} s, min {best:.3f} s")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
