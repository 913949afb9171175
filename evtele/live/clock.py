"""A wall clock for a node's steps, and the deadline accounting of each step.

A node's step ``k`` has phases at fixed offsets within the step (the
simulator's ``PHASES``: the robot senses at ``k Ts`` and acts at
``k Ts + 2 Ts/3``, the operator runs at ``k Ts + Ts/3``). Each phase is
scheduled on :func:`time.monotonic` from one start time, ``t0 + (k + phase) Ts``,
never re-anchored on a late tick; its deadline is the next phase's scheduled
time. A late node catches up (it runs the phases it missed at once) and the
accounting says so.

Per step the log keeps the compute time (all its phases), the lateness of its
first phase (start minus scheduled start, >= 0) and whether any phase ended
after its deadline (a missed deadline). The jitter is the standard deviation
of the lateness.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "StepClock",
    "DeadlineLog",
    "start_time_monotonic",
    "realtime_priority",
    "normal_priority",
]


def realtime_priority(priority: int, who: str) -> int:
    """Run the calling thread (and the threads it starts later) under SCHED_FIFO at
    ``|priority|`` (1..99; 0: leave it alone); returns the priority it runs at (0: normal).

    Needs CAP_SYS_NICE. Without it, a positive ``priority`` (asked for) says so on stderr;
    a negative one (the default) falls back quietly."""
    if not priority:
        return 0
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(abs(int(priority))))
    except (OSError, AttributeError) as err:
        if priority > 0:
            print(
                f"evtele: {who}: no real-time priority ({err}); running at the normal one",
                file=sys.stderr,
            )
        return 0
    return abs(int(priority))


def normal_priority() -> None:
    """Put the calling thread back under the normal scheduler (SCHED_OTHER)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def start_time_monotonic(start_at_unix_s: float) -> float:
    """The :func:`time.monotonic` reading at the Unix time ``start_at_unix_s``."""
    return time.monotonic() + (float(start_at_unix_s) - time.time())


def sleep_until(t_mono: float) -> None:
    """Sleep until ``time.monotonic() >= t_mono`` (coarse sleep, then a short spin)."""
    while True:
        left = t_mono - time.monotonic()
        if left <= 0:
            return
        if left > 0.002:
            time.sleep(left - 0.001)
        elif left > 0.0002:
            time.sleep(0)


@dataclass
class DeadlineLog:
    """Per-step timing of one node: ``[K]`` arrays, filled as the steps run."""

    n_steps: int
    compute_s: np.ndarray = field(init=False)
    lateness_s: np.ndarray = field(init=False)
    missed: np.ndarray = field(init=False)
    start_s: np.ndarray = field(init=False)  # first phase's start, s after t0

    def __post_init__(self) -> None:
        K = self.n_steps
        self.compute_s = np.zeros(K)
        self.lateness_s = np.zeros(K)
        self.missed = np.zeros(K, dtype=np.int8)
        self.start_s = np.full(K, np.nan)

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {
            f"{prefix}_step_compute_s": self.compute_s,
            f"{prefix}_step_lateness_s": self.lateness_s,
            f"{prefix}_missed_deadline": self.missed,
            f"{prefix}_step_start_s": self.start_s,
        }

    def stats(self, side: str, steps_run: int | None = None) -> dict[str, float | int]:
        n = self.n_steps if steps_run is None else int(steps_run)
        c, lat = self.compute_s[:n], self.lateness_s[:n]
        return {
            f"missed_deadlines_{side}": int(self.missed[:n].sum()),
            f"step_compute_p99_s_{side}": float(np.percentile(c, 99)) if n else 0.0,
            f"step_compute_max_s_{side}": float(c.max()) if n else 0.0,
            f"step_compute_mean_s_{side}": float(c.mean()) if n else 0.0,
            f"step_lateness_p99_s_{side}": float(np.percentile(lat, 99)) if n else 0.0,
            f"step_lateness_max_s_{side}": float(lat.max()) if n else 0.0,
            f"step_jitter_s_{side}": float(lat.std()) if n else 0.0,
            f"steps_run_{side}": n,
        }


class StepClock:
    """Phases of steps on the wall clock from ``t0`` (a :func:`time.monotonic` reading).

    ``phases`` are the offsets (in steps) this node runs at, e.g. ``(0, 2/3)``.
    Call :meth:`phase` before each phase's work and :meth:`done` after it.
    """

    def __init__(self, t0_mono: float, ts_s: float, phases: tuple[float, ...], log: DeadlineLog):
        self.t0 = float(t0_mono)
        self.ts = float(ts_s)
        self.phases = tuple(float(p) for p in phases)
        self.log = log
        self._k = -1
        self._i = 0
        self._began = 0.0

    def scheduled(self, k: int, i: int) -> float:
        return self.t0 + (k + self.phases[i]) * self.ts

    def deadline(self, k: int, i: int) -> float:
        if i + 1 < len(self.phases):
            return self.scheduled(k, i + 1)
        return self.scheduled(k + 1, 0)

    def phase(self, k: int, i: int) -> None:
        """Wait for phase ``i`` of step ``k``, then start timing it."""
        sleep_until(self.scheduled(k, i))
        now = time.monotonic()
        self._k, self._i, self._began = k, i, now
        if i == 0:
            self.log.lateness_s[k] = max(0.0, now - self.scheduled(k, 0))
            self.log.start_s[k] = now - self.t0

    def done(self) -> None:
        """The work of the current phase ended now."""
        now = time.monotonic()
        k, i = self._k, self._i
        self.log.compute_s[k] += now - self._began
        if now > self.deadline(k, i):
            self.log.missed[k] = 1

    def now_s(self) -> float:
        """Seconds since ``t0``."""
        return time.monotonic() - self.t0
