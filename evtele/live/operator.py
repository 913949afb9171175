"""``evtele operator``: the operator node alone, against the wall clock.

The process holds the operator node (predictor, controller C, control
trigger). Its step ``k`` runs at ``t0 + (k + 1/3) Ts``, the simulator's
operator phase: take what arrived (estimates (11), receipts) and send what
the node returns.

Replanning never runs in that loop. At a decision step ``k`` the loop hands
the predictor ``x_check_k`` and the policy timeline to a worker thread, which
runs the node's own decision (steps 4: iLQG from ``x_check_k``, the trigger
(16)-(17), the encoding) on a second operator node of the same setup, the
*planner*, with its own controller and warm start. The decision is the
simulator's decision at ``k``, except that a policy takes effect
``replan_budget_s`` later than the link alone would allow: the time the
worker may take. When the worker is done, the loop gives what the planner
sent to the node (its timeline and its record of segments awaiting a
receipt) and sends it. A policy not ready by its budget is late: counted,
and sent all the same (the robot adopts it late and says so in its receipt,
and the protocol corrects the record, PROTOCOL.md). A decision step that
finds the worker still busy is skipped (counted). The first decision, at
step 0, is made before the clock starts, from the prior both nodes know.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np

from evtele.live.clock import DeadlineLog, StepClock, realtime_priority, start_time_monotonic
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
from evtele.nodes.convert import policy_from_wire
from evtele.nodes.operator_node import OperatorNode
from evtele.sim.task import Task
from evtele.transport.link import PHASES
from evtele.wire import PolicyMsg

__all__ = ["run_operator", "ReplanWorker", "adopt_decision"]

OPERATOR_PHASES = (PHASES[1],)


class ReplanWorker:
    """The planner node's decision at step ``k`` in a thread; one job at a time."""

    def __init__(self, planner: OperatorNode) -> None:
        self.planner = planner
        self._jobs: queue.Queue = queue.Queue()
        self._results: queue.Queue = queue.Queue()
        self.busy = False
        self._thread = threading.Thread(target=self._run, name="evtele-replan", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from evtele.live.clock import normal_priority

        normal_priority()  # the loop may run at a real-time priority; replanning must not
        while True:
            job = self._jobs.get()
            if job is None:
                return
            k = job
            t = time.perf_counter()
            out: list = []
            try:
                dec, err = self.planner.decide(k, out), None
            except Exception as exc:  # reported by the loop; the robot keeps its policy
                dec, err = None, exc
            self._results.put((k, dec, tuple(out), time.perf_counter() - t, err))

    def submit(self, k: int, p_check, timeline) -> None:
        """Decide at ``k`` from the node's predictor ``p_check`` and a copy of its timeline."""
        self.busy = True
        self.planner.p_check = p_check
        self.planner.timeline = timeline.copy()
        self._jobs.put(int(k))

    def poll(self):
        """``(k, decision, outbox, compute_s, error)`` of the finished job, or ``None``."""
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


def adopt_decision(op: OperatorNode, planner: OperatorNode, outbox) -> None:
    """Give ``op`` what ``planner`` sent: each segment in its timeline and in its record of
    segments awaiting a receipt (the node's own bookkeeping when it sends, see
    :meth:`OperatorNode.decide`), and count the policy as sent."""
    sent = False
    for msg in outbox:
        if not isinstance(msg, PolicyMsg):
            continue
        key = (msg.origin_step, msg.k0)
        op.timeline.add(msg.origin_step, msg.k0, msg.k0, policy_from_wire(msg, op.u_min, op.u_max))
        op._pending[key] = planner._pending.pop(key)
        op._pending_min = None
        sent = True
    if sent:
        op.counters.sent += 1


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
    rt_priority: int = 0,
) -> int:
    """Run the operator node for the task's duration; returns the exit code (0: log written)."""
    out = Path(out_dir)
    stop = StopFlag()
    rt = realtime_priority(rt_priority, "operator")
    # the replanning thread holds the GIL in long stretches: make it hand it over often
    sys.setswitchinterval(0.002)
    link = live_link(task, latency_s)
    setup = node_setup(task, seed, bus, link)
    planner = node_setup(task, seed, bus, link).operator  # decides in the worker
    op, K, ts = setup.operator, setup.n_steps, setup.ts_s
    budget_s = (
        replan_budget_s if replan_budget_s is not None else min(0.5, task.replan_period_s / 2)
    )
    budget_steps = max(1, int(round(budget_s / ts)))
    link_lead = planner.lead_steps
    assert link_lead is not None

    def lead_steps(k: int, nbytes: int) -> int:
        # after step 0 (decided before the clock starts) the worker's time comes first
        return int(link_lead(k, nbytes)) + (budget_steps if k > 0 else 0)

    planner.lead_steps = lead_steps
    worker = ReplanWorker(planner)
    tr = bus.transport("operator", task.float_format)
    try:
        ep = tr.endpoint("operator")
        book = MessageBook(tr.wire_size)
        nx, nu = op.p_check.n, op.nu
        A = {
            "x_check": np.full((K, nx), np.nan),
            "P_check": np.full((K, nx, nx), np.nan),
            "k_check": np.full(K, -1, dtype=np.int64),
            "u_pred": np.full((K, nu), np.nan),
            "in_flight_ctrl": np.zeros(K, dtype=np.int8),
        }
        names = (
            "ctrl_steps",
            "sent_steps",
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
        D: dict[str, list] = {n: [] for n in names}
        late = skipped = errors = 0

        def record(k: int, res) -> tuple:
            """Log the worker's decision; give the node what it sent; return the outbox."""
            nonlocal late, errors
            k_plan, dec, outbox, compute_s, err = res
            if err is not None or dec is None:
                errors += 1
                print(f"evtele: operator: replan at step {k_plan} failed: {err}", file=sys.stderr)
                return ()
            adopt_decision(op, planner, outbox)
            is_late = k - k_plan > (budget_steps if k_plan > 0 else 0)
            late += is_late
            values = (
                k_plan,
                k,
                dec.gamma,
                dec.d_trigger,
                dec.d_after,
                dec.J_exec,
                dec.J_new,
                dec.iterations,
                dec.replan_failed,
                dec.bytes_sent,
                dec.encoding,
                dec.k_valid,
                compute_s,
                is_late,
            )
            for n, v in zip(names, values, strict=True):
                D[n].append(v)
            return outbox

        # step 0's decision, before the clock starts (it pays the first-call costs, too)
        worker.submit(0, op.p_check, op.timeline)
        first = worker.wait(600.0)
        first_out = record(0, first)
        log = DeadlineLog(K)
        start_unix = wait_for_start(start_at, wait_stdin, stop)
        clock = StepClock(start_time_monotonic(start_unix), ts, OPERATOR_PHASES, log)
        k_done = 0
        for k in range(K):
            if stop:
                break
            clock.phase(k, 0)
            inbox = book.took(ep.receive(), clock.now_s())
            ost = op.step(k, inbox, decide=False)
            book.send(ep, first_out if k == 0 else (), clock.now_s())
            book.send(ep, ost.outbox, clock.now_s())
            done = worker.poll() if worker.busy else None
            if done is not None:
                book.send(ep, record(k, done), clock.now_s())
            if k > 0 and k % setup.replan_every == 0:
                if worker.busy:
                    skipped += 1
                else:
                    worker.submit(k, ost.p_check, op.timeline)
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
        "sent_steps": np.int64,
        "gamma_ctrl": np.int8,
        "ilqg_iterations": np.int64,
        "replan_failed": np.int8,
        "bytes_ctrl_msg": np.int64,
        "policy_encoding": "<U24",
        "k_valid_ctrl": np.int64,
        "replan_late": np.int8,
    }
    for n, vals in D.items():
        A[n] = np.asarray(vals, dtype=dtypes.get(n, float))
    A.update(log.arrays("operator"))
    meta = {
        "side": "operator",
        "seed": int(seed),
        "task": task.name,
        "n_steps": K,
        "steps_run": k_done,
        "complete": k_done == K,
        "rt_priority": rt,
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
        "first_replan_compute_s": first[3],
    }
    write_side_log(out, "operator", A, meta)
    return 0
