"""CSV files of sweeps and figures, written atomically with exact floats.

Floats are written with ``repr`` so that reading a CSV back gives bit for bit
the numbers that were written (and plotted): the tests compare figures with
their CSV files exactly.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["write_csv", "read_csv", "RESULT_COLUMNS", "result_row"]

#: Columns of results.csv, one row per episode.
RESULT_COLUMNS: tuple[str, ...] = (
    "delta_est",
    "delta_ctrl",
    "seed",
    "R_est",
    "P_est",
    "R_ctrl",
    "P_ctrl",
    "max_d_est",
    "max_d_ctrl",
    "fact1_ok",
    "fact2_ok",
    "fact1_settled_ok",
    "predictors_agree",
    "desync_events",
    "desync_steps",
    "retransmissions",
    "messages_lost",
    "late_policies",
    "final_error",
    "realized_cost",
    "n_est",
    "n_ctrl",
    "n_steps",
    "n_decisions",
    "bytes_est",
    "bytes_ctrl",
    "bytes",
    "wall_time_s",
)


def result_row(summary: Mapping[str, Any]) -> dict[str, Any]:
    """One results.csv row from an episode summary."""
    row = {c: summary.get(c, "") for c in RESULT_COLUMNS if c != "bytes"}
    row["bytes"] = int(summary["bytes_est"]) + int(summary["bytes_ctrl"])
    return row


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    return str(v)


def write_csv(path: str | Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> Path:
    """Write ``rows`` (dicts) with a header of ``columns``, atomically."""
    from evtele.sim.episode import atomic_write_bytes

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_cell(r.get(c, "")) for c in columns])
    atomic_write_bytes(path, buf.getvalue().encode())
    return Path(path)


def _parse(text: str) -> Any:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def read_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a CSV written by :func:`write_csv`, numbers parsed (int, else float)."""
    with open(path, newline="") as f:
        return [{k: _parse(v) for k, v in row.items()} for row in csv.DictReader(f)]
