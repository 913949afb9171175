#!/usr/bin/env python3
"""Every in-scope robot's default task on a classic CAN bus: bytes, bus time, bus load.

For each robot of ``tests/robots_in_scope.txt`` this runs ``evtele run --robot
NAME`` (its shipped ``reach.toml`` if there is one, else the default task; the
ideal in-memory link, seed 0) with the bus modelled as classic CAN at
``--bitrate`` (1 Mbit/s by default, acks included) and the policy encoding
``--policy-encoding`` (the default ``auto``), and reads its ``summary.json``:
policies sent, policy and estimate bytes, the largest policy's bus time
against the decision (replanning) period, and the average bus load. Each
robot's summary is kept under ``OUT/NAME/``; a rerun skips robots already
done (``--redo`` runs them again). Prints a Markdown table; the last line is
one JSON object.

    python tools/robot_bus_table.py --out out/robot_bus
    python tools/robot_bus_table.py --robots ur5,panda --policy-encoding full
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LIST_PATH = ROOT / "tests" / "robots_in_scope.txt"


def in_scope() -> list[str]:
    lines = LIST_PATH.read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]


def run_robot(name: str, out: Path, bitrate: int, encoding: str, seed: int) -> dict:
    """The episode's summary (run now, or read from ``out/summary.json``)."""
    from evtele.cli import main

    argv = ["run", "--robot", name, "--bitrate", str(bitrate), "--seed", str(seed)]
    argv += ["--policy-encoding", encoding, "--out", str(out), "-q"]
    t0 = time.perf_counter()
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    s = json.loads((out / "summary.json").read_text())
    s["_rc"] = rc
    s["_tool_wall_s"] = time.perf_counter() - t0
    return s


def row_of(name: str, s: dict) -> dict:
    pol = s.get("policies_sent", [])
    biggest = max(pol, key=lambda p: p["bytes"]) if pol else None
    period = float(s["replan_period_s"])
    encodings = sorted({p["encoding"] for p in pol})
    return {
        "robot": name,
        "task": s.get("task"),
        "duration_s": float(s["episode_duration_s"]),
        "replan_period_s": period,
        "decisions": int(s["n_decisions"]),
        "policies": int(s["n_ctrl"]),
        "bytes_ctrl": int(s["bytes_ctrl"]),
        "bytes_est": int(s["bytes_est"]),
        "largest_policy_bytes": biggest["bytes"] if biggest else 0,
        "largest_policy_bus_time_s": biggest["bus_time_s"] if biggest else 0.0,
        "largest_policy_over_period": (biggest["bus_time_s"] / period) if biggest else 0.0,
        "bus_load": float(s["bus_load"]),
        "encodings": encodings,
        "bitrate": int(s["bitrate"]),
        "fd": bool(s["fd"]),
        "fact2_ok": bool(s["fact2_ok"]),
        "final_error": float(s["final_error"]),
        "wall_time_s": float(s["wall_time_s"]),
    }


def table(rows: list[dict]) -> str:
    head = (
        "| robot | T s | replan s | policies / decisions | policy B | est B | largest policy "
        "(B, bus ms, × period) | bus load | encodings |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['robot']} | – | – | – | – | – | – | failed: {r['error']} | – |")
            continue
        lines.append(
            f"| {r['robot']} | {r['duration_s']:g} | {r['replan_period_s']:g} | "
            f"{r['policies']} / {r['decisions']} | {r['bytes_ctrl']:,} | {r['bytes_est']:,} | "
            f"{r['largest_policy_bytes']:,}, {1e3 * r['largest_policy_bus_time_s']:.1f}, "
            f"{r['largest_policy_over_period']:.2f} | {100 * r['bus_load']:.1f} % | "
            f"{', '.join(r['encodings'])} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/robot_bus", help="folder (resumable)")
    ap.add_argument("--robots", default=None, help="comma-separated (default: all in scope)")
    ap.add_argument("--bitrate", type=int, default=1_000_000, help="classic CAN bit rate")
    ap.add_argument("--policy-encoding", default="auto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--redo", action="store_true", help="run robots already done again")
    args = ap.parse_args(argv)
    names = args.robots.split(",") if args.robots else in_scope()
    out = Path(args.out)
    rows = []
    for name in names:
        d = out / f"{name}.{args.policy_encoding}.{args.bitrate}"
        try:
            if args.redo or not (d / "summary.json").is_file():
                s = run_robot(name, d, args.bitrate, args.policy_encoding, args.seed)
            else:
                s = json.loads((d / "summary.json").read_text())
            r = row_of(name, s)
        except Exception as err:  # noqa: BLE001 - one robot's failure is a row, not the end
            r = {"robot": name, "error": f"{type(err).__name__}: {str(err).splitlines()[0]}"}
        rows.append(r)
        print(
            f"{name}: "
            + (
                r["error"]
                if "error" in r
                else f"load {100 * r['bus_load']:.1f} %, {r['policies']} policies, "
                f"{r['bytes_ctrl']} B, largest {r['largest_policy_over_period']:.2f} x period"
            ),
            file=sys.stderr,
            flush=True,
        )
    print(table(rows))
    print(
        json.dumps({"bitrate": args.bitrate, "policy_encoding": args.policy_encoding, "rows": rows})
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
