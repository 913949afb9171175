"""Run many episodes of one task in parallel processes, skipping those already stored.

Three ways to run them, all giving the same records byte for byte: in this
process (``jobs=1``), on a pool of local worker processes (the default), or on
Dask distributed (``scheduler=``, see :mod:`evtele.experiments.cluster`).

Workers are forked from a fork server (``forkserver``), never from the sweep's
own process (Pinocchio, numba and BLAS threads there are not fork-safe): a
fresh process that imports the episode machinery and loads the compiled
kernels once (:mod:`evtele.experiments._preload`), so that a worker starts
warm instead of paying about 1 CPU s. ``start_method="spawn"`` starts each
worker from scratch instead. Workers ignore SIGINT (the parent handles it and
terminates them), and exit by themselves if their parent dies (a watchdog
thread notices the re-parenting; the fork server exits when the sweep dies),
so that a sweep killed with SIGKILL leaves no orphans computing. Each worker
writes its episode's record itself, atomically; the parent only counts and
shows progress (tqdm on stderr).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from evtele.experiments.store import EpisodeKey, EpisodeStore, make_record, task_fingerprint

__all__ = ["RunStats", "Computed", "run_episodes", "default_jobs", "compute_job", "store_computed"]

# Threads inside a worker only compete with the other workers for the cores.
_SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


@dataclass
class RunStats:
    """What one call of :func:`run_episodes` did."""

    total: int
    skipped: int  # already stored before this call
    ran: int = 0
    failed: list[tuple[EpisodeKey, str]] = field(default_factory=list)
    wall_s: float = 0.0
    jobs: int = 1
    where: str = "process(es)"  # what ``jobs`` counts: local processes or Dask workers

    @property
    def episodes_per_s(self) -> float:
        return self.ran / self.wall_s if self.wall_s > 0 else 0.0


def default_jobs() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class _Job:
    task: object  # evtele.sim.task.Task with the key's thresholds and params
    key: EpisodeKey
    out_dir: str
    fingerprint: str
    full: bool
    episode_fn: Callable | None = None


@dataclass
class Computed:
    """One episode computed away from its store: the record and, if asked, its full log."""

    key: EpisodeKey
    record: dict | None
    files: dict[str, bytes] | None  # full log: file name -> contents
    error: str | None
    wall_s: float


def compute_job(job: _Job, *, keep_files: bool) -> Computed:
    """Run one episode; its record (and full log if ``job.full``) come back, nothing stored.

    With ``keep_files`` the full log is written to a temporary folder and read
    back as bytes (a remote worker cannot write into the client's folder).
    """
    import tempfile

    t0 = time.perf_counter()
    try:
        if job.episode_fn is None:
            from evtele.sim.episode import run_episode as episode_fn
        else:
            episode_fn = job.episode_fn
        files = None
        if job.full and keep_files:
            with tempfile.TemporaryDirectory(prefix="evtele-full-") as tmp:
                res = episode_fn(job.task, job.key.seed, out_dir=tmp)
                files = {f.name: f.read_bytes() for f in sorted(Path(tmp).iterdir()) if f.is_file()}
        else:
            full_dir = EpisodeStore(job.out_dir, job.fingerprint).full_dir(job.key)
            res = episode_fn(job.task, job.key.seed, out_dir=full_dir if job.full else None)
        record = make_record(job.key, job.fingerprint, res.arrays, res.summary)
    except Exception as err:  # reported by the parent; the sweep goes on
        tb = traceback.format_exc(limit=6)
        return Computed(job.key, None, None, f"{type(err).__name__}: {err}\n{tb}", _since(t0))
    return Computed(job.key, record, files, None, _since(t0))


def _since(t0: float) -> float:
    return time.perf_counter() - t0


def store_computed(c: Computed, out_dir: str | Path, fingerprint: str) -> None:
    """Write what :func:`compute_job` returned, atomically: the full log first, then the
    record (a record that exists means the episode is complete)."""
    from evtele.sim.episode import atomic_write_bytes

    store = EpisodeStore(out_dir, fingerprint)
    if c.files:
        for name, data in c.files.items():
            atomic_write_bytes(store.full_dir(c.key) / name, data)
    if c.record is not None:
        store.save(c.record)


def _run_job(job: _Job) -> tuple[EpisodeKey, str | None, float]:
    """Run one episode and store it; returns (key, error text or None, wall time)."""
    c = compute_job(job, keep_files=False)
    if c.error is None:
        try:
            store_computed(c, job.out_dir, job.fingerprint)
        except Exception as err:
            return job.key, f"{type(err).__name__}: {err}", c.wall_s
    return c.key, c.error, c.wall_s


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent_pid:
            os._exit(3)


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the direct parent: the sweep under "spawn", the fork server under "forkserver"
    # (which itself exits when the sweep dies)
    parent = os.getppid()
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


def run_episodes(
    task,
    keys: Sequence[EpisodeKey],
    out_dir: str | Path,
    *,
    jobs: int = 0,
    full_keys: Sequence[EpisodeKey] = (),
    progress: bool = True,
    desc: str = "episodes",
    start_method: str | None = None,
    episode_fn: Callable | None = None,
    variants: Mapping[tuple, object] | None = None,
    scheduler: str | None = None,
) -> RunStats:
    """Make sure every episode in ``keys`` is stored under ``out_dir/episodes/``.

    ``task`` is the base task; each episode runs ``task`` with the key's
    thresholds and seed. Episodes already stored are skipped; for those in
    ``full_keys`` the complete log (episode.npz) is kept as well. ``jobs`` = 0
    uses every core; ``jobs`` = 1 runs in this process. A failing episode is
    reported in the returned stats (and not stored, so a rerun retries it).

    ``episode_fn(task, seed, out_dir=None) -> EpisodeResult`` replaces
    :func:`evtele.sim.episode.run_episode` (it must be picklable by reference,
    i.e. a module-level function, for ``jobs`` > 1).

    ``variants`` maps a key's ``params`` to the task its episodes run (the base
    task with those task keys set, see :func:`evtele.experiments.sweep.variant_task`);
    without it every key must have no params. ``scheduler`` (``"local:N"`` or a
    Dask scheduler's address) runs the episodes on Dask instead of local processes.
    """
    from tqdm import tqdm

    fp = task_fingerprint(task)
    store = EpisodeStore(out_dir, fp)
    # seed-major order: an interrupted sweep has its first seeds at every point,
    # and the ETA averages over all kinds of episodes from the start
    keys = sorted(set(keys), key=lambda k: (k.seed, k.sort_key()))
    full = set(full_keys)
    variants = dict(variants) if variants is not None else {(): task}
    for k in keys:
        if k.params not in variants:
            from evtele.errors import ConfigError

            raise ConfigError(f"episode {k.stem}: no task for its params {dict(k.params)}")
    store.check_compatible(keys)
    todo = [k for k in keys if not store.is_done(k, full=k in full)]
    cluster = None
    if scheduler is not None:
        from evtele.experiments.cluster import DaskRunner

        cluster = DaskRunner(scheduler, jobs=jobs)
        jobs, where = cluster.n_workers_hint, "Dask worker(s)"
    else:
        jobs = default_jobs() if jobs <= 0 else jobs
        jobs = max(1, min(jobs, len(todo))) if todo else 1
        where = "process(es)"
    stats = RunStats(total=len(keys), skipped=len(keys) - len(todo), jobs=jobs, where=where)
    print(
        f"evtele: {desc}: {stats.total} episodes, {stats.skipped} already done (skipped), "
        f"running {len(todo)} on {jobs} {where}",
        file=sys.stderr,
    )
    if not todo:
        return stats
    work = [
        _Job(
            replace(variants[k.params], delta_est=k.delta_est, delta_ctrl=k.delta_ctrl),
            k,
            str(out_dir),
            fp,
            k in full,
            episode_fn,
        )
        for k in todo
    ]
    bar = tqdm(
        total=len(work), desc=desc, unit="ep", file=sys.stderr, disable=not progress, smoothing=0.1
    )
    t0 = time.perf_counter()
    try:
        if cluster is not None:
            stats.jobs = cluster.run(work, stats, bar, _count)
        elif jobs == 1:
            for job in work:
                _count(stats, _run_job(job), bar)
        else:
            _run_pool(work, jobs, stats, bar, start_method)
    finally:
        stats.wall_s = time.perf_counter() - t0
        bar.close()
    return stats


def _count(stats: RunStats, result: tuple[EpisodeKey, str | None, float], bar) -> None:
    key, err, _ = result
    if err is None:
        stats.ran += 1
    else:
        stats.failed.append((key, err))
        bar.write(f"evtele: episode {key.stem} failed: {err.splitlines()[0]}", file=sys.stderr)
    bar.update(1)


def default_start_method() -> str:
    """``forkserver`` where the platform has it (Linux, macOS), else ``spawn``."""
    return "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"


@contextlib.contextmanager
def _single_thread_env():
    """Environment of the processes started inside: one thread each for BLAS and numba."""
    saved = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
    os.environ.update(_SINGLE_THREAD_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def start_fork_server(extra_preload: Sequence[str] = ()) -> None:
    """Start this process's fork server now, warm (:mod:`evtele.experiments._preload`)
    and single-threaded; nothing happens if it runs already. Processes forked from it
    -- the pool's workers, and Dask's under ``--scheduler local:N`` -- start warm."""
    from multiprocessing import forkserver

    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["evtele.experiments._preload", *extra_preload])
    with _single_thread_env():
        forkserver.ensure_running()


def _run_pool(work: list[_Job], jobs: int, stats: RunStats, bar, start_method: str | None) -> None:
    ctx = mp.get_context(start_method or default_start_method())
    if ctx.get_start_method() == "forkserver":
        start_fork_server()
    with _single_thread_env():  # inherited by the workers spawned now
        pool = ctx.Pool(jobs, initializer=_worker_init)
    try:
        for result in pool.imap_unordered(_run_job, work, chunksize=1):
            _count(stats, result, bar)
        pool.close()
    except BaseException:
        pool.terminate()  # an interrupt: stop the workers now, keep what is stored
        raise
    finally:
        pool.join()
