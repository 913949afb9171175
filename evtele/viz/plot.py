"""The episode plot of the paper's Fig. 5 (``evtele plot DIR``).

Six stacked panels share the time axis, top to bottom:

1. joint angles ``q_i`` (joint 1 black, joint 2 grey, further joints in
   other shades);
2. input torques ``u_i``, same colours;
3. the estimation trigger signal ``d_est_trigger`` (black) and the threshold
   ``delta_est`` (red), eq. (12);
4. the estimation triggers ``gamma_est`` as stems;
5. the control trigger signal ``d_ctrl_trigger`` at the decision steps (black
   dots) and the threshold ``delta_ctrl`` (red), eq. (16)-(17);
6. the control triggers ``gamma_ctrl`` as stems.

A trigger-signal panel switches to a log axis when its positive values span
more than three decades (the cost differences of (17) usually do). Rendering
uses matplotlib's Agg canvas directly; pyplot is never imported.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from evtele.viz.episode_log import EpisodeLog, load_episode

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_episode", "episode_figure", "PANEL_TITLES"]

#: y labels of the six panels, top to bottom
PANEL_TITLES = (
    "q [rad]",
    "u [N m]",
    "d_est trigger",
    "γ_est",
    "d_ctrl trigger",
    "γ_ctrl",
)
THRESHOLD_COLOR = "red"


def _joint_colors(n: int) -> list[str | tuple[float, float, float]]:
    # the paper: joint 1 black, joint 2 grey; more joints get more shades
    colors: list[str | tuple[float, float, float]] = ["black", "0.55"]
    if n <= 2:
        return colors[:n]
    return [(float(g), float(g), float(g)) for g in np.linspace(0.0, 0.7, n)]


def _signal_panel(
    ax: Axes, t: np.ndarray, d: np.ndarray, delta: float | None, *, marker: str | None
) -> None:
    finite = np.isfinite(d)
    style: dict[str, Any] = {"color": "black", "lw": 0.9}
    if marker:
        ax.plot(t[finite], d[finite], marker=marker, ms=3.5, ls="-", **style)
    else:
        ax.plot(t[finite], d[finite], **style)
    if delta is not None:
        ax.axhline(delta, color=THRESHOLD_COLOR, lw=1.2, label=f"δ = {delta:g}")
        ax.legend(loc="upper right", fontsize=7, frameon=False)
    pos = d[finite & (d > 0)]
    if delta is not None and delta > 0:
        pos = np.append(pos, delta)
    if pos.size >= 2 and pos.max() / pos.min() > 1e3:
        ax.set_yscale("log")
    # signals the plot cannot show (inf: "always send", e.g. the first policy)
    inf = np.isposinf(d)
    if inf.any():
        ymax = ax.get_ylim()[1]
        ax.plot(t[inf], np.full(inf.sum(), ymax), ls="none", marker="^", ms=4, color="black")


def _stem_panel(ax: Axes, t: np.ndarray, gamma: np.ndarray) -> None:
    on = np.flatnonzero(gamma)
    ax.vlines(t[on], 0.0, 1.0, color="black", lw=0.8)
    ax.plot(t[on], np.ones(on.size), ls="none", marker="o", ms=2.5, color="black")
    ax.set_ylim(-0.05, 1.25)
    ax.set_yticks([0, 1])


def episode_figure(log: EpisodeLog) -> Figure:
    """The Fig. 5 layout for ``log`` as a matplotlib Figure (not drawn yet)."""
    from matplotlib.figure import Figure

    K, nq = log.n_steps, log.nx // 2
    t = log.t
    fig = Figure(figsize=(7.0, 9.0), layout="constrained")
    axes = fig.subplots(6, 1, sharex=True, height_ratios=[1.4, 1.4, 1.2, 0.6, 1.2, 0.6])
    colors = _joint_colors(nq)
    for i in range(nq):
        axes[0].plot(t, log.x_true[:K, i], color=colors[i], lw=1.0, label=f"q{i + 1}")
    nu = log.u.shape[1]
    for i in range(nu):
        axes[1].plot(t, log.u[:, i], color=_joint_colors(nu)[i], lw=0.9, label=f"u{i + 1}")
    for ax in axes[:2]:
        ax.legend(loc="upper right", fontsize=7, frameon=False, ncol=min(nq, 7))
    _signal_panel(axes[2], t, log.d_est_trigger, log.delta_est, marker=None)
    _stem_panel(axes[3], t, log.gamma_est)
    t_ctrl = log.ctrl_steps * log.ts_s
    _signal_panel(axes[4], t_ctrl, log.d_ctrl_trigger, log.delta_ctrl, marker="o")
    _stem_panel(axes[5], t_ctrl, log.gamma_ctrl)
    for ax, label in zip(axes, PANEL_TITLES, strict=True):
        ax.set_ylabel(label, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, lw=0.3, alpha=0.5)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(0.0, K * log.ts_s)
    robot = log.robot_name or "robot"
    fig.suptitle(
        f"{robot}: {int(log.gamma_est.sum())} estimates, "
        f"{int(log.gamma_ctrl.sum())} policies sent in {K} steps",
        fontsize=9,
    )
    return fig


def plot_episode(episode_dir: str | Path, png_path: str | Path, *, dpi: int = 150) -> Path:
    """Write the Fig. 5-style plot of the episode in ``episode_dir`` as a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = episode_figure(load_episode(episode_dir))
    FigureCanvasAgg(fig)  # the Agg canvas: no display, no pyplot state
    out = Path(png_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, format="png")
    return out
