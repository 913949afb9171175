"""``evtele operator``: the operator node alone, against the wall clock.

The process holds the operator node (predictor, controller C, control
trigger). Its step ``k`` runs at ``t0 + (k + 1/3) Ts``, the simulator's
operator phase: take what arrived (estimates (11), receipts), and send what
the node returns.

Replanning runs in a worker thread with its own controller (and its warm
start), so the 100 Hz loop never waits for iLQG: at a decision step ``k`` the
loop hands ``x_check_k`` to the worker and goes on. At the first step after
the worker is done, ``k'``, the node decides (16)-(17) with that policy as
``pi_k`` -- re-based to start at ``k'``, so it takes effect at ``k'`` plus the
link's lead, like any policy -- and J is evaluated at ``k'`` on
``x_check_k'``, exactly as the simulator's node does. A policy that is not
ready ``replan_budget_s`` after its decision step is late: counted, and still
used. A decision step that finds the worker still busy is skipped (counted).
The first policy is designed before the clock starts, from the prior both
nodes know.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from evtele.live.clock import DeadlineLog, StepClock, start_time_monotonic
from evtele.live.common import (
    BusOptions,
    MessageBook,
    StopFlag,
    counters_json,
    events_json,
    live_link,
    node_setup,
    wait_for_start,
    write_side_log,
)
from evtele.sim.task import Task
from evtele.transport.link import PHASES

__all__ = ["run_operator", "ReplanWorker", "PlannedController"]

OPERATOR_PHASES = (PHASES[1],)


class ReplanWorker:
    """``controller.design(k, x)`` in a thread; one job at a time."""

    def __init__(self, controller) -> None:
        self.controller = controller
        self._jobs: queue.Queue = queue.Queue()
        self._results: queue.Queue = queue.Queue()
        self.busy = False
        self._thread = threading.Thread(target=self._run, name="evtele-replan", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            k, x = job
            t = time.perf_counter()
            try:
                self.controller.design(k, x)
                res, err = self.controller.last_result, None
            except Exception as exc:  # reported by the loop; the robot keeps its policy
                res, err = None, exc
            self._results.put((k, res, time.perf_counter() - t, err))

    def submit(self, k: int, x: np.ndarray) -> None:
        self.busy = True
        self._jobs.put((int(k), np.array(x, dtype=float)))

    def poll(self):
        """``(k, result, compute_s, error)`` of the finished job, or ``None``."""
        try:
            out = self._results.get_nowait()
        except queue.Empty:
            return None
        self.busy = False
        return out

    def wait(self, timeout_s: float):
        out = self._results.get(timeout=timeout_s)
        self.busy = False
        return out

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=10.0)


class PlannedController:
    """What the operator node calls as its controller: :meth:`design` hands out the policy
    the worker designed (re-based to the step it is used at); costs are evaluated on the
    loop's own controller instance (the worker's is busy designing)."""

    def __init__(self, controller) -> None:
        self._own = controller
        self.k_end = controller.k_end
        self.last_result = None
        self._ready = None

    def give(self, result) -> None:
        self._ready = result

    def design(self, k: int, x: np.ndarray):
        res = self._ready
        self._ready = None
        assert res is not None, "the live loop decides only when a policy is ready"
        shift = k - int(res.k0)
        if shift > 0:
            pol = res.policy
            from evtele.control.policies import AffinePolicy

            F, r = np.asarray(pol.F), np.asarray(pol.r)
            i = min(shift, F.shape[0] - 1)
            policy = AffinePolicy(k, F[i:], r[i:], pol.u_min, pol.u_max)
            res = replace(res, policy=policy, xs=res.xs[i:], us=res.us[i:], k0=k)
        self.last_result = res
        return res.policy

    def cost_of(self, policy, k: int, x: np.ndarray) -> float:
        return float(self._own.cost_of(policy, k, x))


def run_operator(
    task: Task,
    seed: int,
    bus: BusOptions,
    out_dir: str | Path,
    *,
    start_at: float | None = None,
    wait_stdin: bool = False,
    latency_s: float | None = None,
    replan_budget_s: float | None = None,
) -> int:
    """Run the operator node for the task's duration; returns the exit code (0: log written)."""
    out = Path(out_dir)
    stop = StopFlag()
    # the replanning thread holds the GIL in long stretches: hand it over every ms
    sys.setswitchinterval(0.001)
    link = live_link(task, latency_s)
    setup = node_setup(task, seed, bus, link)
    worker_setup = node_setup(task, seed, bus, link)  # the worker's own controller
    op, K, ts = setup.operator, setup.n_steps, setup.ts_s
    budget_s = replan_budget_s if replan_budget_s is not None else min(0.25, task.replan_period_s)
    budget_steps = max(1, int(round(budget_s / ts)))
    planned = PlannedController(op.controller)
    op.controller = planned
    worker = ReplanWorker(worker_setup.operator.controller)
    tr = bus.transport("operator", task.float_format)
    try:
        ep = tr.endpoint("operator")
        book = MessageBook(tr.wire_size)
        nx, nu = op.p_check.n, op.nu
        # the first policy, from the prior, before the clock starts (pays the JIT caches too)
        worker.submit(0, op.p_check.mean)
        first = worker.wait(600.0)
        planned._own.cost_of(first[1].policy, 0, op.p_check.mean)
        A = {
            "x_check": np.full((K, nx), np.nan),
            "P_check": np.full((K, nx, nx), np.nan),
            "k_check": np.full(K, -1, dtype=np.int64),
            "u_pred": np.full((K, nu), np.nan),
            "in_flight_ctrl": np.zeros(K, dtype=np.int8),
        }
        D: dict[str, list] = {
            k: []
            for k in (
                "ctrl_steps",
                "plan_steps",
                "gamma_ctrl",
                "d_ctrl_trigger",
                "d_ctrl",
                "J_exec",
                "J_new",
                "ilqg_iterations",
                "replan_failed",
                "bytes_ctrl_msg",
                "policy_encoding",
                "k_valid_ctrl",
                "replan_compute_s",
                "replan_late",
            )
        }
        log = DeadlineLog(K)
        start_unix = wait_for_start(start_at, wait_stdin, stop)
        clock = StepClock(start_time_monotonic(start_unix), ts, OPERATOR_PHASES, log)
        ready = first
        late = skipped = errors = 0
        k_done = 0
        for k in range(K):
            if stop:
                break
            clock.phase(k, 0)
            if ready is None:
                ready = worker.poll()
            decide = False
            if ready is not None:
                k_plan, res, compute_s, err = ready
                ready = None
                if err is not None or res is None:
                    errors += 1
                    print(f"evtele: operator: replan at step {k_plan} failed: {err}", file=sys.stderr)
                else:
                    planned.give(res)
                    decide = True
            inbox = book.took(ep.receive(), clock.now_s())
            ost = op.step(k, inbox, decide=decide)
            book.send(ep, ost.outbox, clock.now_s())
            if ost.decision is not None:
                d = ost.decision
                is_late = k - k_plan > budget_steps
                late += is_late
                for name, v in (
                    ("ctrl_steps", k),
                    ("plan_steps", k_plan),
                    ("gamma_ctrl", d.gamma),
                    ("d_ctrl_trigger", d.d_trigger),
                    ("d_ctrl", d.d_after),
                    ("J_exec", d.J_exec),
                    ("J_new", d.J_new),
                    ("ilqg_iterations", d.iterations),
                    ("replan_failed", d.replan_failed),
                    ("bytes_ctrl_msg", d.bytes_sent),
                    ("policy_encoding", d.encoding),
                    ("k_valid_ctrl", d.k_valid),
                    ("replan_compute_s", compute_s),
                    ("replan_late", is_late),
                ):
                    D[name].append(v)
            if k > 0 and k % setup.replan_every == 0:
                if worker.busy:
                    skipped += 1
                else:
                    worker.submit(k, ost.p_check.mean)
            A["x_check"][k] = ost.p_check.mean
            A["P_check"][k] = ost.p_check.cov
            A["k_check"][k] = ost.p_check.k
            A["u_pred"][k] = ost.u_pred
            A["in_flight_ctrl"][k] = op.policy_in_flight(k)
            clock.done()
            k_done = k + 1
        wall = clock.now_s()
        op_events = list(op.desync_events)
        time.sleep(0.05)  # let the last receipts leave before the bus closes
        tstats = tr.stats(episode_duration_s=k_done * ts)
    finally:
        worker.close()
        tr.close()
    dtypes = {
        "ctrl_steps": np.int64,
        "plan_steps": np.int64,
        "gamma_ctrl": np.int8,
        "ilqg_iterations": np.int64,
        "replan_failed": np.int8,
        "bytes_ctrl_msg": np.int64,
        "policy_encoding": "<U24",
        "k_valid_ctrl": np.int64,
        "replan_late": np.int8,
    }
    for name, vals in D.items():
        A[name] = np.asarray(vals, dtype=dtypes.get(name, float))
    A.update(log.arrays("operator"))
    meta = {
        "side": "operator",
        "seed": int(seed),
        "task": task.name,
        "n_steps": K,
        "steps_run": k_done,
        "complete": k_done == K,
        "stopped_by_signal": stop.signal,
        "start_unix_s": start_unix,
        "loop_wall_s": wall,
        "counters": counters_json(op.counters),
        "desync_events": events_json(op_events),
        "messages": book.to_json(),
        "transport": tstats,
        "deadlines": log.stats("operator", k_done),
        "late_policies_operator": late,
        "replans_skipped": skipped,
        "replan_errors": errors,
        "replan_budget_s": budget_steps * ts,
        "first_replan_compute_s": first[2],
    }
    write_side_log(out, "operator", A, meta)
    return 0
