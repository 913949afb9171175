#!/usr/bin/env python3
"""Who calls Pinocchio how often in one episode, and how many calls repeat their inputs.

Wraps ``pinocchio.aba`` and ``pinocchio.computeABADerivatives`` for one episode
of a task (default: the paper's arm, seed 0) and attributes every call to the
part of the closed loop that made it: the iLQG replans, the operator's
control trigger (J of the executed timeline), the ``auto`` encoder's candidate
J evaluations, the estimator and predictor time updates, the plant. For each
it counts the calls whose ``(q, v, tau)`` repeat an earlier call of the same
part bit for bit (what an exact memo could skip at most), and the rollouts
(and knots) per part, and how many ``cost_of`` calls the J memo answered.

The wrappers cost time: this counts, it does not time (tools/bench_episode.py
times). Last line: one JSON object.

    python tools/count_episode_calls.py [--encoding auto] [--seed 0]
        [--task two_link_arm/reach.toml]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from typing import Any

import numpy as np
import pinocchio as pin

#: (file name, function name, part): the innermost three matches name a call's part.
PARTS = (
    ("ilqg.py", "solve", "ilqg.solve"),
    ("operator_node.py", "J_of", "op.J_of"),
    ("operator_node.py", "run_with", "op.run_with"),
    ("operator_node.py", "decide", "op.decide"),
    ("policy_codec.py", "select", "codec.select"),
    ("ekf.py", "predict", "ekf.predict"),
    ("plant.py", "advance", "plant"),
    ("operator_node.py", "propagate", "op.propagate"),
    ("robot_node.py", "propagate", "robot.propagate"),
)


def _part(depth: int = 2) -> str:
    f: Any = sys._getframe(depth)
    chain = []
    while f is not None:
        name, fn = f.f_code.co_name, f.f_code.co_filename
        chain += [p for file, func, p in PARTS if fn.endswith(file) and name == func]
        f = f.f_back
    return "<".join(chain[:3]) or "other"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="two_link_arm/reach.toml")
    ap.add_argument("--encoding", default="auto")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import evtele.control.controller as ctl
    import evtele.control.dynamics as dyn
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import run_episode
    from evtele.sim.task import load_task

    task = load_task(SHIPPED_ROBOTS_DIR / args.task).with_overrides(policy_encoding=args.encoding)
    run_episode(task.with_overrides(duration_s=0.05), seed=999)  # compile/load the kernels

    calls: collections.Counter[str] = collections.Counter()
    repeats: collections.Counter[str] = collections.Counter()
    seen: dict[str, set[bytes]] = collections.defaultdict(set)

    def wrap(orig: Any, kind: str) -> Any:
        def counted(m: Any, d: Any, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> Any:
            part = f"{_part()}:{kind}"
            calls[part] += 1
            key = q.tobytes() + v.tobytes() + np.asarray(tau).tobytes()
            if key in seen[part]:
                repeats[part] += 1
            seen[part].add(key)
            return orig(m, d, q, v, tau)

        return counted

    rollouts: collections.Counter[str] = collections.Counter()
    knots: collections.Counter[str] = collections.Counter()
    orig_rollout, orig_linearize = dyn.TrajectoryDynamics.rollout, dyn.TrajectoryDynamics.linearize

    def rollout(self: Any, x0: Any, F: Any, r: Any, xs: Any, us: Any, *a: Any, **kw: Any) -> bool:
        fused = (a[0] if a else kw.get("Fx")) is not None
        part = f"{_part()}:{'fused' if fused else 'plain'}"
        rollouts[part] += 1
        knots[part] += us.shape[0]
        return orig_rollout(self, x0, F, r, xs, us, *a, **kw)

    def linearize(self: Any, xs: Any, us: Any, Fx: Any, Fu: Any) -> None:
        part = f"{_part()}:linearize"
        rollouts[part] += 1
        knots[part] += us.shape[0]
        orig_linearize(self, xs, us, Fx, Fu)

    cost_calls: collections.Counter[str] = collections.Counter()
    memo_hits: collections.Counter[str] = collections.Counter()
    orig_cost_of = ctl.Controller.cost_of

    def cost_of(self: Any, policy: Any, k: int, x: Any) -> float:
        part = _part()
        cost_calls[part] += 1
        before = sum(rollouts.values())
        J = orig_cost_of(self, policy, k, x)
        memo_hits[part] += sum(rollouts.values()) == before
        return J

    saved = (pin.aba, pin.computeABADerivatives)
    pin.aba, pin.computeABADerivatives = wrap(pin.aba, "aba"), wrap(saved[1], "cad")
    # the EKF's C++ time update calls Pinocchio from C++: count through its Python path
    # (the same numbers)
    from evtele.estimation.ekf import ExtendedKalmanFilter

    orig_native = ExtendedKalmanFilter._native_predict
    ExtendedKalmanFilter._native_predict = lambda self: False  # type: ignore[method-assign]
    dyn.TrajectoryDynamics.rollout = rollout  # type: ignore[method-assign]
    dyn.TrajectoryDynamics.linearize = linearize  # type: ignore[method-assign]
    ctl.Controller.cost_of = cost_of  # type: ignore[method-assign]
    try:
        res = run_episode(task, seed=args.seed)
    finally:
        pin.aba, pin.computeABADerivatives = saved
        ExtendedKalmanFilter._native_predict = orig_native  # type: ignore[method-assign]
        dyn.TrajectoryDynamics.rollout = orig_rollout  # type: ignore[method-assign]
        dyn.TrajectoryDynamics.linearize = orig_linearize  # type: ignore[method-assign]
        ctl.Controller.cost_of = orig_cost_of  # type: ignore[method-assign]

    A = res.arrays
    print(
        f"{task.name}, {args.encoding}, seed {args.seed}: {task.n_steps} steps, "
        f"{len(A['ctrl_steps'])} decisions, {int(A['gamma_ctrl'].sum())} sent, "
        f"{int(A['ilqg_iterations'].sum())} iLQG iterations"
    )
    print(f"Pinocchio calls: {sum(calls.values())}")
    for part, n in calls.most_common():
        print(f"  {n:8d}  repeated inputs {repeats[part]:6d}  {part}")
    print("rollouts (knots):")
    for part, n in rollouts.most_common():
        print(f"  {n:6d} ({knots[part]:7d})  {part}")
    print("cost_of calls (answered by the J memo):")
    for part, n in cost_calls.most_common():
        print(f"  {n:6d} ({memo_hits[part]:4d})  {part}")
    out = {
        "task": task.name,
        "encoding": args.encoding,
        "seed": args.seed,
        "pinocchio_calls": dict(calls),
        "repeated_inputs": dict(repeats),
        "rollouts": dict(rollouts),
        "rollout_knots": dict(knots),
        "cost_of_calls": dict(cost_calls),
        "cost_of_memo_hits": dict(memo_hits),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
