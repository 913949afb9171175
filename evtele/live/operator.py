"""``evtele operator``: the operator node alone, against the wall clock.

The process holds the operator node (predictor, controller C, control
trigger). Its step ``k`` runs at ``t0 + (k + 1/3) Ts``, the simulator's
operator phase: take what arrived (estimates (11), receipts) and send what
the node returns.

Replanning never runs in that loop. At a decision step ``k`` the loop hands
the predictor ``x_check_k`` and the policy timeline to a worker process, which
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

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from evtele.errors import EvteleError
from evtele.live.clock import DeadlineLog, StepClock, realtime_priority, start_time_monotonic
from evtele.live.common import (
    BusOptions,
    MessageBook,
    StopFlag,
    close_node_transport,
    counters_json,
    events_json,
    live_link,
    node_setup,
    node_transport,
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


def _planner_main(conn, task: Task, seed: int, bus: BusOptions, link, budget_steps: int) -> None:
    """The worker process: a planner node of the same setup, deciding on request.

    It ends when the operator closes its end of the pipe, or dies (end of file).
    """
    from evtele.live.clock import normal_priority

    normal_priority()  # the loop may run at a real-time priority; replanning must not
    planner = node_setup(task, seed, bus, link).operator
    # None: a link whose lead is always 0 (make_nodes passes none then)
    link_lead = planner.lead_steps or (lambda k, nbytes: 0)

    def lead_steps(k: int, nbytes: int) -> int:
        # after step 0 (decided before the clock starts) the worker's time comes first
        return int(link_lead(k, nbytes)) + (budget_steps if k > 0 else 0)

    planner.lead_steps = lead_steps
    conn.send("ready")
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        k, p_check, timeline = job
        planner.p_check = p_check
        planner.timeline = timeline
        t = time.perf_counter()
        out: list = []
        try:
            dec, err = planner.decide(k, out), None
        except Exception as exc:  # reported by the loop; the robot keeps its policy
            dec, err = None, f"{type(exc).__name__}: {exc}"
        pending = {}
        for msg in out:
            if isinstance(msg, PolicyMsg):
                key = (msg.origin_step, msg.k0)
                pending[key] = planner._pending.pop(key)
        try:
            conn.send((k, dec, tuple(out), pending, time.perf_counter() - t, err))
        except (BrokenPipeError, OSError):
            return


class ReplanWorker:
    """The planner node's decision at step ``k`` in a worker process; one job at a time.

    A process, not a thread: a thread holding the GIL while the system preempts
    it would stall the loop however high the loop's priority.
    """

    def __init__(self, task: Task, seed: int, bus: BusOptions, link, budget_steps: int) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(
            target=_planner_main,
            args=(child, task, seed, bus, link, budget_steps),
            name="evtele-replan",
            daemon=True,
        )
        self.proc.start()
        child.close()
        self.busy = False
        if not self._conn.poll(600.0):
            raise EvteleError("the replanning process did not start")
        if self._conn.recv() != "ready":
            raise EvteleError("the replanning process did not start")

    def submit(self, k: int, p_check, timeline) -> None:
        """Decide at ``k`` from the node's predictor ``p_check`` and its timeline (copied)."""
        self.busy = True
        self._conn.send((int(k), p_check, timeline))

    def poll(self):
        """``(k, decision, outbox, pending, compute_s, error)`` of the finished job, or None."""
        if not self._conn.poll():
            return None
        self.busy = False
        return self._conn.recv()

    def wait(self, timeout_s: float):
        if not self._conn.poll(timeout_s):
            raise EvteleError(f"the replanning process gave no decision in {timeout_s} s")
        self.busy = False
        return self._conn.recv()

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._conn.close()
        self.proc.join(timeout=10.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5.0)


def adopt_decision(op: OperatorNode, outbox, pending: dict) -> None:
    """Give ``op`` what the planner sent: each segment in its timeline and, from
    ``pending``, in its record of segments awaiting a receipt (the node's own bookkeeping
    when it sends, see :meth:`OperatorNode.decide`), and count the policy as sent."""
    sent = False
    for msg in outbox:
        if not isinstance(msg, PolicyMsg):
            continue
        key = (msg.origin_step, msg.k0)
        op.timeline.add(msg.origin_step, msg.k0, msg.k0, policy_from_wire(msg, op.u_min, op.u_max))
        op._pending[key] = pending[key]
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
    link = live_link(task, latency_s)
    setup = node_setup(task, seed, bus, link)
    op, K, ts = setup.operator, setup.n_steps, setup.ts_s
    budget_s = (
        replan_budget_s if replan_budget_s is not None else min(0.5, task.replan_period_s / 2)
    )
    budget_steps = max(1, int(round(budget_s / ts)))
    # the worker first: it must not inherit the loop's real-time priority while it starts
    worker = ReplanWorker(task, seed, bus, link, budget_steps)
    try:
        rt = realtime_priority(rt_priority, "operator")
        tr = node_transport(task, bus, "operator")
    except BaseException:
        worker.close()
        raise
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
            k_plan, dec, outbox, pending, compute_s, err = res
            if err is not None or dec is None:
                errors += 1
                print(f"evtele: operator: replan at step {k_plan} failed: {err}", file=sys.stderr)
                return ()
            adopt_decision(op, outbox, pending)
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
        # pay the first-call costs (JIT caches) of the codec and the predictor before the clock
        for msg in first_out:
            tr.codec.roundtrip(msg, 0)
        op.predictor.predict(op.p_check, op.input_for_predictor(0))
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
        close_node_transport(tr)
    dtypes: dict[str, Any] = {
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
        "first_replan_compute_s": first[4],
    }
    write_side_log(out, "operator", A, meta)
    return 0
