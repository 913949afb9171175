"""Episodes of a sweep on Dask distributed: ``--scheduler ADDRESS`` or ``--scheduler local:N``.

- ``local:N`` starts a :class:`distributed.LocalCluster` of N single-threaded
  worker processes on this machine, bound to 127.0.0.1, without a dashboard,
  forked from the same warm fork server as the local pool's workers (see
  :mod:`evtele.experiments.runner`);
- ``ADDRESS`` (``tcp://host:8786``) joins an existing scheduler, started for
  example with ``dask scheduler`` and joined by ``dask worker ADDRESS`` on other
  machines, or by dask-jobqueue on a SLURM cluster (docs/CLUSTER.md).

The records are the local pool's, byte for byte: a worker computes an episode
and its record (:func:`~evtele.experiments.runner.compute_job`) and sends them
back; the client writes them into its folder (the workers need no shared
file system). Episodes go out in batches of a few, so that the scheduler's
cost per task (a few ms) stays small against an episode's (about 1 s); a
progress bar follows the batches' futures.

Before the first batch, and again inside every batch, a worker compares its
evtele version, git commit and a hash of its evtele sources with the client's
and refuses to run (:class:`WorkerMismatch`) if any differs: episodes computed
by other code must not be mixed into a sweep.

A worker lost in the middle of a sweep (killed, its machine gone) costs only
the batch it was running: the scheduler gives that batch to another worker
(``distributed.scheduler.allowed-failures`` times, default 3; after that its
episodes are reported failed and a rerun retries them).
"""

from __future__ import annotations

import functools
import hashlib
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from evtele.errors import ConfigError, EvteleError

__all__ = [
    "WorkerMismatch",
    "DaskRunner",
    "parse_scheduler",
    "worker_identity",
    "check_identity",
    "run_batch",
]

#: Threads inside a worker only compete with the other workers for the cores.
_SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}
_MAX_BATCH = 8


class WorkerMismatch(EvteleError):
    """A Dask worker runs another evtele (version, git commit or sources) than the client."""


def parse_scheduler(text: str) -> tuple[str, int | str]:
    """``"local:N"`` -> ``("local", N)``; ``"tcp://host:port"`` (or ``host:port``) -> address."""
    t = str(text).strip()
    if t.startswith("local"):
        _, _, n = t.partition(":")
        try:
            workers = int(n)
        except ValueError:
            workers = 0
        if workers < 1:
            raise ConfigError(
                f"--scheduler {text!r}: give local:N with N >= 1 worker processes, e.g. local:2"
            )
        return "local", workers
    if not t or " " in t:
        raise ConfigError(
            f"--scheduler {text!r}: give a Dask scheduler address (tcp://host:8786) or local:N"
        )
    return "address", t if "://" in t else f"tcp://{t}"


def _source_hash() -> str:
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


@functools.cache
def worker_identity() -> dict[str, str]:
    """This process's evtele: version, git commit (``+dirty``) and a hash of its sources."""
    import evtele
    from evtele.experiments.sweep import code_version

    return {"evtele": evtele.__version__, "commit": code_version(), "sources": _source_hash()}


def check_identity(expected: dict[str, str], where: str = "this worker") -> None:
    """Raise :class:`WorkerMismatch` unless this process runs the ``expected`` evtele."""
    mine = worker_identity()
    diff = [f"{k} {mine.get(k)} != client's {v}" for k, v in expected.items() if mine.get(k) != v]
    if diff:
        raise WorkerMismatch(
            f"{where} runs another evtele ({'; '.join(diff)}); install the client's "
            "commit on every worker and restart them"
        )


def _set_single_thread() -> None:
    import os

    for k, v in _SINGLE_THREAD_ENV.items():
        os.environ.setdefault(k, v)


def run_batch(jobs: Sequence[Any], expected: dict[str, str]) -> list[Any]:
    """On a worker: refuse if its evtele differs, else compute every episode of the batch."""
    import socket

    check_identity(expected, f"Dask worker on {socket.gethostname()}")
    _set_single_thread()
    from evtele.experiments.runner import compute_job

    return [compute_job(j, keep_files=True) for j in jobs]


def batch_size(n_episodes: int, n_workers: int) -> int:
    """A few episodes per task: about four batches per worker, at most 8 episodes each."""
    return max(1, min(_MAX_BATCH, math.ceil(n_episodes / (4 * max(1, n_workers)))))


class DaskRunner:
    """Runs the jobs of :func:`~evtele.experiments.runner.run_episodes` on Dask."""

    def __init__(
        self,
        scheduler: str,
        *,
        jobs: int = 0,
        wait_s: float = 60.0,
        expected: dict[str, str] | None = None,
    ) -> None:
        self.kind, self.target = parse_scheduler(scheduler)
        self.wait_s = wait_s
        self.expected = expected  # the identity workers must have; None: this process's
        self._config = None  # the Dask config set while a LocalCluster runs
        try:
            import distributed  # noqa: F401
        except ImportError as err:  # a dependency, but say so clearly if it is missing
            raise ConfigError(
                f"--scheduler needs the 'distributed' package ({err}); pip install distributed"
            ) from err

    @property
    def n_workers_hint(self) -> int:
        return int(self.target) if self.kind == "local" else 0

    def _open(self):
        from distributed import Client, LocalCluster

        if self.kind == "local":
            from evtele.experiments.runner import default_start_method, start_fork_server

            if default_start_method() == "forkserver":
                # the nannies fork their workers from the warm fork server
                import dask

                start_fork_server(("distributed",))
                self._config = dask.config.set(
                    {"distributed.worker.multiprocessing-method": "forkserver"}
                )
            cluster = LocalCluster(
                n_workers=int(self.target),
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                worker_dashboard_address=None,
                silence_logs=50,  # its ERROR lines at shutdown are noise; failures are counted
                env=dict(_SINGLE_THREAD_ENV),
            )
            client = Client(cluster)
            client.wait_for_workers(int(self.target), timeout=self.wait_s)
            return cluster, client
        try:
            client = Client(str(self.target), timeout=self.wait_s)
        except OSError as err:
            raise ConfigError(
                f"--scheduler {self.target}: cannot reach the Dask scheduler ({err}); "
                "start it with 'dask scheduler' and check the address"
            ) from err
        try:
            client.wait_for_workers(1, timeout=self.wait_s)
        except TimeoutError as err:
            client.close()
            raise ConfigError(
                f"--scheduler {self.target}: no worker joined within {self.wait_s:g} s; "
                "start workers with 'dask worker ADDRESS'"
            ) from err
        return None, client

    def run(self, work: Sequence[Any], stats, bar, count: Callable) -> int:
        """Run ``work`` (a list of jobs), count each result, store it; returns the worker count."""
        from distributed import as_completed

        from evtele.experiments.runner import store_computed

        expected = dict(self.expected or worker_identity())
        cluster, client = self._open()
        futures: list[Any] = []
        try:
            # refuse before anything runs if a worker already there differs
            idents = client.run(worker_identity)
            for addr, ident in sorted(idents.items()):
                diff = {k: v for k, v in expected.items() if ident.get(k) != v}
                if diff:
                    raise WorkerMismatch(
                        f"Dask worker {addr} runs another evtele ({ident}, client {expected}); "
                        "install the client's commit on every worker and restart them"
                    )
            n_workers = max(1, len(idents))
            size = batch_size(len(work), n_workers)
            batches = [list(work[i : i + size]) for i in range(0, len(work), size)]
            for i, b in enumerate(batches):
                fut = client.submit(run_batch, b, expected, pure=False, priority=-i)
                fut.batch = b  # type: ignore[attr-defined]
                futures.append(fut)
            for fut in as_completed(futures):
                batch = fut.batch
                try:
                    results = fut.result()
                except WorkerMismatch:
                    raise
                except Exception as err:  # e.g. KilledWorker after allowed-failures
                    msg = f"{type(err).__name__}: {err} (Dask batch of {len(batch)} episodes)"
                    for job in batch:
                        count(stats, (job.key, msg, 0.0), bar)
                    continue
                for c in results:
                    err_text = c.error
                    if err_text is None:
                        try:
                            store_computed(c, batch[0].out_dir, batch[0].fingerprint)
                        except OSError as err:
                            err_text = f"{type(err).__name__}: {err} (storing the record)"
                    count(stats, (c.key, err_text, c.wall_s), bar)
            return n_workers
        except BaseException:
            if futures:
                client.cancel(futures)
            raise
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
            if self._config is not None:
                self._config.__exit__(None, None, None)
                self._config = None
            sys.stderr.flush()
