#!/usr/bin/env python3
"""Sweep throughput: episodes per second on 1 core and on all cores.

Runs the same episodes (the paper's task, delta_est = 10, delta_ctrl = 1e-6,
seeds 0..N-1) through :func:`evtele.experiments.runner.run_episodes` first with
one process (in-process, as ``--jobs 1``), then with every core (worker
processes, as ``--jobs 0``), each into a fresh temporary folder, and checks
that both gave the same records. ``--start-methods spawn,forkserver`` times
the pool with each start method.

CPU seconds per episode (this process plus its workers, start-up included)
and the load average at the start are reported too: on a shared machine the
wall-clock speed-up means something only when nothing else runs. Last line:
one JSON object.

    python tools/bench_sweep.py [--episodes 8] [--duration 20] [--start-methods spawn]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time

from evtele.experiments.reproduce import paper_task, short_horizon
from evtele.experiments.runner import default_jobs, run_episodes
from evtele.experiments.store import EpisodeKey, EpisodeStore, task_fingerprint


def _cpu_s() -> float:
    """CPU seconds of this process and of its reaped children (the pool's workers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _timed(task, keys, jobs: int, start_method: str = "spawn") -> tuple[float, float, dict]:
    """(wall s, CPU s, what identifies each record) of running ``keys`` afresh."""
    with tempfile.TemporaryDirectory(prefix="evtele-bench-") as d:
        t, c = time.perf_counter(), _cpu_s()
        st = run_episodes(task, keys, d, jobs=jobs, progress=False, start_method=start_method)
        wall, cpu = time.perf_counter() - t, _cpu_s() - c
        if st.failed:
            raise SystemExit(f"bench_sweep: {len(st.failed)} episodes failed: {st.failed[0][1]}")
        store = EpisodeStore(d, task_fingerprint(task))
        recs = {k: store.load(k) for k in keys}
    ident = {
        k: (r["est_steps"], r["summary"]["P_est"], r["summary"]["final_error"])
        for k, r in recs.items()
    }
    return wall, cpu, ident


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=8, help="episodes per measurement")
    ap.add_argument("--duration", type=float, default=None, help="short-horizon variant, s")
    ap.add_argument("--start-methods", default="spawn", help="comma-separated: spawn,forkserver")
    args = ap.parse_args()
    task = paper_task()
    if args.duration is not None and args.duration != task.duration_s:
        task = short_horizon(task, args.duration)
    keys = [EpisodeKey(10.0, 1e-6, s) for s in range(args.episodes)]
    n = default_jobs()
    # warm-up: imports and the numba cache, so that 1 core is not charged for them
    with tempfile.TemporaryDirectory() as d:
        run_episodes(task.with_overrides(duration_s=1.0), keys[:1], d, jobs=1, progress=False)

    load0 = os.getloadavg()[0]
    wall1, cpu1, rec1 = _timed(task, keys, 1)
    print(
        f"1 process : {args.episodes} episodes in {wall1:.1f} s = "
        f"{args.episodes / wall1:.3f} episodes/s ({cpu1 / args.episodes:.2f} CPU s/episode)"
    )
    out = {
        "episodes": args.episodes,
        "steps_per_episode": task.n_steps,
        "duration_s": task.duration_s,
        "cores": n,
        "load_average_1min_at_start": load0,
        "wall_1_core_s": wall1,
        "episodes_per_s_1_core": args.episodes / wall1,
        "cpu_s_per_episode_1_core": cpu1 / args.episodes,
    }
    for sm in [s.strip() for s in args.start_methods.split(",") if s.strip()]:
        walln, cpun, recn = _timed(task, keys, n, sm)
        same = recn == rec1
        # forkserver's workers are the fork server's children, not ours: no rusage
        cpu_ep = cpun / args.episodes if sm != "forkserver" else None
        cpu_txt = f"{cpu_ep:.2f} CPU s/episode with start-up" if cpu_ep else "CPU time n/a"
        print(
            f"{n} processes ({sm}): {args.episodes} episodes in {walln:.1f} s = "
            f"{args.episodes / walln:.3f} episodes/s ({cpu_txt}), "
            f"speed-up {wall1 / walln:.2f}x, same records: {same}"
        )
        out[f"wall_{n}_cores_{sm}_s"] = walln
        out[f"episodes_per_s_{n}_cores_{sm}"] = args.episodes / walln
        out[f"cpu_s_per_episode_{n}_cores_{sm}"] = cpu_ep
        out[f"speedup_{sm}"] = wall1 / walln
        out[f"same_records_{sm}"] = same
    first = next(k for k in out if k.startswith("episodes_per_s_") and "cores_" in k)
    out["episodes_per_s_all_cores"] = out[first]
    if task.duration_s == paper_task().duration_s:  # the 50-run reproduction: 700 episodes
        out["full_reproduction_estimate_min"] = 700 / out["episodes_per_s_all_cores"] / 60
        print(
            "estimated full reproduction (700 episodes): "
            f"{out['full_reproduction_estimate_min']:.1f} min"
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
