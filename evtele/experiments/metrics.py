"""Sec. IV-D metrics over many episodes: means, standard errors, trigger rates in time.

The per-episode numbers (``R_est``, ``P_est``, ``R_ctrl``, ``P_ctrl`` of one run,
i.e. the paper's rates and the time-averages ``d_bar``) come from the episode
runner's ``summary``; this module averages them over runs, which gives the
paper's ``R^est``, ``P^est``, ``R^ctrl``, ``P^ctrl`` (Sec. IV-D), and turns the
per-step triggers of many runs into the averaged rates of Fig. 6.

Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "AGGREGATED_METRICS",
    "MeanSE",
    "mean_se",
    "aggregate",
    "gamma_matrix",
    "binned_rate",
    "window_mean",
]

#: Metrics of one episode that are averaged over the runs of a sweep point
#: (``bytes`` is ``bytes_est + bytes_ctrl``).
AGGREGATED_METRICS: tuple[str, ...] = (
    "R_est",
    "P_est",
    "R_ctrl",
    "P_ctrl",
    "final_error",
    "bytes_est",
    "bytes_ctrl",
    "bytes",
)


@dataclass(frozen=True)
class MeanSE:
    """Mean of ``n`` samples and its standard error ``std(ddof=1) / sqrt(n)`` (nan for n < 2)."""

    mean: float
    se: float
    n: int


def mean_se(values: Iterable[float]) -> MeanSE:
    """Mean and standard error of the mean of ``values`` (must be non-empty)."""
    a = np.asarray(list(values), dtype=float)
    if a.size == 0:
        raise ValueError("mean_se of no values")
    se = float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else math.nan
    return MeanSE(float(a.mean()), se, int(a.size))


def _metric(summary: Mapping[str, Any], name: str) -> float:
    if name == "bytes":
        return float(summary["bytes_est"]) + float(summary["bytes_ctrl"])
    return float(summary[name])


def aggregate(
    summaries: Sequence[Mapping[str, Any]],
    group_by: Callable[[Mapping[str, Any]], Hashable],
    metrics: Sequence[str] = AGGREGATED_METRICS,
) -> dict[Hashable, dict[str, Any]]:
    """Group episode summaries by ``group_by(summary)`` and average each metric.

    Returns, per group (in sorted key order), ``{"n_runs", "<m>_mean", "<m>_se"
    for m in metrics, "max_d_est", "max_d_ctrl" (largest over the runs),
    "fact1_ok", "fact2_ok" (every run held the Fact), "fact1_settled_ok",
    "predictors_agree" (every run), "desync_events" (summed over the runs)}``.
    """
    groups: dict[Hashable, list[Mapping[str, Any]]] = {}
    for s in summaries:
        groups.setdefault(group_by(s), []).append(s)
    out: dict[Hashable, dict[str, Any]] = {}
    for key in sorted(groups):
        rows = groups[key]
        agg: dict[str, Any] = {"n_runs": len(rows)}
        for m in metrics:
            ms = mean_se(_metric(r, m) for r in rows)
            agg[f"{m}_mean"] = ms.mean
            agg[f"{m}_se"] = ms.se
        agg["max_d_est"] = max(float(r["max_d_est"]) for r in rows)
        agg["max_d_ctrl"] = max(float(r["max_d_ctrl"]) for r in rows)
        agg["fact1_ok"] = all(bool(r["fact1_ok"]) for r in rows)
        agg["fact2_ok"] = all(bool(r["fact2_ok"]) for r in rows)
        # on a real link: Fact 1 at settled steps, and no desync the nodes did not find
        agg["fact1_settled_ok"] = all(bool(r.get("fact1_settled_ok", r["fact1_ok"])) for r in rows)
        agg["predictors_agree"] = all(bool(r.get("predictors_agree", True)) for r in rows)
        agg["desync_events"] = int(sum(int(r.get("desync_events", 0)) for r in rows))
        out[key] = agg
    return out


def gamma_matrix(index_lists: Sequence[Sequence[int]], length: int) -> np.ndarray:
    """Runs' trigger instants (indices where gamma = 1) as a 0/1 matrix ``[runs, length]``."""
    g = np.zeros((len(index_lists), length), dtype=np.int8)
    for i, idx in enumerate(index_lists):
        g[i, np.asarray(idx, dtype=np.int64)] = 1
    return g


def binned_rate(
    gamma: np.ndarray, ts_s: float, bin_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average a ``[runs, K]`` 0/1 trigger matrix over runs and over time bins.

    Bins hold ``round(bin_s / ts_s)`` steps (the last one may be shorter).
    Returns ``(t_start_s [B], t_end_s [B], rate [B])``, where ``rate`` is the
    fraction of (run, step) pairs in the bin with gamma = 1: the probability
    that an estimate is sent at a step of that bin.
    """
    gamma = np.asarray(gamma, dtype=float)
    if gamma.ndim != 2:
        raise ValueError(f"gamma must be [runs, K], got shape {gamma.shape}")
    K = gamma.shape[1]
    w = max(1, int(round(bin_s / ts_s)))
    starts = np.arange(0, K, w)
    per_step = gamma.mean(axis=0)
    sums = np.add.reduceat(per_step, starts) if K else np.zeros(0)
    counts = np.minimum(starts + w, K) - starts
    return starts * ts_s, np.minimum(starts + w, K) * ts_s, sums / counts


def window_mean(t_s: np.ndarray, values: np.ndarray, start_s: float, end_s: float) -> float:
    """Mean of ``values`` over the samples with ``start_s <= t_s < end_s`` (nan if none)."""
    t_s = np.asarray(t_s, dtype=float)
    m = (t_s >= start_s - 1e-9) & (t_s < end_s - 1e-9)
    return float(np.asarray(values, dtype=float)[m].mean()) if m.any() else math.nan
