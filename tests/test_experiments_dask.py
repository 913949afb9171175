"""Sweeps on Dask distributed (``--scheduler local:N``): the records, the results and
aggregated.csv are the local pool's, a worker killed mid-sweep costs only its own
episodes, and workers running other code are refused.

Episodes are real but 1 s long (100 steps), a few per test.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

from evtele.experiments.cluster import (
    DaskRunner,
    WorkerMismatch,
    batch_size,
    check_identity,
    parse_scheduler,
    worker_identity,
)
from evtele.experiments.reproduce import short_horizon
from evtele.experiments.runner import RunStats, _Job
from evtele.experiments.store import EpisodeKey, task_fingerprint
from evtele.experiments.sweep import run_sweep
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.task import load_task

pytest.importorskip("distributed")

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


@pytest.fixture(scope="module")
def task():
    return short_horizon(load_task(PAPER), 1.0)


@dataclass(frozen=True)
class KillingEpisode:
    """The real episode, except that the first time seed 1 comes up its worker dies.

    ``marker`` (created then) makes it happen once; the object is what the
    workers get, since they are forked from a server started before the test.
    """

    marker: str

    def __call__(self, task, seed, out_dir=None):
        from evtele.sim.episode import run_episode

        marker = Path(self.marker)
        if seed == 1 and not marker.exists():
            marker.write_text(str(os.getpid()))
            os._exit(17)  # the worker dies without a word, as if its machine went away
        return run_episode(task, seed, out_dir=out_dir)


def _without_wall_time(path: Path) -> bytes:
    """A record's bytes with its one measured field (wall_time_s) blanked."""
    return re.sub(rb'"wall_time_s":[^,}]+', b'"wall_time_s":0', path.read_bytes())


def _results_without_wall_time(path: Path) -> list[list[str]]:
    rows = [line.split(",") for line in path.read_text().splitlines()]
    i = rows[0].index("wall_time_s")
    return [r[:i] + r[i + 1 :] for r in rows]


def _same_output(a: Path, b: Path) -> None:
    ra = sorted(p.name for p in (a / "episodes").glob("*.json"))
    rb = sorted(p.name for p in (b / "episodes").glob("*.json"))
    assert ra == rb and ra
    for name in ra:
        assert _without_wall_time(a / "episodes" / name) == _without_wall_time(
            b / "episodes" / name
        ), name
    assert (a / "aggregated.csv").read_bytes() == (b / "aggregated.csv").read_bytes()
    assert _results_without_wall_time(a / "results.csv") == _results_without_wall_time(
        b / "results.csv"
    )


def test_scheduler_text_is_checked():
    assert parse_scheduler("local:3") == ("local", 3)
    assert parse_scheduler("10.0.0.5:8786") == ("address", "tcp://10.0.0.5:8786")
    for bad in ("local", "local:0", "local:x", "", "a b"):
        with pytest.raises(Exception, match="--scheduler"):
            parse_scheduler(bad)
    assert batch_size(1000, 2) == 8 and batch_size(4, 2) == 1 and batch_size(40, 2) == 5


def test_local_cluster_sweep_equals_the_local_pool(tmp_path, task):
    axes = [("delta_est", [2.0, 10.0]), ("noise.measurement_std", [0.01, 0.02])]
    kw = dict(axes=axes, runs=2, progress=False)
    pool = run_sweep(task, out_dir=tmp_path / "pool", jobs=2, **kw)
    dask = run_sweep(task, out_dir=tmp_path / "dask", scheduler="local:2", **kw)
    assert (dask.stats.ran, dask.stats.failed, dask.stats.jobs) == (8, [], 2)
    assert pool.stats.ran == 8
    _same_output(tmp_path / "pool", tmp_path / "dask")
    # resume: a Dask rerun finds everything stored and runs nothing
    again = run_sweep(task, out_dir=tmp_path / "dask", scheduler="local:2", **kw)
    assert (again.stats.skipped, again.stats.ran) == (8, 0)


def test_local_cluster_binds_localhost_only():
    runner = DaskRunner("local:1")
    cluster, client = runner._open()
    try:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        workers = client.scheduler_info()["workers"]
        assert workers and all(a.startswith("tcp://127.0.0.1:") for a in workers)
        assert cluster.dashboard_link in ("", None) or "127.0.0.1" in cluster.dashboard_link
    finally:
        client.close()
        cluster.close()


def test_a_worker_killed_mid_sweep_costs_only_its_episodes(tmp_path, task):
    marker = tmp_path / "killed"
    kill = KillingEpisode(str(marker))
    kw = dict(param="delta_est", values=[2.0, 10.0], runs=3, progress=False)
    res = run_sweep(task, out_dir=tmp_path / "dask", scheduler="local:2", episode_fn=kill, **kw)
    assert marker.exists(), "no worker was killed"
    assert (res.stats.ran, res.stats.failed) == (6, [])
    assert all(a["n_runs"] == 3 and a["n_failed"] == 0 for a in res.aggregated.values())
    run_sweep(task, out_dir=tmp_path / "pool", jobs=1, **kw)
    _same_output(tmp_path / "pool", tmp_path / "dask")


def test_workers_with_other_code_are_refused(tmp_path, task):
    me = dict(worker_identity())
    check_identity(me)  # the same code passes
    other = {**me, "commit": "0000000"}
    with pytest.raises(WorkerMismatch, match="commit"):
        check_identity(other)
    job = _Job(task, EpisodeKey(2.0, 1e-6, 0), str(tmp_path), task_fingerprint(task), False)
    stats = RunStats(total=1, skipped=0)
    with pytest.raises(WorkerMismatch, match="another evtele"):
        DaskRunner("local:1", expected=other).run([job], stats, None, lambda *a: None)
    assert not (tmp_path / "episodes").exists()


def test_a_full_log_computed_away_is_stored_as_the_local_pool_stores_it(tmp_path, task):
    """reproduce's Fig. 5 run: a Dask worker sends episode.npz back; the client writes it."""
    from test_experiments import fake_episode

    from evtele.experiments.runner import _run_job, compute_job, store_computed

    key, fp = EpisodeKey(10.0, 1e-6, 0), task_fingerprint(task)
    here = _Job(task, key, str(tmp_path / "pool"), fp, True, fake_episode)
    away = _Job(task, key, str(tmp_path / "dask"), fp, True, fake_episode)
    assert _run_job(here)[1] is None
    c = compute_job(away, keep_files=True)
    assert c.error is None and set(c.files) == {"episode.npz", "summary.json"}
    assert not (tmp_path / "dask").exists()  # nothing written where the worker runs
    store_computed(c, away.out_dir, fp)
    for rel in ("episodes/de10.0_dc1e-06_s00000.json",
                "episodes/de10.0_dc1e-06_s00000.full/episode.npz",
                "episodes/de10.0_dc1e-06_s00000.full/summary.json"):  # fmt: skip
        assert (tmp_path / "pool" / rel).read_bytes() == (tmp_path / "dask" / rel).read_bytes()
