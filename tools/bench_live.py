"""Live operation against the simulator: ``evtele live`` on the paper scenario, shortened.

For each seed this runs ``evtele live`` (a python-can-remote bridge on
127.0.0.1 and the two nodes as processes, in real time) and the simulator on
the same task, seed and link model (a lossless timed link with the live
nodes' latency, CAN FD 500 kbit/s / 2 Mbit/s). Printed per seed: the robot
loop's wall time against the episode's duration, the missed deadlines and
the 99th percentile of the compute time per step on both sides, Facts 1/2 and
the agreement of the predictors on the merged logs, and the message counts of
the live run next to the simulator's. The last line is one JSON object.

    python tools/bench_live.py                     # 5 s, seeds 0..2
    python tools/bench_live.py --duration 20 --seeds 1
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evtele.live.common import BusOptions, live_link  # noqa: E402
from evtele.robot import SHIPPED_ROBOTS_DIR  # noqa: E402
from evtele.sim.episode import run_episode  # noqa: E402
from evtele.sim.task import load_task  # noqa: E402

COUNTS = (
    "n_est",
    "n_ctrl",
    "sent_est",
    "sent_ctrl",
    "accepted_est",
    "accepted_ctrl",
    "messages_receipt",
    "retransmissions",
    "watchdog_steps",
    "desync_events",
)


def _sim(task, seed: int) -> dict:
    opts = BusOptions(url="ws://unused/").transport_options()
    res = run_episode(task, seed, transport="memory", transport_options=opts, link=live_link(task))
    return res.summary


def _live(task_path: Path, duration: float, seed: int, out: Path, extra: list[str]) -> tuple:
    cmd = [sys.executable, "-m", "evtele", "live", "--task", str(task_path)]
    cmd += ["--duration", str(duration), "--seed", str(seed), "--out", str(out), *extra]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=duration + 600)
    wall = time.perf_counter() - t
    if proc.returncode not in (0, 3):
        sys.stderr.write(proc.stdout + proc.stderr)
        raise SystemExit(f"evtele live failed with code {proc.returncode}")
    return json.loads((out / "summary.json").read_text()), wall, proc.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=str(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"))
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--rt-priority", type=int, default=None, help="passed to evtele live")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    task = load_task(args.task).with_overrides(duration_s=args.duration)
    extra = [] if args.rt_priority is None else ["--rt-priority", str(args.rt_priority)]
    rows = []
    with tempfile.TemporaryDirectory(prefix="evtele-bench-live-") as tmp:
        for seed in range(args.seeds):
            s, cmd_wall, code = _live(
                Path(args.task), args.duration, seed, Path(tmp) / str(seed), extra
            )
            ref = _sim(task, seed)
            row = {
                "seed": seed,
                "exit_code": code,
                "loop_wall_s": s["wall_time_s"],
                "wall_error_s": s["wall_time_s"] - args.duration,
                "command_wall_s": cmd_wall,
                "missed_deadlines_robot": s["missed_deadlines_robot"],
                "missed_deadlines_operator": s["missed_deadlines_operator"],
                "step_compute_p99_s_robot": s["step_compute_p99_s_robot"],
                "step_compute_p99_s_operator": s["step_compute_p99_s_operator"],
                "step_lateness_max_s_robot": s["step_lateness_max_s_robot"],
                "step_jitter_s_robot": s["step_jitter_s_robot"],
                "late_policies_operator": s["late_policies_operator"],
                "replan_compute_max_s": s["replan_compute_max_s"],
                "facts_ok": bool(s["fact1_settled_ok"] and s["fact2_ok"] and s["predictors_agree"]),
                "final_error_live": s["final_error"],
                "final_error_sim": ref["final_error"],
                "live": {k: s.get(k) for k in COUNTS},
                "sim": {k: ref.get(k) for k in COUNTS},
            }
            rows.append(row)
            print(
                f"seed {seed}: loop {row['loop_wall_s']:.3f} s for {args.duration} s "
                f"(command {cmd_wall:.1f} s); missed deadlines robot "
                f"{row['missed_deadlines_robot']} / operator {row['missed_deadlines_operator']}; "
                f"p99 compute robot {1e3 * row['step_compute_p99_s_robot']:.2f} ms, operator "
                f"{1e3 * row['step_compute_p99_s_operator']:.2f} ms; facts ok {row['facts_ok']}; "
                f"late policies {row['late_policies_operator']}"
            )
            for k in COUNTS:
                print(f"    {k:18s} live {row['live'][k]!s:>6}   sim {row['sim'][k]!s:>6}")
            print(
                f"    final error        live {row['final_error_live']:.4g}   "
                f"sim {row['final_error_sim']:.4g}"
            )
    walls = [abs(r["wall_error_s"]) for r in rows]
    out = {
        "duration_s": args.duration,
        "seeds": args.seeds,
        "wall_within_0p3_s": all(w <= 0.3 for w in walls),
        "max_wall_error_s": max(walls),
        "missed_deadlines_robot_total": sum(r["missed_deadlines_robot"] for r in rows),
        "missed_deadlines_operator_total": sum(r["missed_deadlines_operator"] for r in rows),
        "step_compute_p99_s_robot_max": max(r["step_compute_p99_s_robot"] for r in rows),
        "step_compute_p99_s_operator_max": max(r["step_compute_p99_s_operator"] for r in rows),
        "facts_ok_all": all(r["facts_ok"] for r in rows),
        "counts_equal_sim": sum(r["live"] == r["sim"] for r in rows),
        "runs": rows,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
