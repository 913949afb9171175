"""Figures 5-8 of the paper's Sec. IV as PNG files.

Every function takes the numbers to plot (the same that go to the figure's CSV
file), draws them, and returns what was actually drawn, read back from the
matplotlib artists, so a test can check that the figure shows the CSV.

matplotlib is imported inside the functions, with the Agg backend: importing
this module has no side effects and needs no display.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "fig5_plotter",
    "plot_fig5",
    "plot_fig5_fallback",
    "plot_fig6",
    "plot_fig7",
    "plot_fig8",
    "plot_tradeoff",
]

_DPI = 110
_BLACK, _GREY, _RED = "black", "0.55", "tab:red"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, png: str | Path) -> Path:
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(f".{png.name}.tmp.png")
    fig.savefig(tmp, dpi=_DPI)
    tmp.replace(png)
    return png


def _shade(ax, windows: Sequence[tuple[float, float]]) -> None:
    for a, b in windows:
        ax.axvspan(a, b, color="0.92", zorder=0, lw=0)


def plot_fig6(
    t_est_s: np.ndarray,
    rate_est: np.ndarray,
    t_ctrl_s: np.ndarray,
    rate_ctrl: np.ndarray,
    png: str | Path,
    *,
    runs: int,
    bin_s: float,
    noise_windows: Sequence[tuple[float, float]] = (),
    title: str = "",
) -> dict[str, np.ndarray]:
    """Fig. 6: gamma_est and gamma_ctrl averaged over ``runs`` runs.

    ``rate_est`` is the estimation trigger averaged over runs and over time bins
    of ``bin_s`` seconds (centres ``t_est_s``); ``rate_ctrl`` the control
    trigger averaged over runs at each decision time ``t_ctrl_s``. The
    high-noise windows are shaded.
    """
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.0, 4.2), sharex=True)
    for ax in (a1, a2):
        _shade(ax, noise_windows)
    (l_est,) = a1.plot(
        np.asarray(t_est_s, float),
        np.asarray(rate_est, float),
        color=_BLACK,
        lw=1.0,
        drawstyle="steps-mid",
    )
    a1.set_ylabel(r"$\gamma^{est}$" + f"\n(mean, {bin_s:g} s bins)")
    a1.set_ylim(bottom=0)
    t_c, r_c = np.asarray(t_ctrl_s, float), np.asarray(rate_ctrl, float)
    a2.vlines(t_c, 0, r_c, color=_BLACK, lw=1.0)
    (l_ctrl,) = a2.plot(t_c, r_c, "o", color=_BLACK, ms=4)
    a2.set_ylabel(r"$\gamma^{ctrl}$" + "\n(mean)")
    a2.set_ylim(0, 1.05)
    a2.set_xlabel("time t [s]")
    a1.set_title(title or f"Fig. 6: communication decisions averaged over {runs} runs", fontsize=10)
    fig.tight_layout()
    _save(fig, png)
    plt.close(fig)
    return {
        "t_est_s": np.asarray(l_est.get_xdata(), float),
        "rate_est": np.asarray(l_est.get_ydata(), float),
        "t_ctrl_s": np.asarray(l_ctrl.get_xdata(), float),
        "rate_ctrl": np.asarray(l_ctrl.get_ydata(), float),
    }


def plot_tradeoff(
    delta: np.ndarray,
    R: np.ndarray,
    P: np.ndarray,
    P_se: np.ndarray,
    png: str | Path,
    *,
    which: str,
    title: str,
) -> dict[str, np.ndarray]:
    """Average error P versus average communication rate R, one point per threshold.

    Black: the measured (R, P) with standard-error bars; red: the guaranteed
    bound P <= delta (Facts 1, 2) at the same R, each square labelled with its
    delta. The P axis is logarithmic (the points span several decades below
    their bounds); delta = 0 (periodic, P = 0) is drawn on the bottom edge.
    ``which`` is ``"est"`` or ``"ctrl"`` (axis labels).
    """
    plt = _pyplot()
    delta, R, P = (np.asarray(a, float) for a in (delta, R, P))
    P_se = np.nan_to_num(np.asarray(P_se, float))
    fig, ax = plt.subplots(figsize=(6.0, 4.2))
    ax.set_yscale("log", nonpositive="clip")
    (l_bound,) = ax.plot(
        R, delta, "s--", color=_RED, ms=4, lw=0.8, label=rf"bound $\delta^{{{which}}}$"
    )
    ax.errorbar(R, P, yerr=P_se, fmt="none", ecolor=_BLACK, elinewidth=0.8, capsize=2)
    (l_meas,) = ax.plot(
        R,
        P,
        "o-",
        color=_BLACK,
        ms=4,
        lw=1.0,
        label=rf"$\mathcal{{P}}^{{{which}}}$ (mean $\pm$ s.e. over runs)",
    )
    positive = np.concatenate([P[P > 0], delta[delta > 0]])
    lo = positive.min() / 4 if positive.size else 1e-3
    hi = positive.max() * 3 if positive.size else 1.0
    ax.set_ylim(lo, hi)
    for d, r, p in zip(delta, R, P, strict=True):
        if d > 0:
            ax.annotate(
                rf"$\delta$ = {d:g}", (r, d), textcoords="offset points", xytext=(5, 2),
                fontsize=7, color=_RED,
            )  # fmt: skip
        if p <= 0:  # a log axis cannot show P = 0: mark it on the bottom edge
            ax.plot([r], [lo], "v", color=_BLACK, ms=5, clip_on=False)
            text = rf"P = 0 ($\delta$ = {d:g})"
            ax.annotate(text, (r, lo), textcoords="offset points", xytext=(-4, 5), ha="right",
                        fontsize=7)  # fmt: skip
    ax.set_xlabel(rf"$\mathcal{{R}}^{{{which}}}$ (average communication rate)")
    ax.set_ylabel(
        rf"$\mathcal{{P}}^{{{which}}}$ (average "
        + ("estimation error)" if which == "est" else "control cost difference)")
    )
    ax.set_xlim(-0.02, 1.1)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(True, which="major", lw=0.3, color="0.85")
    fig.tight_layout()
    _save(fig, png)
    plt.close(fig)
    return {
        "R": np.asarray(l_meas.get_xdata(), float),
        "P": np.asarray(l_meas.get_ydata(), float),
        "bound_R": np.asarray(l_bound.get_xdata(), float),
        "bound": np.asarray(l_bound.get_ydata(), float),
    }


def plot_fig7(
    delta_est, R_est, P_est, P_est_se, png, *, runs: int, delta_ctrl: float
) -> dict[str, np.ndarray]:
    """Fig. 7: P_est versus R_est for fixed delta_ctrl, bound delta_est in red."""
    title = (
        rf"Fig. 7: $\delta^{{ctrl}}$ = {delta_ctrl:g}, varying $\delta^{{est}}$ "
        f"({runs} runs per point)"
    )
    return plot_tradeoff(delta_est, R_est, P_est, P_est_se, png, which="est", title=title)


def plot_fig8(
    delta_ctrl, R_ctrl, P_ctrl, P_ctrl_se, png, *, runs: int, delta_est: float
) -> dict[str, np.ndarray]:
    """Fig. 8: P_ctrl versus R_ctrl for fixed delta_est, bound delta_ctrl in red."""
    title = (
        rf"Fig. 8: $\delta^{{est}}$ = {delta_est:g}, varying $\delta^{{ctrl}}$ "
        f"({runs} runs per point)"
    )
    return plot_tradeoff(delta_ctrl, R_ctrl, P_ctrl, P_ctrl_se, png, which="ctrl", title=title)


def fig5_plotter():
    """``evtele.viz.plot_episode`` (the layout ``evtele plot`` draws) if it exists,
    else :func:`plot_fig5_fallback` (the same six panels)."""
    try:
        from evtele.viz import plot_episode  # type: ignore[attr-defined]
    except ImportError:
        return plot_fig5_fallback
    return plot_episode


def plot_fig5(episode_dir: str | Path, png: str | Path, plotter=None) -> Path:
    """Fig. 5 from an episode folder (``plotter`` as returned by :func:`fig5_plotter`)."""
    plotter = plotter or fig5_plotter()
    return Path(plotter(Path(episode_dir), Path(png)))


def plot_fig5_fallback(episode_dir: str | Path, png: str | Path) -> Path:
    """Fig. 5, six panels: angles; torques; d_est and delta_est; gamma_est; d_ctrl and
    delta_ctrl at the decision steps; gamma_ctrl."""
    import json

    plt = _pyplot()
    d = Path(episode_dir)
    a = np.load(d / "episode.npz")
    s: dict[str, Any] = json.loads((d / "summary.json").read_text())
    t = a["t"]
    ts = float(a["ts_s"])
    tc = a["ctrl_steps"] * ts
    fig, ax = plt.subplots(6, 1, figsize=(7.0, 9.0), sharex=True)
    nq = a["u"].shape[1]
    for j in range(nq):
        c = _BLACK if j == 0 else _GREY
        ax[0].plot(t, a["x_true"][:-1, j], color=c, lw=1.0, label=f"$q_{j + 1}$")
        ax[1].plot(t, a["u"][:, j], color=c, lw=1.0, label=f"$u_{j + 1}$")
    ax[0].set_ylabel("angle [rad]")
    ax[1].set_ylabel("torque [Nm]")
    ax[0].legend(fontsize=7, loc="right")
    ax[1].legend(fontsize=7, loc="right")
    ax[2].plot(t, a["d_est_trigger"], color=_BLACK, lw=0.8)
    ax[2].axhline(s["delta_est"], color=_RED, lw=1.0)
    ax[2].set_ylabel(r"$d^{est}$")
    ax[3].vlines(t[a["gamma_est"] == 1], 0, 1, color=_BLACK, lw=0.6)
    ax[3].set_ylabel(r"$\gamma^{est}$")
    ax[3].set_ylim(0, 1.1)
    dct = np.asarray(a["d_ctrl_trigger"], float)
    fin = np.isfinite(dct)
    ax[4].plot(tc[fin], np.maximum(dct[fin], 1e-12), "o", color=_BLACK, ms=3)
    ax[4].axhline(max(s["delta_ctrl"], 1e-12), color=_RED, lw=1.0)
    ax[4].set_yscale("log")
    ax[4].set_ylabel(r"$d^{ctrl}$")
    ax[5].vlines(tc[a["gamma_ctrl"] == 1], 0, 1, color=_BLACK, lw=1.0)
    ax[5].plot(
        tc[a["gamma_ctrl"] == 1], np.ones(int(a["gamma_ctrl"].sum())), "o", color=_BLACK, ms=3
    )
    ax[5].set_ylabel(r"$\gamma^{ctrl}$")
    ax[5].set_ylim(0, 1.1)
    ax[5].set_xlabel("time t [s]")
    ax[0].set_title(
        f"Fig. 5: example run (seed {s.get('seed')}, "
        rf"$\delta^{{est}}$ = {s['delta_est']:g}, $\delta^{{ctrl}}$ = {s['delta_ctrl']:g})",
        fontsize=10,
    )
    fig.tight_layout()
    out = _save(fig, png)
    plt.close(fig)
    return out
