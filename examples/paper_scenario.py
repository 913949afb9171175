#!/usr/bin/env python3
"""The paper's Sec. IV scenario through the Python API.

Loads robots/two_link_arm/reach.toml, runs one episode, and prints what the
event triggers saved against periodic communication (delta = 0).

    python examples/paper_scenario.py [--seed 0] [--duration 20] [--out DIR]
"""

from __future__ import annotations

import argparse

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import load_task


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=None, help="shorter episode, s")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    task = task.with_overrides(duration_s=args.duration)
    event = run_episode(task, args.seed, out_dir=args.out).summary
    periodic = run_episode(task.with_overrides(delta_est=0.0, delta_ctrl=0.0), args.seed).summary

    print(f"task {task.name}: {task.n_steps} steps, seed {args.seed}")
    print(f"{'':24}{'event-based':>14}{'periodic':>14}")
    for key in ("n_est", "n_ctrl", "bytes_est", "bytes_ctrl"):
        print(f"{key:24}{event[key]:>14}{periodic[key]:>14}")
    for key in ("P_est", "P_ctrl", "final_error", "realized_cost"):
        print(f"{key:24}{event[key]:>14.4g}{periodic[key]:>14.4g}")
    total_e = event["bytes_est"] + event["bytes_ctrl"]
    total_p = periodic["bytes_est"] + periodic["bytes_ctrl"]
    print(f"bytes saved: {100.0 * (1 - total_e / total_p):.1f} %")
    print(f"Fact 1 held: {event['fact1_ok']}, Fact 2 held: {event['fact2_ok']}")
    return 0 if event["fact1_ok"] and event["fact2_ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
