"""Warm-up of the local pool's fork server: import it, and it runs a one-step episode.

Only :func:`evtele.experiments.runner.run_episodes` names this module, as the
``forkserver`` preload: the fork server (a fresh process, started once per
sweep, that shares nothing with the sweep's own process) imports the episode
machinery and loads every compiled kernel from numba's cache once, and each
worker forked from it starts with all of that in place instead of paying about
1 CPU s for it. The fork server starts no threads (one-thread BLAS, numba
without ``parallel``), so forking it is safe. Nothing else imports this module:
it is the one evtele module with an effect at import.
"""

from __future__ import annotations


def warm() -> None:
    """Import the episode machinery and load its kernels by running one step."""
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import run_episode
    from evtele.sim.task import load_task

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    run_episode(task.with_overrides(duration_s=task.ts_s), 0)


try:
    warm()
except Exception:  # noqa: BLE001 - a worker then loads what it needs itself
    pass
