#!/usr/bin/env python3
"""Save, then compare, every array of a fixed set of episodes: the check that a
speed change left the closed loop bit for bit the same.

    python tools/bitcheck_episodes.py save  DIR     # on the code before the change
    python tools/bitcheck_episodes.py check DIR     # on the code after it

The cases: the paper arm (Sec. IV, 20 s) with the ``auto`` and ``full`` policy
encodings, seeds 0-4; a UR5 episode; the arm over a timed link (10 ms); a short
arm episode over a timed lossy link. ``check`` compares every array of each
``episode.npz`` byte for byte (dtype and shape included) and the summary (less
its wall times, package versions and task path), prints one line per case, exits 1 if any
case differs, and ends with one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import Task, load_task
from evtele.transport.link import LinkSettings


def cases() -> Iterator[tuple[str, Task, int, LinkSettings | None]]:
    arm = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
    for enc in ("auto", "full"):
        task = load_task(arm, {"wire.policy_encoding": enc})
        for seed in range(5):
            yield f"arm_{enc}_{seed}", task, seed, None
    yield "ur5_0", load_task(SHIPPED_ROBOTS_DIR / "ur5" / "reach.toml"), 0, None
    task = load_task(arm)
    yield "arm_timed_0", task, 0, LinkSettings(kind="timed", latency_s=0.01)
    lossy = LinkSettings(kind="timed", latency_s=0.004, jitter_s=0.002, loss=0.05, seed=3)
    yield "arm_timed_lossy_1", task.with_overrides(duration_s=4.0), 1, lossy


def _summary(res) -> dict:
    # wall times, package versions and the task file's path differ from run to run
    skip = ("versions", "task_source")
    s = {k: v for k, v in res.summary.items() if "wall" not in k and k not in skip}
    return json.loads(json.dumps(s, default=str, sort_keys=True))


def _differences(d: Path, name: str, res) -> list[str]:
    with np.load(d / f"{name}.npz") as ref:
        out = []
        if set(ref.files) != set(res.arrays):
            out.append(f"keys {sorted(set(ref.files) ^ set(res.arrays))}")
        for k in ref.files:
            a, b = ref[k], res.arrays.get(k)
            if b is None:
                continue
            b = np.asarray(b)  # tobytes() is in C order whatever the strides
            if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
                out.append(k)
    s0 = json.loads((d / f"{name}.json").read_text())
    s1 = _summary(res)
    keys = sorted(k for k in set(s0) | set(s1) if s0.get(k) != s1.get(k))
    if keys:
        out.append(f"summary {keys}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=("save", "check"), help="save the arrays, or compare them")
    ap.add_argument("dir", type=Path, help="folder of the saved arrays")
    args = ap.parse_args()
    if args.mode == "check" and not args.dir.is_dir():
        print(f"bitcheck_episodes: {args.dir} does not exist; run 'save' first", file=sys.stderr)
        return 2
    args.dir.mkdir(parents=True, exist_ok=True)
    differ: list[str] = []
    cpu_total = 0.0
    for name, task, seed, link in cases():
        c = time.process_time()
        res = run_episode(task, seed=seed, link=link)
        cpu = time.process_time() - c
        cpu_total += cpu
        if args.mode == "save":
            np.savez(args.dir / f"{name}.npz", **res.arrays)
            (args.dir / f"{name}.json").write_text(json.dumps(_summary(res), sort_keys=True))
            print(f"{name}: saved ({cpu:.2f} CPU s)")
            continue
        diff = _differences(args.dir, name, res)
        if diff:
            differ.append(name)
        print(f"{name}: {'same' if not diff else 'DIFFERS: ' + ', '.join(diff)} ({cpu:.2f} CPU s)")
    print(json.dumps({"mode": args.mode, "cases_differ": differ, "cpu_s": round(cpu_total, 2)}))
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
