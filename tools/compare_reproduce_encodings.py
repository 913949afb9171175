#!/usr/bin/env python3
"""The reproduction (Figs. 7-8) with two policy encodings, point by point.

Runs ``evtele reproduce`` (:func:`evtele.experiments.reproduce.reproduce`) for
each encoding into its own resumable folder ``OUT/<encoding>/`` in stages of
growing run counts (by default 5, 10, 20, 30, 40, 50 seeds per point), the
encodings alternating, so that when time runs out both have the same seeds.
Stopped and restarted (after Ctrl-C or ``kill``), it skips every stored
episode. ``--stop-after HH:MM`` (UTC) starts no new stage after that time.

Then, on the seeds every point of both folders holds, it compares each metric
of each point of Figs. 7 and 8 (R_est, P_est, R_ctrl, P_ctrl, final error,
realised cost): the difference of the means (encoding B minus A) in units of
A's standard error of the mean (``d/se_A``), and in units of the standard
error of the paired difference (``d/se_pair``; the seeds are common random
numbers). The acceptance reads ``|d| <= se_A``. The last line is one JSON
object.

    python tools/compare_reproduce_encodings.py --out out/compare_enc --jobs 2
    python tools/compare_reproduce_encodings.py --out out/compare_enc --report-only
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evtele.experiments.reproduce import (  # noqa: E402
    FIG7_DELTA_CTRL,
    FIG8_DELTA_EST,
    PAPER_DELTA_CTRL,
    PAPER_DELTA_EST,
    paper_task,
    reproduce,
)
from evtele.experiments.store import EpisodeKey, EpisodeStore, summary_of, task_fingerprint  # noqa: E402

METRICS = ("R_est", "P_est", "R_ctrl", "P_ctrl", "final_error", "realized_cost")


def task_for(encoding: str):
    return paper_task().with_overrides(policy_encoding=encoding)


def points() -> list[tuple[str, float, float]]:
    """(figure, delta_est, delta_ctrl) of Figs. 7 and 8 (the shared point once per figure)."""
    fig7 = [("fig7", de, FIG7_DELTA_CTRL) for de in PAPER_DELTA_EST]
    fig8 = [("fig8", FIG8_DELTA_EST, dc) for dc in PAPER_DELTA_CTRL]
    return fig7 + fig8


def stored(out: Path, encoding: str, de: float, dc: float, seeds: range) -> dict[int, dict]:
    store = EpisodeStore(out / encoding, task_fingerprint(task_for(encoding)))
    found = {}
    for s in seeds:
        key = EpisodeKey(de, dc, s)
        if store.is_done(key):
            found[s] = summary_of(store.load(key))
    return found


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    n = len(x)
    return float(np.mean(x)), (float(np.std(x, ddof=1) / math.sqrt(n)) if n > 1 else math.nan)


def _ratio(d: float, se: float) -> float:
    if se > 0:
        return d / se
    return 0.0 if d == 0 else math.copysign(math.inf, d)


def compare(out: Path, enc_a: str, enc_b: str, max_runs: int) -> dict:
    """Per point and metric: means, standard errors, d/se_A and d/se_pair on common seeds."""
    seeds = range(max_runs)
    per_point = []
    common_all: set[int] | None = None
    data = {}
    for fig, de, dc in points():
        a = stored(out, enc_a, de, dc, seeds)
        b = stored(out, enc_b, de, dc, seeds)
        data[(fig, de, dc)] = (a, b)
        common = set(a) & set(b)
        common_all = common if common_all is None else common_all & common
    # Every point on the same seeds: the largest prefix 0..n-1 all points hold.
    n = 0
    while common_all is not None and n in common_all:
        n += 1
    use = list(range(n))
    for (fig, de, dc), (a, b) in data.items():
        row: dict = {"figure": fig, "delta_est": de, "delta_ctrl": dc, "n_runs": n}
        if n == 0:
            per_point.append(row)
            continue
        for m in METRICS:
            xa = np.asarray([a[s][m] for s in use], dtype=float)
            xb = np.asarray([b[s][m] for s in use], dtype=float)
            ma, sa = _mean_se(xa)
            mb, sb = _mean_se(xb)
            _, sp = _mean_se(xb - xa)
            d = mb - ma
            row[m] = {
                enc_a: ma,
                f"{enc_a}_se": sa,
                enc_b: mb,
                f"{enc_b}_se": sb,
                "diff": d,
                "d_over_se_a": _ratio(d, sa),
                "d_over_se_pair": _ratio(d, sp),
            }
        per_point.append(row)
    return {"n_runs": n, "points": per_point}


def _se_text(mean: float, se: float) -> str:
    return f"{mean:.4g} ± {se:.2g}"


def print_table(res: dict, enc_a: str, enc_b: str, metrics=("R_est", "P_est", "R_ctrl", "P_ctrl")):
    """A Markdown table: per point and metric, A ± se, B ± se, d/se_A (d/se_pair)."""
    n = res["n_runs"]
    print(f"\n{enc_b} vs {enc_a}, {n} runs per point (seeds 0..{n - 1}); cells: "
          f"{enc_a} ± s.e., {enc_b} ± s.e., d/se_{enc_a} (d/se_pair)")  # fmt: skip
    print("| fig | δ_est | δ_ctrl | " + " | ".join(metrics) + " |")
    print("|---|---|---|" + "---|" * len(metrics))
    for r in res["points"]:
        if r["n_runs"] == 0:
            continue
        cells = []
        for m in metrics:
            c = r[m]
            cells.append(
                f"{_se_text(c[enc_a], c[f'{enc_a}_se'])}, {_se_text(c[enc_b], c[f'{enc_b}_se'])}, "
                f"**{c['d_over_se_a']:+.2f}** ({c['d_over_se_pair']:+.2f})"
            )
        print(
            f"| {r['figure'][-1]} | {r['delta_est']:g} | {r['delta_ctrl']:g} | "
            + " | ".join(cells)
            + " |"
        )


def summarise(res: dict) -> dict:
    """Largest |d/se_A| per metric over the points, and the points beyond one s.e."""
    worst: dict = {}
    beyond: dict = {}
    for m in METRICS:
        vals = [
            (abs(r[m]["d_over_se_a"]), r["figure"], r["delta_est"], r["delta_ctrl"])
            for r in res["points"]
            if m in r
        ]
        if not vals:
            continue
        v = max(vals)
        worst[m] = {"abs_d_over_se_a": v[0], "at": [v[1], v[2], v[3]]}
        beyond[m] = sum(1 for x in vals if x[0] > 1.0)
    return {"worst": worst, "points_beyond_1se": beyond, "n_points": len(res["points"])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/compare_encodings", help="folder (resumable)")
    ap.add_argument("--encodings", default="full,auto", help="A,B: B is compared with A")
    ap.add_argument("--stages", default="5,10,20,30,40,50", help="run counts, growing")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (0 = all cores)")
    ap.add_argument("--stop-after", default=None, help="HH:MM UTC: start no stage after it")
    ap.add_argument("--report-only", action="store_true", help="compare what is stored")
    ap.add_argument("--json-out", default=None, help="also write the result JSON here")
    args = ap.parse_args(argv)
    out = Path(args.out)
    enc_a, enc_b = args.encodings.split(",")
    stages = [int(s) for s in args.stages.split(",")]
    stop = None
    if args.stop_after:
        hh, mm = (int(x) for x in args.stop_after.split(":"))
        now = dt.datetime.now(dt.UTC)
        stop = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
    if not args.report_only:
        for n in stages:
            for enc in (enc_a, enc_b):
                if stop is not None and dt.datetime.now(dt.UTC) >= stop:
                    print(f"stop-after {args.stop_after} reached: no stage {n} for {enc}")
                    break
                t0 = time.perf_counter()
                r = reproduce(
                    task=task_for(enc),
                    runs=n,
                    out_dir=out / enc,
                    jobs=args.jobs,
                    progress=False,
                )
                print(
                    f"stage {n:>3} runs {enc:<6}: {r.stats.ran} run, {r.stats.skipped} reused, "
                    f"{time.perf_counter() - t0:.0f} s",
                    flush=True,
                )
            else:
                continue
            break
    res = compare(out, enc_a, enc_b, max(stages))
    if res["n_runs"]:
        print_table(res, enc_a, enc_b)
    res["summary"] = summarise(res) if res["n_runs"] else {}
    res["encodings"] = [enc_a, enc_b]
    text = json.dumps(res, allow_nan=True)
    if args.json_out:
        Path(args.json_out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
