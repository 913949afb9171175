"""``evtele robot``: the robot node alone, against the wall clock.

The process holds the robot (a :class:`~evtele.live.driver.RobotDriver`; here
the simulated plant) and the robot node (estimator, predictor copies,
estimation trigger, policy execution, watchdog). Each step ``k`` runs the
simulator's two robot phases at their times: sense at ``t0 + k Ts`` (measure,
take what arrived, EKF update, trigger (12), send) and act at
``t0 + (k + 2/3) Ts`` (take policies and receipts, ``u_k`` by (19)/(20) or the
watchdog's safe action, apply it, propagate). It writes ``robot.npz`` and
``robot.json`` into its folder when the episode ends, when it is told to stop
(SIGTERM, SIGINT), and when the operator has gone silent: it then keeps
holding the robot with its watchdog to the end of the episode.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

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
from evtele.live.driver import SimulatedRobot
from evtele.sim.task import Task
from evtele.transport.link import PHASES
from evtele.wire import EstimateMsg

__all__ = ["run_robot", "ROBOT_PHASES"]

ROBOT_PHASES = (PHASES[0], PHASES[2])


def _warm_up(task: Task, seed: int, bus: BusOptions, link) -> None:
    """A few steps on a throwaway setup, so first-call costs (JIT caches) are paid now."""
    s = node_setup(task, seed, bus, link)
    for k in range(3):
        s.robot.sense(k, s.plant.measure(k))
        u = s.robot.applied_input(k)
        s.robot.propagate(u)
        s.plant.advance(k, u)


def run_robot(
    task: Task,
    seed: int,
    bus: BusOptions,
    out_dir: str | Path,
    *,
    start_at: float | None = None,
    wait_stdin: bool = False,
    watchdog_silence_s: float | None = None,
    latency_s: float | None = None,
    log_can: bool = True,
    rt_priority: int = 0,
) -> int:
    """Run the robot node for the task's duration; returns the exit code (0: log written)."""
    out = Path(out_dir)
    stop = StopFlag()
    rt = realtime_priority(rt_priority, "robot")
    link = live_link(task, latency_s)
    setup = node_setup(task, seed, bus, link, watchdog_silence_s=watchdog_silence_s)
    _warm_up(task, seed, bus, link)
    rn, K, ts = setup.robot, setup.n_steps, setup.ts_s
    driver = SimulatedRobot(setup.plant)
    tr = node_transport(task, bus, "robot", out / "can.log" if log_can else None)
    try:
        ep = tr.endpoint("robot")
        book = MessageBook(tr.wire_size)
        nx, nu = rn.p_hat.n, rn.nu
        A = {
            "t": np.arange(K) * ts,
            "x_true": np.full((K + 1, nx), np.nan),
            "x_hat": np.full((K, nx), np.nan),
            "P_hat": np.full((K, nx, nx), np.nan),
            "x_check_robot": np.full((K, nx), np.nan),
            "P_check_robot": np.full((K, nx, nx), np.nan),
            "k_check_robot": np.full(K, -1, dtype=np.int64),
            "u_pred_robot": np.full((K, nu), np.nan),
            "u": np.full((K, nu), np.nan),
            "gamma_est": np.zeros(K, dtype=np.int8),
            "d_est_trigger": np.full(K, np.nan),
            "retransmit_est": np.zeros(K, dtype=np.int8),
            "in_flight_est": np.zeros(K, dtype=np.int8),
            "bytes_est_msg": np.zeros(K, dtype=np.int64),
            "watchdog": np.zeros(K, dtype=np.int8),
        }
        x0 = driver.true_state()
        if x0 is not None:
            A["x_true"][0] = x0
        log = DeadlineLog(K)
        start_unix = wait_for_start(start_at, wait_stdin, stop)
        clock = StepClock(start_time_monotonic(start_unix), ts, ROBOT_PHASES, log)
        realized = 0.0
        y0 = None
        k_done = 0
        for k in range(K):
            if stop:
                break
            # sense: steps 1-2 of the order of events
            clock.phase(k, 0)
            y = driver.measure(k)
            if y0 is None:
                y0 = y
                A["y"] = np.full((K, y.shape[0]), np.nan)
            A["y"][k] = y
            flight_before = rn.estimate_in_flight
            inbox = book.took(ep.receive(), clock.now_s())
            sensed = rn.sense(k, y, inbox)
            book.send(ep, sensed.outbox, clock.now_s())
            clock.done()
            # act: step 5-6
            clock.phase(k, 1)
            inbox = book.took(ep.receive(), clock.now_s())
            book.send(ep, rn.receive(k, inbox), clock.now_s())
            u = rn.applied_input(k)
            driver.apply(k, u)
            A["watchdog"][k] = rn.watchdog_reason is not None
            A["u"][k] = u
            A["x_hat"][k] = rn.p_hat.mean
            A["P_hat"][k] = rn.p_hat.cov
            A["x_check_robot"][k] = rn.p_check.mean
            A["P_check_robot"][k] = rn.p_check.cov
            A["k_check_robot"][k] = rn.p_check.k
            A["u_pred_robot"][k] = rn.input_for_predictor(k)
            A["gamma_est"][k] = sensed.gamma
            A["retransmit_est"][k] = sensed.retransmission
            A["d_est_trigger"][k] = sensed.d_trigger
            A["bytes_est_msg"][k] = sum(
                tr.wire_size(m) for m in sensed.outbox if isinstance(m, EstimateMsg)
            )
            A["in_flight_est"][k] = flight_before or rn.estimate_in_flight
            x = driver.true_state()  # None for a robot that does not know it
            if x is not None:
                realized += float(setup.stage_cost(k, A["x_true"][k], u))
                A["x_true"][k + 1] = x
            rn.propagate(u)
            clock.done()
            k_done = k + 1
        wall = clock.now_s()
        if k_done == K and x0 is not None:
            realized += float(setup.terminal_cost(A["x_true"][K]))
        rn.close_events(k_done)
        time.sleep(0.05)  # let the last receipts leave before the bus closes
        tstats = tr.stats(episode_duration_s=k_done * ts)
    finally:
        close_node_transport(tr)
    A.update(log.arrays("robot"))
    meta = {
        "side": "robot",
        "seed": int(seed),
        "task": task.name,
        "task_source": task.source,
        "n_steps": K,
        "steps_run": k_done,
        "complete": k_done == K,
        "rt_priority": rt,
        "stopped_by_signal": stop.signal,
        "start_unix_s": start_unix,
        "loop_wall_s": wall,
        "realized_cost": realized if k_done == K and x0 is not None else None,
        "counters": counters_json(rn.counters),
        "desync_events": events_json(rn.desync_events),
        "messages": book.to_json(),
        "transport": tstats,
        "deadlines": log.stats("robot", k_done),
        "meta": setup.meta,
        "bus": {"url": bus.url, "channel": bus.channel, "fd": bus.fd},
        "link_latency_s": link.latency_s,
    }
    write_side_log(out, "robot", A, meta)
    return 0
