#!/usr/bin/env python3
"""Bus time and load of the paper's scenario, event-based next to periodic, on three CAN buses.

The scenario (Sec. IV): a 20 s reach of the 2-link arm (nx = 4, nu = 2) at
Ts = 0.01 s. Event-based, the robot sends a few hundred estimates and the
operator about ten policies (horizons averaging 1000 steps); periodic, an
estimate every step and a policy every 1 s whose horizon is the remaining task
time (2000, 1900, ..., 100 steps). Counts and sizes are arguments, so the
simulator's real counts can be put in; the model is
:func:`evtele.transport.timing.traffic_cost`. Prints a table; the last line is
one JSON object.

    python tools/bench_bus.py                 # mix from 5 simulated paper episodes
    python tools/bench_bus.py --simulate 0    # the fixed mix given by the options
    python tools/bench_bus.py --estimates 380 --policies 12 --horizon 900 --float-format float64
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evtele.transport.timing import CanBitTiming, LinkModel, traffic_cost  # noqa: E402
from evtele.wire import estimate_size, policy_size  # noqa: E402

BUSES = {
    "classic-500k": CanBitTiming(bitrate=500_000),
    "classic-1M": CanBitTiming(bitrate=1_000_000),
    "fd-500k/2M": CanBitTiming(bitrate=500_000, data_bitrate=2_000_000, fd=True),
}


def scenario_sizes(args: argparse.Namespace) -> dict[str, tuple[list[int], list[int]]]:
    """Message sizes of both mixes: ``{"event"|"periodic": (estimate bytes, policy bytes)}``."""
    est = estimate_size(args.nx, args.float_format)
    steps = round(args.duration / args.ts)
    event = (
        [est] * args.estimates,
        [policy_size(args.nx, args.nu, args.horizon, args.float_format)] * args.policies,
    )
    per_policy = round(args.policy_period / args.ts)
    horizons = [steps - k for k in range(0, steps, per_policy)]  # the remaining task time
    periodic = (
        [est] * steps,
        [policy_size(args.nx, args.nu, m, args.float_format) for m in horizons],
    )
    return {"event": event, "periodic": periodic}


def simulated_sizes(seeds: int, float_format: str) -> dict[str, list[tuple[list[int], list[int]]]]:
    """Message sizes of real paper episodes (memory transport, same codec):
    event-based for ``seeds`` seeds, periodic (delta = 0) for seed 0."""
    import numpy as np

    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import run_episode
    from evtele.sim.task import load_task

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml").with_overrides(
        float_format=float_format
    )

    def sizes(t, seed):
        a = run_episode(t, seed).arrays
        est = a["bytes_est_msg"][a["bytes_est_msg"] > 0]
        pol = a["bytes_ctrl_msg"][a["bytes_ctrl_msg"] > 0]
        return [int(b) for b in est], [int(b) for b in np.atleast_1d(pol)]

    return {
        "event": [sizes(task, seed) for seed in range(seeds)],
        "periodic": [sizes(task.with_overrides(delta_est=0.0, delta_ctrl=0.0), 0)],
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    results = []
    if args.simulate > 0:
        mixes = simulated_sizes(args.simulate, args.float_format)
    else:
        mixes = {k: [v] for k, v in scenario_sizes(args).items()}
    for bus, timing in BUSES.items():
        model = LinkModel(timing, acks=not args.no_acks)
        for mix, runs in mixes.items():
            costs = [traffic_cost(model, e, c, args.duration).__dict__ for e, c in runs]
            # mean over the simulated seeds (one run for the fixed mixes)
            mean = {k: sum(c[k] for c in costs) / len(costs) for k in costs[0]}
            mean["longest_message_s"] = max(c["longest_message_s"] for c in costs)
            results.append({"bus": bus, "mix": mix, "runs": len(costs), **mean})
    return {
        "scenario": {
            "duration_s": args.duration,
            "ts_s": args.ts,
            "nx": args.nx,
            "nu": args.nu,
            "estimates": args.estimates,
            "policies": args.policies,
            "horizon": args.horizon,
            "policy_period_s": args.policy_period,
            "float_format": args.float_format,
            "simulated_seeds": args.simulate,
            "acks": not args.no_acks,
            "estimate_bytes": estimate_size(args.nx, args.float_format),
            "policy_bytes": policy_size(args.nx, args.nu, args.horizon, args.float_format),
        },
        "results": results,
    }


def _table(report: dict[str, Any]) -> str:
    s = report["scenario"]
    acks = "on" if s["acks"] else "off"
    head = (
        f"scenario: {s['duration_s']:g} s at Ts {s['ts_s']:g} s, nx={s['nx']}, nu={s['nu']}, "
        f"{s['float_format']}, acks {acks}; estimate {s['estimate_bytes']} B; "
        + (
            f"message mix from {s['simulated_seeds']} simulated paper episodes "
            "(event: mean per run)"
            if s["simulated_seeds"]
            else f"event-based policy (M={s['horizon']}) {s['policy_bytes']} B"
        )
    )
    cols = f"{'bus':<13}{'mix':<9}{'est':>6}{'pol':>5}{'KiB':>8}{'frames':>8}"
    cols += f"{'t_est s':>9}{'t_pol s':>9}{'load':>8}{'longest s':>11}  fits"
    lines = [head, cols]
    for r in report["results"]:
        kib = (r["payload_bytes_est"] + r["payload_bytes_ctrl"]) / 1024
        frames = r["frames_est"] + r["frames_ctrl"]
        fits = "yes" if r["bus_load"] <= 1 else "NO"
        lines.append(
            f"{r['bus']:<13}{r['mix']:<9}{r['messages_est']:>6.0f}{r['messages_ctrl']:>5.0f}"
            f"{kib:>8.1f}{frames:>8.0f}{r['bus_time_est_s']:>9.3f}{r['bus_time_ctrl_s']:>9.3f}"
            f"{r['bus_load']:>8.1%}{r['longest_message_s']:>11.3f}  {fits}"
        )
    lines.append(
        "load = bus time / episode duration; 'longest' = bus time of the largest message, "
        "which the paper's instantaneous link delivers within one step"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--estimates", type=int, default=300, help="event-based estimates sent")
    parser.add_argument("--policies", type=int, default=10, help="event-based policies sent")
    parser.add_argument("--horizon", type=int, default=1000, help="mean policy horizon M, steps")
    parser.add_argument("--nx", type=int, default=4)
    parser.add_argument("--nu", type=int, default=2)
    parser.add_argument("--duration", type=float, default=20.0, help="episode duration, s")
    parser.add_argument("--ts", type=float, default=0.01, help="sampling time, s")
    parser.add_argument(
        "--policy-period", type=float, default=1.0, help="periodic policy period, s"
    )
    parser.add_argument("--float-format", choices=("float32", "float64"), default="float32")
    parser.add_argument("--no-acks", action="store_true", help="leave the ACK frames out")
    parser.add_argument(
        "--simulate",
        type=int,
        default=5,
        help="take the message mix from this many simulated paper episodes (0: the counts above)",
    )
    args = parser.parse_args(argv)
    report = run(args)
    print(_table(report))
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
