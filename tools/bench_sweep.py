#!/usr/bin/env python3
"""Sweep throughput: the local process pool against Dask (``--scheduler local:2``).

Runs the same episodes (the paper's task, delta_est = 10, delta_ctrl = 1e-6,
seeds 0..N-1) through :func:`evtele.experiments.runner.run_episodes` with the
local pool (``--jobs 2``, the default fork server) and then on a Dask LocalCluster of two
workers (127.0.0.1), each into a fresh temporary folder, and checks that both
gave the same records (all but the measured wall time). Reports per way:
episodes/s (start-up included), CPU s per episode (this process and its
reaped children, start-up included), and the ratio Dask / pool (target
>= 0.9).

It also measures a sweep worker's start-up: the CPU seconds a new worker
spends until it has run a one-step episode -- forked from the pool's warm fork
server (the default; the server's own one-off cost is reported beside it),
spawned from scratch (interpreter, imports, numba cache loading), and in a
fresh Dask worker (which has imported distributed before) -- and the bare
interpreter with ``import pinocchio, numpy`` for scale. Last line: one JSON
object.

    python tools/bench_sweep.py [--episodes 12] [--duration 20] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evtele.experiments.reproduce import paper_task, short_horizon
from evtele.experiments.runner import _SINGLE_THREAD_ENV, run_episodes, start_fork_server
from evtele.experiments.store import EpisodeKey


def _proc_cpu_s(pid: int, children: bool = True) -> float:
    """CPU s of process ``pid`` (and of its reaped children) from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    ticks = int(fields[11]) + int(fields[12])
    if children:
        ticks += int(fields[13]) + int(fields[14])
    return ticks / os.sysconf("SC_CLK_TCK")


def _fork_server_pid() -> int:
    from multiprocessing import forkserver

    return forkserver._forkserver._forkserver_pid or 0


def _cpu_s() -> float:
    """CPU s of this process, its reaped children and the fork server's reaped children
    (the pool's and Dask's workers are the fork server's children)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    pid = _fork_server_pid()
    server = _proc_cpu_s(pid) if pid else 0.0
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime + server


def _records(d: str) -> dict[str, bytes]:
    return {
        p.name: re.sub(rb'"wall_time_s":[^,}]+', b"", p.read_bytes())
        for p in sorted((Path(d) / "episodes").glob("*.json"))
    }


def _timed(task, keys, **kw) -> tuple[float, float, dict]:
    """(wall s, CPU s, records without wall time) of running ``keys`` afresh."""
    with tempfile.TemporaryDirectory(prefix="evtele-bench-") as d:
        t, c = time.perf_counter(), _cpu_s()
        st = run_episodes(task, keys, d, progress=False, **kw)
        wall = time.perf_counter() - t
        time.sleep(0.5)  # let the fork server reap its workers
        cpu = _cpu_s() - c
        if st.failed:
            raise SystemExit(f"bench_sweep: {len(st.failed)} episodes failed: {st.failed[0][1]}")
        return wall, cpu, _records(d)


def startup_probe() -> float:
    """In a fresh worker: CPU s until a one-step episode has run (imports, cache loads)."""
    from evtele.sim.episode import run_episode

    task = paper_task().with_overrides(duration_s=0.01)
    run_episode(task, 0)
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _bare_import_cpu_s() -> float:
    code = (
        "import resource, pinocchio, numpy; r = resource.getrusage(resource.RUSAGE_SELF); "
        "print(r.ru_utime + r.ru_stime)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout)


def _forkserver_cpu_s() -> float:
    """CPU s the fork server itself has used (its start-up and warm-up)."""
    pid = _fork_server_pid()
    return _proc_cpu_s(pid, children=False) if pid else float("nan")


def _pool_worker_startup_s(method: str) -> float:
    saved = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
    os.environ.update(_SINGLE_THREAD_ENV)
    try:
        ctx = mp.get_context(method)
        if method == "forkserver":
            start_fork_server()
        with ctx.Pool(1) as pool:
            return float(pool.apply(startup_probe))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _dask_worker_startup_s() -> tuple[float, float]:
    """(CPU s until a one-step episode has run, CPU s before) of a worker of the
    LocalCluster that ``--scheduler local:1`` starts."""
    from evtele.experiments.cluster import DaskRunner

    runner = DaskRunner("local:1")
    cluster, client = runner._open()
    try:
        base = client.run(lambda: sum(resource.getrusage(resource.RUSAGE_SELF)[:2]))
        after = client.run(startup_probe)
    finally:
        client.close()
        cluster.close()
        if runner._config is not None:
            runner._config.__exit__(None, None, None)
    (addr,) = after
    return float(after[addr]), float(base[addr])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=12, help="episodes per measurement")
    ap.add_argument("--duration", type=float, default=None, help="short-horizon variant, s")
    ap.add_argument("--workers", type=int, default=2, help="pool processes and Dask workers")
    args = ap.parse_args()
    task = paper_task()
    if args.duration is not None and args.duration != task.duration_s:
        task = short_horizon(task, args.duration)
    keys = [EpisodeKey(10.0, 1e-6, s) for s in range(args.episodes)]
    n = args.workers
    load0 = os.getloadavg()[0]
    out: dict = {
        "episodes": args.episodes,
        "steps_per_episode": task.n_steps,
        "workers": n,
        "load_average_1min_at_start": load0,
    }
    wall_p, cpu_p, rec_p = _timed(task, keys, jobs=n)
    print(
        f"local pool ({n} processes): {args.episodes} episodes in {wall_p:.1f} s = "
        f"{args.episodes / wall_p:.3f} episodes/s, {cpu_p / args.episodes:.2f} CPU s/episode"
    )
    wall_d, cpu_d, rec_d = _timed(task, keys, scheduler=f"local:{n}")
    same = rec_p == rec_d
    print(
        f"Dask local:{n}: {args.episodes} episodes in {wall_d:.1f} s = "
        f"{args.episodes / wall_d:.3f} episodes/s, {cpu_d / args.episodes:.2f} CPU s/episode; "
        f"same records: {same}"
    )
    ratio = wall_p / wall_d
    print(f"episodes/s Dask / pool: {ratio:.3f} (target >= 0.9)")
    bare = _bare_import_cpu_s()
    pool_start = _pool_worker_startup_s("forkserver")
    server = _forkserver_cpu_s()
    spawn_start = _pool_worker_startup_s("spawn")
    dask_start, dask_base = _dask_worker_startup_s()
    print(
        f"worker start-up (CPU s until a one-step episode has run; target <= 1): pool worker "
        f"forked from the warm fork server {pool_start:.3f} (the server, once per sweep: "
        f"{server:.2f}); spawned from scratch {spawn_start:.2f}; Dask worker "
        f"{dask_start - dask_base:.2f} beyond its own {dask_base:.2f}; bare "
        f"'import pinocchio, numpy': {bare:.2f}"
    )
    out.update(
        {
            "pool_wall_s": wall_p,
            "pool_episodes_per_s": args.episodes / wall_p,
            "pool_cpu_s_per_episode": cpu_p / args.episodes,
            "dask_wall_s": wall_d,
            "dask_episodes_per_s": args.episodes / wall_d,
            "dask_cpu_s_per_episode": cpu_d / args.episodes,
            "dask_to_pool_episodes_per_s_ratio": ratio,
            "same_records": same,
            "pool_worker_startup_cpu_s": pool_start,
            "fork_server_cpu_s": server,
            "spawned_worker_startup_cpu_s": spawn_start,
            "dask_worker_startup_cpu_s": dask_start - dask_base,
            "dask_worker_own_startup_cpu_s": dask_base,
            "bare_import_pinocchio_numpy_cpu_s": bare,
        }
    )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
