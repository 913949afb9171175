#!/usr/bin/env python3
"""The table of the sensitivity study in docs/REPRODUCTION.md, from the sweep folders
that ``tools/sensitivity_study.sh OUT`` made.

For every folder OUT/<name>/ it reads aggregated.csv (R_est, P_est and their
standard errors, n_runs, n_failed) and the episode records (for the Fig. 6 control
pattern: gamma_ctrl averaged over the runs, over the last quarter of the
decisions and over the earlier ones, the first decision left out since it
always sends), and prints one Markdown row per grid point with the change of
R_est and P_est against OUT/baseline. The seeds are the same in every folder
(common random numbers), so the change comes with the standard error of the
paired per-seed differences, which is much smaller than either point's own.
Last line: one JSON object.

    python tools/sensitivity_table.py OUT
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from evtele.experiments.tables import read_csv

ORDER = (
    "baseline",
    "initial_std",
    "com",
    "integrator",
    "measurement_std",
    "kl_order",
    "float_format",
    "replan",
    "noise_scale",
    "friction_plant_small",
    "friction_plant",
    "friction_model_small",
    "friction_model",
    "j_pi",
    "kl_reversed_x_measurement",
)
FIXED = {"delta_est", "delta_ctrl", "n_runs", "n_failed"}


def _point_of(row: dict, params: list[str]) -> str:
    parts = []
    for p in params:
        v = row[p]
        if p == "robot.model":
            v = Path(str(v)).name
        parts.append(f"{p} = {v}")
    return ", ".join(parts) or "the task file"


def _late_pattern(folder: Path, params: list[str], row: dict) -> tuple[float, float]:
    """Mean gamma_ctrl over the last quarter of the decisions and over the earlier ones."""
    g = []
    for p in sorted((folder / "episodes").glob("*.json")):
        rec = json.loads(p.read_text())
        kp = rec["key"].get("params", {})
        if all(_same(kp.get(k), row[k]) for k in params):
            g.append(rec["gamma_ctrl"][1:])
    a = np.asarray(g, dtype=float)
    n_late = max(1, a.shape[1] // 4)
    return float(a[:, -n_late:].mean()), float(a[:, :-n_late].mean())


def _paired(folder: Path, params: list[str], row: dict, base_rows: list[dict], m: str):
    """Mean and standard error of the per-seed difference of metric ``m`` to the baseline."""
    mine = {
        r["seed"]: r[m]
        for r in read_csv(folder / "results.csv")
        if all(str(r[k]) == str(row[k]) for k in params)
    }
    base = {r["seed"]: r[m] for r in base_rows}
    d = np.asarray([mine[s] - base[s] for s in sorted(mine) if s in base], dtype=float)
    se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
    return float(d.mean()), se


def _same(stored, shown) -> bool:
    if isinstance(stored, bool):  # the CSV writes a bool as 1 or 0
        return str(shown) in (("1", "True", "true") if stored else ("0", "False", "false"))
    if isinstance(stored, int | float):
        try:
            return float(stored) == float(shown)
        except (TypeError, ValueError):
            return False
    if isinstance(stored, list):
        return True  # one value per folder for list-valued keys (noise.windows)
    return str(stored) == str(shown)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    args = ap.parse_args()
    base_rows = read_csv(args.out / "baseline" / "results.csv")
    names = [n for n in ORDER if (args.out / n / "aggregated.csv").is_file()]
    print("| variant | runs (failed) | R_est | ΔR_est | P_est | ΔP_est | γ_ctrl late / earlier |")
    print("|---|---|---|---|---|---|---|")
    out = []
    for name in names:
        folder = args.out / name
        swept: set[str] = set()
        for rec_path in sorted((folder / "episodes").glob("*.json"))[:1]:
            swept = set(json.loads(rec_path.read_text())["key"].get("params", {}))
        for row in read_csv(folder / "aggregated.csv"):
            # the swept keys are the columns that are also an episode key's params (the
            # other columns are aggregates, whose set grows as the record does)
            params = [c for c in row if c in swept and c not in FIXED]
            late, earlier = _late_pattern(folder, params, row)
            dr, dr_se = _paired(folder, params, row, base_rows, "R_est")
            dp, dp_se = _paired(folder, params, row, base_rows, "P_est")
            what = _point_of(row, params)
            print(
                f"| {what} | {row['n_runs']} ({row['n_failed']}) | "
                f"{row['R_est_mean']:.4f} ± {row['R_est_se']:.4f} | {dr:+.4f} ± {dr_se:.4f} | "
                f"{row['P_est_mean']:.3f} ± {row['P_est_se']:.3f} | {dp:+.3f} ± {dp_se:.3f} | "
                f"{late:.3f} / {earlier:.3f} |"
            )
            out.append(
                {
                    "variant": name,
                    "point": what,
                    "n_runs": row["n_runs"],
                    "n_failed": row["n_failed"],
                    "R_est": row["R_est_mean"],
                    "R_est_se": row["R_est_se"],
                    "P_est": row["P_est_mean"],
                    "P_est_se": row["P_est_se"],
                    "dR_est": dr,
                    "dR_est_se": dr_se,
                    "dP_est": dp,
                    "dP_est_se": dp_se,
                    "gamma_ctrl_late": late,
                    "gamma_ctrl_earlier": earlier,
                }
            )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
