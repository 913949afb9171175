"""The paper scenario over a lossy, delayed CAN bus: a robustness figure beyond the paper.

``evtele robustness`` sweeps the paper's Sec. IV task over frame loss
(default 0, 1, 5, 10, 20 %) and latency (0, 10, 50, 100 ms) on the timed link
(:class:`~evtele.transport.link.TimedLink`: ISO-TP frames, arbitration and bit
timing of a CAN FD bus at 500 kbit/s / 2 Mbit/s, or classic CAN at 500 kbit/s
with ``--classic``), with 20 runs per point. Each run's link draws from a
generator seeded with the run's seed, so runs differ in their losses as in
their noise, and the same run at another loss has the same plant noise.

It is a sweep like any other (resumable, in ``--out``; the episodes are the
sweep's records), plus ``robustness.csv`` (one row per point: means and
standard errors) and ``robustness.png``, which draws R_est, messages,
retransmissions, final error and realised cost against loss, one line per
latency.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "LOSSES",
    "LATENCIES_S",
    "METRICS",
    "robustness_episode",
    "robustness_episode_classic",
    "robustness_rows",
    "plot_robustness",
    "run_robustness",
]

LOSSES = (0.0, 0.01, 0.05, 0.1, 0.2)
LATENCIES_S = (0.0, 0.01, 0.05, 0.1)

#: per-run numbers averaged at each point (``messages`` = n_est + n_ctrl,
#: ``settled`` = the share of settled steps)
METRICS = (
    "R_est",
    "messages",
    "retransmissions",
    "final_error",
    "realized_cost",
    "frames_lost",
    "messages_lost",
    "desync_max_steps",
    "settled",
    "watchdog_steps",
)
_PLOTTED = (
    ("R_est", "R_est"),
    ("messages", "messages sent"),
    ("retransmissions", "retransmissions"),
    ("final_error", "final error"),
    ("realized_cost", "realised cost"),
)


def _episode(task, seed: int, out_dir=None, *, fd: bool):
    from evtele.sim.episode import run_episode
    from evtele.transport.link import LinkSettings

    base = getattr(task, "link", None) or LinkSettings("timed")
    link = dataclasses.replace(base, seed=int(seed))
    return run_episode(task, seed, out_dir=out_dir, transport_options={"fd": fd}, link=link)


def robustness_episode(task, seed: int, out_dir=None):
    """One run on CAN FD, the link seeded with the run's seed."""
    return _episode(task, seed, out_dir, fd=True)


def robustness_episode_classic(task, seed: int, out_dir=None):
    """One run on classic CAN at 500 kbit/s, the link seeded with the run's seed."""
    return _episode(task, seed, out_dir, fd=False)


def _value(s: Mapping[str, Any], name: str) -> float:
    if name == "messages":
        return float(s["n_est"]) + float(s["n_ctrl"])
    if name == "settled":
        return float(s["settled_steps"]) / max(1.0, float(s["n_steps"]))
    return float(s[name])


def robustness_rows(summaries: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (loss, latency): n_runs, means and standard errors of :data:`METRICS`,
    the runs whose settled steps all held Fact 1, and the longest desync."""
    groups: dict[tuple[float, float], list[Mapping[str, Any]]] = {}
    for s in summaries:
        groups.setdefault((float(s["link_loss"]), float(s["link_latency_s"])), []).append(s)
    rows = []
    for (loss, lat), members in sorted(groups.items()):
        row: dict[str, Any] = {"loss": loss, "latency_s": lat, "n_runs": len(members)}
        for m in METRICS:
            a = np.array([_value(s, m) for s in members])
            row[f"{m}_mean"] = float(a.mean())
            row[f"{m}_se"] = float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else math.nan
        row["fact1_settled_ok"] = all(bool(s["fact1_settled_ok"]) for s in members)
        row["predictors_agree"] = all(bool(s["predictors_agree"]) for s in members)
        row["desync_unresolved"] = int(sum(int(s["desync_unresolved"]) for s in members))
        rows.append(row)
    return rows


def robustness_columns() -> list[str]:
    cols = ["loss", "latency_s", "n_runs"]
    for m in METRICS:
        cols += [f"{m}_mean", f"{m}_se"]
    return cols + ["fact1_settled_ok", "predictors_agree", "desync_unresolved"]


def plot_robustness(rows: Sequence[Mapping[str, Any]], png: str | Path) -> dict[str, Any]:
    """Draw the five panels; returns what was drawn (per panel, per latency: x and y)."""
    from evtele.experiments.figures import _pyplot, _save

    plt = _pyplot()
    lats = sorted({float(r["latency_s"]) for r in rows})
    fig, axes = plt.subplots(1, len(_PLOTTED), figsize=(4.0 * len(_PLOTTED), 3.4))
    drawn: dict[str, Any] = {}
    for ax, (metric, label) in zip(axes, _PLOTTED, strict=True):
        drawn[metric] = {}
        for lat in lats:
            pts = sorted((float(r["loss"]), r) for r in rows if float(r["latency_s"]) == lat)
            x = np.array([100.0 * p for p, _ in pts])
            y = np.array([float(r[f"{metric}_mean"]) for _, r in pts])
            e = np.array([float(r[f"{metric}_se"]) for _, r in pts])
            line = ax.errorbar(x, y, yerr=np.nan_to_num(e), marker="o", ms=3, capsize=2)
            line[0].set_label(f"{1000 * lat:g} ms")
            xs, ys = line[0].get_data()
            drawn[metric][lat] = (np.asarray(xs).tolist(), np.asarray(ys).tolist())
        ax.set_xlabel("frame loss, %")
        ax.set_title(label)
        if metric in ("final_error", "realized_cost", "retransmissions"):
            ax.set_yscale("symlog", linthresh=1e-3 if metric == "final_error" else 1.0)
    axes[0].legend(title="latency", fontsize=8)
    fig.suptitle("The paper scenario over a lossy CAN bus (mean ± SE)")
    fig.tight_layout()
    _save(fig, png)
    return drawn


def run_robustness(
    *,
    out_dir: str | Path,
    runs: int = 20,
    losses: Sequence[float] = LOSSES,
    latencies_s: Sequence[float] = LATENCIES_S,
    duration_s: float | None = None,
    classic: bool = False,
    jobs: int = 0,
    seed0: int = 0,
    progress: bool = True,
    scheduler: str | None = None,
    task=None,
):
    """Run (or complete) the grid; returns (sweep result, rows, csv path, png path)."""
    from evtele.experiments.reproduce import paper_task
    from evtele.experiments.sweep import run_sweep
    from evtele.experiments.tables import write_csv

    base = task if task is not None else paper_task()
    if duration_s is not None:
        base = base.with_overrides(duration_s=duration_s)
    axes = [
        ("link.model", ["timed"]),  # an axis of its own: each variant is built from the file
        ("link.loss", list(losses)),
        ("link.latency_s", list(latencies_s)),
    ]
    res = run_sweep(
        base,
        axes=axes,
        runs=runs,
        out_dir=out_dir,
        jobs=jobs,
        seed0=seed0,
        progress=progress,
        episode_fn=robustness_episode_classic if classic else robustness_episode,
        scheduler=scheduler,
    )
    rows = robustness_rows(res.summaries)
    out = Path(out_dir)
    csv_path = write_csv(out / "robustness.csv", rows, robustness_columns())
    png = out / "robustness.png"
    plot_robustness(rows, png)
    return res, rows, csv_path, png


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The grid as a Markdown table (means ± SE)."""

    def pm(r: Mapping[str, Any], m: str, fmt: str) -> str:
        se = r[f"{m}_se"]
        se_text = "" if not np.isfinite(se) else f" ± {format(se, fmt)}"
        return f"{format(r[f'{m}_mean'], fmt)}{se_text}"

    head = (
        "| loss | latency | runs | R_est | messages | retransmissions | final error "
        "| realised cost | settled | longest desync | Fact 1 settled |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        lines.append(
            f"| {100 * r['loss']:g} % | {1000 * r['latency_s']:g} ms | {r['n_runs']} "
            f"| {pm(r, 'R_est', '.3f')} | {pm(r, 'messages', '.0f')} "
            f"| {pm(r, 'retransmissions', '.0f')} | {pm(r, 'final_error', '.3g')} "
            f"| {pm(r, 'realized_cost', '.3g')} | {pm(r, 'settled', '.2f')} "
            f"| {r['desync_max_steps_mean']:.0f} | {'yes' if r['fact1_settled_ok'] else 'NO'} |"
        )
    return head + "\n".join(lines) + "\n"
