"""The paper scenario over a lossy, delayed link: does the scheme keep its guarantees?

For each seed, the same episode runs on a lossless timed link and on a link
with frame loss and latency (the plant's noise is the same: the link draws
from its own generator). Printed per configuration: completed episodes,
Fact 1 at settled steps, desyncs the nodes did not find, the longest desync,
retransmissions, lost frames and messages, and the final error and realised
cost against the lossless run of the same seed. The last line is one JSON
object.

    python tools/bench_link.py                 # 20 seeds, CAN FD 500 kbit/s / 2 Mbit/s
    python tools/bench_link.py --seeds 5 --classic
    python tools/bench_link.py --grid out/robustness   # + the robustness grid (resumable)

With ``--grid DIR`` it also runs (or completes) ``evtele robustness`` in DIR
with ``--seeds`` runs per point and puts its table into the JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evtele.robot import SHIPPED_ROBOTS_DIR  # noqa: E402
from evtele.sim.episode import run_episode  # noqa: E402
from evtele.sim.task import load_task  # noqa: E402
from evtele.transport.link import LinkSettings  # noqa: E402

CONFIGS = {
    "loss10_lat20ms": {"loss": 0.10, "latency_s": 0.02},
    "burst20_loss5": {"loss": 0.05, "burst_length": 20.0, "latency_s": 0.02},
}


def _run(task, seed, fd, **link):
    res = run_episode(
        task, seed, transport_options={"fd": fd}, link=LinkSettings("timed", seed=seed, **link)
    )
    return res.summary


def _run_job(job):
    task, name, seed, fd = job
    return name, seed, _run(task, seed, fd, **CONFIGS.get(name, {}))


def _run_all(task, names, seeds, fd, jobs):
    """{(name, seed): summary} for the lossless runs (name None) and each configuration."""
    work = [(task, name, s, fd) for name in names for s in range(seeds)]
    if jobs <= 1:
        done = [_run_job(w) for w in work]
    else:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(jobs) as pool:
            done = pool.map(_run_job, work, chunksize=1)
    return {(name, s): summary for name, s, summary in done}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=None, help="shorter episodes, s")
    ap.add_argument("--classic", action="store_true", help="classic CAN 500 kbit/s, not FD")
    ap.add_argument("--grid", help="also run the robustness grid in this folder (resumable)")
    ap.add_argument("--jobs", type=int, default=0, help="processes for --grid (0 = all cores)")
    ap.add_argument("--skip-configs", action="store_true", help="only the --grid")
    ap.add_argument("--episode-jobs", type=int, default=1, help="processes for the episodes")
    args = ap.parse_args(argv)
    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    if args.duration:
        task = task.with_overrides(duration_s=args.duration)
    fd = not args.classic
    t0 = time.perf_counter()
    names = [] if args.skip_configs else [None, *CONFIGS]
    runs = _run_all(task, names, args.seeds, fd, args.episode_jobs)
    base = {s: runs[(None, s)] for s in range(args.seeds)} if names else {}
    out: dict[str, object] = {
        "seeds": args.seeds,
        "bus": "classic 500k" if args.classic else "FD 500k/2M",
    }
    for name in [] if args.skip_configs else CONFIGS:
        rows = [runs[(name, s)] for s in range(args.seeds)]
        err = np.array([r["final_error"] for r in rows])
        err0 = np.array([base[s]["final_error"] for s in range(args.seeds)])
        cost = np.array([r["realized_cost"] for r in rows])
        cost0 = np.array([base[s]["realized_cost"] for s in range(args.seeds)])
        fig = {
            "completed": len(rows),
            "fact1_settled_violations": sum(not r["fact1_settled_ok"] for r in rows),
            "undetected_desync_steps": int(sum(r["predictor_mismatches"] for r in rows)),
            "desync_events": int(sum(r["desync_events"] for r in rows)),
            "desync_max_steps": int(max(r["desync_max_steps"] for r in rows)),
            "desync_unresolved": int(sum(r["desync_unresolved"] for r in rows)),
            "desync_max_steps_per_seed": [int(r["desync_max_steps"]) for r in rows],
            "wrong_or_future_step_rejections": int(
                sum(
                    r["rejected_by_node"]["operator"].get("future_step", 0)
                    + r["rejected_by_node"]["operator"].get("wrong_step", 0)
                    for r in rows
                )
            ),
            "settled_fraction_mean": float(
                np.mean([r["settled_steps"] / r["n_steps"] for r in rows])
            ),
            "R_est_mean": float(np.mean([r["R_est"] for r in rows])),
            "retransmissions_mean": float(np.mean([r["retransmissions"] for r in rows])),
            "frames_lost_mean": float(np.mean([r["frames_lost"] for r in rows])),
            "messages_lost_mean": float(np.mean([r["messages_lost"] for r in rows])),
            "final_error_mean": float(err.mean()),
            "final_error_lossless_mean": float(err0.mean()),
            "final_error_ratio_of_means": float(err.mean() / err0.mean()),
            "final_error_ratio_median": float(np.median(err / np.maximum(err0, 1e-12))),
            "final_error_ratio_max": float(np.max(err / np.maximum(err0, 1e-12))),
            "final_error_ratio_per_seed": [
                round(float(x), 4) for x in err / np.maximum(err0, 1e-12)
            ],
            "realized_cost_ratio_of_means": float(cost.mean() / cost0.mean()),
            "max_d_est_in_flight": float(max(r["max_d_est_in_flight"] for r in rows)),
        }
        out[name] = fig
        print(f"{name}:")
        for k, v in fig.items():
            print(f"  {k:<34} {v:.4g}" if isinstance(v, float) else f"  {k:<34} {v}")
    if args.grid:
        from evtele.experiments.robustness import markdown_table, run_robustness

        _, rows, csv_path, png = run_robustness(
            out_dir=args.grid,
            runs=args.seeds,
            duration_s=args.duration,
            classic=args.classic,
            jobs=args.jobs,
        )
        print(markdown_table(rows), end="")
        print(f"  {csv_path}, {png}")
        keep = ("R_est", "messages", "retransmissions", "final_error", "realized_cost", "settled")
        out["grid"] = [
            {
                "loss": r["loss"],
                "latency_s": r["latency_s"],
                "n_runs": r["n_runs"],
                "fact1_settled_ok": r["fact1_settled_ok"],
                "desync_max_steps_mean": r["desync_max_steps_mean"],
                **{f"{m}_mean": r[f"{m}_mean"] for m in keep},
            }
            for r in rows
        ]
    out["wall_s"] = time.perf_counter() - t0
    print(json.dumps(out, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
