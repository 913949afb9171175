#!/usr/bin/env python3
"""Start-up and loop time of the paper episode (Sec. IV: two-link arm, 20 s,
delta_est = 10, delta_ctrl = 1e-6), against a reference workload in the same run.

Figures (best of ``--runs``, since load only ever adds time):

- ``cold_run_s``: wall time of a fresh ``python -m evtele.cli run`` (the paper
  task), numba cache on disk;
- ``cold_loop_s``: that run's episode loop (its summary's ``wall_time_s``);
- ``bare_import_s``: wall time of a fresh ``python -c "import pinocchio, numpy"``;
- ``startup_overhead_s`` = ``cold_run_s - cold_loop_s - bare_import_s``: what
  evtele adds to start a run (target <= 0.3 s), from the run with the least
  start-up and the fastest bare import; ``startup_overhead_median_s`` the same
  from the medians (``--runs`` of each, alternated);
- ``warm_episode_s``: one episode's loop in a warm process;
- ``reference_s``: 200,000 calls of ``pinocchio.aba`` on the arm;
- ``episode_to_reference_ratio`` = ``warm_episode_s / reference_s`` (target:
  a loop of 0.5 s where the reference takes 0.17 s, i.e. <= 2.94; goal 1.47);
  the reference runs after each episode, and the same ratio in CPU seconds
  (``episode_to_reference_cpu_ratio``, which the load moves far less; the
  CPU episode includes its set-up, a few ms) is printed beside it;
- the same start-up in CPU seconds, which load inflates far less than wall
  time: ``startup_overhead_cpu_s`` = a fresh ``evtele run``'s CPU minus its
  loop's CPU minus the bare import's CPU (the totals as the kernel counts a
  child's CPU once it has ended, its teardown included; the loop's from inside).

A fresh run is ``python -m evtele.cli run``, which goes through the same entry
point as the ``evtele`` console script (``evtele.cli.entry``).

The children run without ``PYTHONDONTWRITEBYTECODE``, so that evtele's own
modules load from ``.pyc`` files as on an installed system (an editable
install in a shell with that variable set would compile every evtele module
at every start, about 0.15 s). Last line: one JSON object.

    python tools/bench_episode.py [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import time

import numpy as np
import pinocchio as pin

REFERENCE_CALLS = 200_000
#: The issue's targets: start-up <= 0.3 s; loop <= 0.5 s where the reference is 0.17 s.
TARGET_STARTUP_S = 0.3
TARGET_RATIO = 0.5 / 0.17


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("NUMBA_NUM_THREADS", "1")
    return env


def _wall(argv: list[str]) -> tuple[float, str]:
    t = time.perf_counter()
    out = subprocess.run(argv, capture_output=True, text=True, env=_env())
    wall = time.perf_counter() - t
    if out.returncode not in (0, 1):
        raise SystemExit(f"bench_episode: {' '.join(argv)} failed: {out.stderr[-2000:]}")
    return wall, out.stdout


#: A fresh ``python -m evtele.cli run``, as the wall-time runs start it, that reports
#: its episode loop's CPU seconds: an import hook wraps ``run_closed_loop`` when
#: the command line first imports ``evtele.sim.episode`` (so nothing is imported
#: earlier, or otherwise, than in a plain run), and an ``atexit`` handler, which
#: runs in the fast exit too, prints them.
_CPU_CHILD = """
import atexit, importlib.abc, importlib.util, json, resource, runpy, sys
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
box = {}
class Hook(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "evtele.sim.episode":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        exec_module = spec.loader.exec_module
        def wrap(mod):
            exec_module(mod)
            orig = mod.run_closed_loop
            def timed(*a, **k):
                c = cpu(); res = orig(*a, **k); box["loop"] = cpu() - c
                return res
            mod.run_closed_loop = timed
        spec.loader.exec_module = wrap
        return spec
sys.meta_path.insert(0, Hook())
atexit.register(lambda: print("BENCH-LOOP-CPU " + json.dumps(box.get("loop")), flush=True))
sys.argv = ["evtele", "run"]
runpy.run_module("evtele.cli", run_name="__main__", alter_sys=True)
"""


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _cpu_startup(py: str) -> tuple[float, float, float]:
    """(total CPU, loop CPU, bare-import CPU) of a fresh ``evtele run``.

    Totals are the children's CPU as the kernel counts it when they have ended
    (interpreter start and teardown included, as in the wall time); the loop's
    from inside the run.
    """
    c = _children_cpu()
    _, out = _wall([py, "-c", _CPU_CHILD])
    total = _children_cpu() - c
    line = [x for x in out.splitlines() if x.startswith("BENCH-LOOP-CPU ")]
    loop = json.loads(line[-1].split(" ", 1)[1]) if line else None
    if loop is None:
        raise SystemExit(f"bench_episode: the CPU run reported no loop:\n{out[-2000:]}")
    c = _children_cpu()
    _wall([py, "-c", "import pinocchio, numpy"])
    return total, float(loop), _children_cpu() - c


def reference_s(repeats: int = 3, clock=time.perf_counter) -> float:
    """Best time of 200,000 ``pinocchio.aba`` calls on the two-link arm (by ``clock``)."""
    from evtele.robot import load_robot

    r = load_robot("two_link_arm")
    m, d = r.model, r.model.createData()
    q, v, tau = np.array([0.3, 2.0]), np.array([0.1, -0.2]), np.array([0.5, 0.1])
    best = float("inf")
    for _ in range(repeats):
        t = clock()
        for _ in range(REFERENCE_CALLS):
            pin.aba(m, d, q, v, tau)
        best = min(best, clock() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    py = sys.executable
    _wall([py, "-m", "evtele.cli", "run", "--duration", "0.05"])  # writes .pyc, numba cache
    bare, cold, loops = [], [], []
    for _ in range(args.runs):
        bare.append(_wall([py, "-c", "import pinocchio, numpy"])[0])
        wall, text = _wall([py, "-m", "evtele.cli", "run"])
        m = re.search(r"wall time\s+([0-9.]+) s", text)
        if m is None:
            raise SystemExit(f"bench_episode: no wall time in the run's summary:\n{text}")
        cold.append(wall)
        loops.append(float(m.group(1)))
        print(f"fresh run: {wall:.3f} s wall, loop {loops[-1]:.3f} s; bare import {bare[-1]:.3f} s")
    beyond = np.asarray(cold) - np.asarray(loops)
    i = int(np.argmin(beyond))
    overhead = cold[i] - loops[i] - min(bare)
    overhead_median = float(np.median(beyond) - np.median(bare))
    cpus = [_cpu_startup(py) for _ in range(args.runs)]
    cpu_overhead = min(t - lp - b for t, lp, b in cpus)
    print(
        "fresh run, CPU s: "
        + "; ".join(f"total {t:.3f}, loop {lp:.3f}, bare import {b:.3f}" for t, lp, b in cpus)
    )

    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import run_episode
    from evtele.sim.task import load_task

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    run_episode(task.with_overrides(duration_s=2.0), seed=999)  # warm-up
    warm, warm_cpu, refs, refs_cpu = [], [], [], []
    for seed in range(args.runs):
        c = time.process_time()
        res = run_episode(task, seed=seed)
        warm_cpu.append(time.process_time() - c)
        warm.append(res.summary["wall_time_s"])
        # the reference next to each episode, so that both see the same load
        refs.append(reference_s(1))
        refs_cpu.append(reference_s(1, time.process_time))
        print(f"warm episode seed {seed}: loop {warm[-1]:.3f} s, {warm_cpu[-1]:.3f} CPU s")
    ref = min(refs)
    ratio = min(warm) / ref
    ratio_cpu = min(warm_cpu) / min(refs_cpu)
    print(
        f"start-up beyond 'import pinocchio, numpy': {overhead:.3f} s wall "
        f"(median {overhead_median:.3f} s), "
        f"{cpu_overhead:.3f} CPU s "
        f"(target <= {TARGET_STARTUP_S}); warm loop {min(warm):.3f} s; reference "
        f"({REFERENCE_CALLS} aba calls) {ref:.3f} s; ratio {ratio:.2f} "
        f"(target <= {TARGET_RATIO:.2f}); in CPU s {min(warm_cpu):.3f} / {min(refs_cpu):.3f} "
        f"= {ratio_cpu:.2f}"
    )
    out = {
        "cold_run_s": cold[i],
        "cold_loop_s": loops[i],
        "bare_import_s": min(bare),
        "startup_overhead_s": overhead,
        "startup_overhead_median_s": overhead_median,
        "startup_overhead_cpu_s": cpu_overhead,
        "cold_loop_cpu_s": min(lp for _, lp, _ in cpus),
        "warm_episode_s": min(warm),
        "reference_s": ref,
        "episode_to_reference_ratio": ratio,
        "warm_episode_cpu_s": min(warm_cpu),
        "reference_cpu_s": min(refs_cpu),
        "episode_to_reference_cpu_ratio": ratio_cpu,
        "target_startup_overhead_s": TARGET_STARTUP_S,
        "target_episode_to_reference_ratio": TARGET_RATIO,
        "runs": args.runs,
        "steps": task.n_steps,
        "load_average_1min": os.getloadavg()[0],
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
