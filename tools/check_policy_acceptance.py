#!/usr/bin/env python3
"""Issue 12's acceptance on the paper scenario, measured.

1. On classic CAN at 500 kbit/s (python-can's virtual bus, the CAN transport's
   timed link), the default encoding, delta_est = 10, delta_ctrl = 1e-6, for
   ``--can-seeds``: the bus load measured on the bus, every policy's bus time
   against the decision period, the total bytes (estimates + policies) against
   the periodic full-encoding baseline (984,400 B), and, at every step, whether
   the policy the robot holds is, array for array, the one the operator
   evaluates J on (steps where a new policy is still in flight are counted
   apart). On the ideal in-memory link (``--ideal-seeds``) the same, and at
   every decision whether J_exec, the trigger's reference, is exactly J of
   the policy the robot holds.
2. On the ideal in-memory link, the final error and realised cost of the
   default encoding against ``full`` on seeds 0..N-1 of the point (10, 1e-6),
   read from the reproduction folders of tools/compare_reproduce_encodings.py
   (``--reproduce-dir``), whose runs are exactly these episodes.

Prints the numbers; the last line is one JSON object.

    python tools/check_policy_acceptance.py --reproduce-dir out/compare_encodings
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

BASELINE_BYTES = 984_400  # periodic estimates (144,000 B) + periodic full policies (840,400 B)


def paper_run(seed: int, bitrate: int, transport: str) -> dict:
    """One episode of the paper's point (10, 1e-6) with the default encoding, watched."""
    from evtele.experiments.reproduce import paper_task
    from evtele.sim.episode import build_setup, run_closed_loop

    task = paper_task().with_overrides(delta_est=10.0, delta_ctrl=1e-6)
    opts = {"bitrate": bitrate} if transport == "can" else {}
    setup = build_setup(task, seed, transport=transport, transport_options=opts)
    op, rn = setup.operator, setup.robot
    held = {"same": 0, "differ": 0, "none": 0}
    every = int(round(task.replan_period_s / task.ts_s))
    at_decision: dict[int, object] = {}

    def on_step(k, *_):
        if k % every == 0:
            at_decision[k] = rn.policy
        if rn.policy is None or op.policy is None:
            held["none"] += 1
            return
        same = np.array_equal(rn.policy.F, op.policy.F) and np.array_equal(rn.policy.r, op.policy.r)
        held["same" if same else "differ"] += 1

    try:
        res = run_closed_loop(setup, on_step=on_step)
    finally:
        close = getattr(setup.transport, "close", None)
        if close is not None:
            close()
    a, s = res.arrays, res.summary
    exec_ok = None
    if transport == "memory":
        # at every decision, J_exec (the trigger's reference) is J of what the robot holds
        checks = []
        for c, k in enumerate(np.asarray(a["ctrl_steps"]).tolist()):
            pol = at_decision.get(int(k))
            if pol is not None:
                J = op.controller.cost_of(pol, int(k), a["x_check"][int(k)])
                checks.append(bool(J == a["J_exec"][c]))
        exec_ok = {"decisions_checked": len(checks), "equal": int(sum(checks))}
    period = task.replan_period_s
    pol = s.get("policies_sent", [])
    total = int(s["bytes_est"]) + int(s["bytes_ctrl"])
    return {
        "seed": seed,
        "transport": s["transport"],
        "link": s["link"],
        "bitrate": int(s["bitrate"]),
        "bus_time_source": s.get("bus_time_source"),
        "bus_load": float(s["bus_load"]),
        "policies": len(pol),
        "max_policy_bus_time_s": max((p["bus_time_s"] for p in pol), default=0.0),
        "decision_period_s": period,
        "bytes_est": int(s["bytes_est"]),
        "bytes_ctrl": int(s["bytes_ctrl"]),
        "bytes_total": total,
        "bytes_over_baseline": total / BASELINE_BYTES,
        "encodings": sorted({p["encoding"] for p in pol}),
        "fact2_ok": bool(s["fact2_ok"]),
        "max_d_ctrl": float(s["max_d_ctrl"]),
        "fact1_ok": bool(s["fact1_ok"]),
        "held_steps": held,
        "J_exec_is_J_of_held_policy": exec_ok,
        "final_error": float(s["final_error"]),
        "realized_cost": float(s["realized_cost"]),
        "rejected": int(s.get("rejected", 0)),
    }


def memory_comparison(rep_dir: Path, runs: int) -> dict:
    from evtele.experiments.reproduce import paper_task
    from evtele.experiments.store import EpisodeKey, EpisodeStore, summary_of, task_fingerprint

    out: dict = {}
    per: dict = {}
    for enc in ("full", "auto"):
        store = EpisodeStore(rep_dir / enc, task_fingerprint(paper_task().with_overrides(
            policy_encoding=enc)))  # fmt: skip
        rows = []
        for seed in range(runs):
            key = EpisodeKey(10.0, 1e-6, seed)
            if not store.is_done(key):
                break
            rows.append(summary_of(store.load(key)))
        per[enc] = rows
    n = min(len(per["full"]), len(per["auto"]))
    out["seeds"] = n
    if n == 0:
        return out
    for m in ("final_error", "realized_cost", "bus_load", "bytes_ctrl", "bytes_est"):
        f = np.asarray([r[m] for r in per["full"][:n]], dtype=float)
        c = np.asarray([r[m] for r in per["auto"][:n]], dtype=float)
        out[m] = {
            "full_mean": float(f.mean()),
            "auto_mean": float(c.mean()),
            "ratio_of_means": float(c.mean() / f.mean()),
            "per_seed_ratio_max": float(np.max(c / f)),
            "per_seed_ratio_median": float(np.median(c / f)),
        }
    tot = np.asarray([r["bytes_est"] + r["bytes_ctrl"] for r in per["auto"][:n]], dtype=float)
    out["auto_total_bytes_max"] = float(tot.max())
    out["auto_total_bytes_mean"] = float(tot.mean())
    out["auto_bus_load_max"] = max(float(r["bus_load"]) for r in per["auto"][:n])
    out["auto_bus_load_mean"] = float(np.mean([r["bus_load"] for r in per["auto"][:n]]))
    out["auto_fact2_all"] = all(bool(r["fact2_ok"]) for r in per["auto"][:n])
    out["auto_max_policy_bus_time_s"] = max(
        (p["bus_time_s"] for r in per["auto"][:n] for p in r.get("policies_sent", [])), default=0.0
    )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--can-seeds", default="0,1")
    ap.add_argument("--ideal-seeds", default="0", help="watched on the ideal in-memory link")
    ap.add_argument("--bitrate", type=int, default=500_000)
    ap.add_argument("--reproduce-dir", default="out/compare_encodings")
    ap.add_argument("--runs", type=int, default=20)
    args = ap.parse_args(argv)
    result: dict = {"can": [], "ideal": []}
    runs = [("memory", int(x)) for x in args.ideal_seeds.split(",") if x]
    runs += [("can", int(x)) for x in args.can_seeds.split(",") if x]
    for transport, seed in runs:
        r = paper_run(seed, args.bitrate, transport)
        result["can" if transport == "can" else "ideal"].append(r)
        print(
            f"{transport} {r['bitrate'] // 1000} kbit/s seed {seed}: "
            f"load {100 * r['bus_load']:.2f} % "
            f"({r['bus_time_source']}), {r['policies']} policies, largest "
            f"{1e3 * r['max_policy_bus_time_s']:.1f} ms of {r['decision_period_s']:g} s, total "
            f"{r['bytes_total']} B = {100 * r['bytes_over_baseline']:.2f} % of {BASELINE_BYTES}, "
            f"Fact 2 {r['fact2_ok']}, held {r['held_steps']}, J_exec "
            f"{r['J_exec_is_J_of_held_policy']}, {r['encodings']}",
            flush=True,
        )
    mem = memory_comparison(Path(args.reproduce_dir), args.runs)
    result["memory"] = mem
    if mem.get("seeds"):
        for m in ("final_error", "realized_cost"):
            v = mem[m]
            print(
                f"ideal link, {mem['seeds']} seeds, {m}: auto {v['auto_mean']:.5g} vs full "
                f"{v['full_mean']:.5g} (ratio of means {v['ratio_of_means']:.3f}, per-seed "
                f"median {v['per_seed_ratio_median']:.3f}, max {v['per_seed_ratio_max']:.3f})"
            )
    if mem.get("seeds"):
        print(
            f"ideal link, {mem['seeds']} seeds, auto: bus load (modelled) mean "
            f"{100 * mem['auto_bus_load_mean']:.2f} %, max {100 * mem['auto_bus_load_max']:.2f} %;"
            f" total bytes mean {mem['auto_total_bytes_mean']:.0f}, max "
            f"{mem['auto_total_bytes_max']:.0f}; largest policy bus time "
            f"{1e3 * mem['auto_max_policy_bus_time_s']:.1f} ms; Fact 2 in all: "
            f"{mem['auto_fact2_all']}"
        )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
