#!/usr/bin/env python3
"""The same robot and operator nodes with a Kalman filter and an LQR.

A unit mass (double integrator) is driven from x = 1 m to the origin; the
robot measures its position, runs a KF, and sends estimates by the KL
trigger (12); the operator designs a constant-gain LQR (8) and sends it by
the cost trigger (16). Nothing in the nodes knows which system this is.

    python examples/linear_double_integrator.py [--seed 0] [--delta-est 2] [--steps 1000]
"""

from __future__ import annotations

import argparse

import numpy as np

from evtele.sim.episode import run_closed_loop
from evtele.sim.linear import build_linear_setup, double_integrator


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--delta-est", type=float, default=2.0)
    ap.add_argument("--delta-ctrl", type=float, default=1e-6)
    ap.add_argument("--steps", type=int, default=1000)
    args = ap.parse_args(argv)
    model = double_integrator(ts_s=0.01)
    setup = build_linear_setup(
        model,
        x0=np.array([1.0, 0.0]),
        x_goal=np.zeros(2),
        n_steps=args.steps,
        replan_every=100,
        process_std=1e-3,
        measurement_std=0.01,
        C=np.array([[1.0, 0.0]]),
        Q_lqr=np.diag([10.0, 1.0]),
        R_lqr=np.array([[0.1]]),
        delta_est=args.delta_est,
        delta_ctrl=args.delta_ctrl,
        seed=args.seed,
    )
    s = run_closed_loop(setup).summary
    print(f"double integrator, KF + LQR, {args.steps} steps, seed {args.seed}")
    print(f"  estimates sent: {s['n_est']} (R_est = {s['R_est']:.3f}), P_est = {s['P_est']:.3g}")
    print(f"  policies sent:  {s['n_ctrl']} of {s['n_decisions']} decisions")
    print(f"  final error:    {s['final_error']:.4f} (start {s['start_goal_distance']:.2f})")
    print(f"  Fact 1: {s['fact1_ok']}, Fact 2: {s['fact2_ok']}")
    return s


if __name__ == "__main__":
    s = main()
    raise SystemExit(0 if s["fact1_ok"] and s["fact2_ok"] else 1)
