"""The Fig. 5 plot: six panels on one time axis, thresholds in red, PNG out."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from matplotlib.colors import to_rgba
from viz_fixtures import OUT_DIR, arm_episode_dir, write_synthetic_episode

from evtele.viz import load_episode, plot_episode
from evtele.viz.plot import PANEL_TITLES, episode_figure


def _red_hlines(ax) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    for line in ax.get_lines():
        y = np.asarray(line.get_ydata(), dtype=float)
        if to_rgba(line.get_color()) == to_rgba("red") and y.size and np.all(y == y[0]):
            out.append(float(y[0]))
    return out


def test_figure_has_the_six_panels_of_fig5() -> None:
    ep = load_episode(arm_episode_dir())
    fig = episode_figure(ep)
    axes = fig.axes
    assert [ax.get_ylabel() for ax in axes] == list(PANEL_TITLES)
    # one shared time axis, covering the episode
    shared = axes[0].get_shared_x_axes()
    assert all(shared.joined(axes[0], ax) for ax in axes[1:])
    assert axes[-1].get_xlim() == (0.0, ep.n_steps * ep.ts_s)
    assert axes[-1].get_xlabel() == "time [s]"
    # joint angles and torques: one line per joint, joint 1 black, joint 2 grey
    q_lines = axes[0].get_lines()
    assert len(q_lines) == 2
    assert to_rgba(q_lines[0].get_color()) == to_rgba("black")
    np.testing.assert_array_equal(q_lines[0].get_ydata(), ep.x_true[:-1, 0])
    assert len(axes[1].get_lines()) == ep.u.shape[1]
    # thresholds in red at delta_est and delta_ctrl
    assert _red_hlines(axes[2]) == [ep.delta_est]
    assert _red_hlines(axes[4]) == [ep.delta_ctrl]
    # d_ctrl_trigger is drawn at the decision steps only
    black = [ln for ln in axes[4].get_lines() if to_rgba(ln.get_color()) == to_rgba("black")]
    finite = np.isfinite(ep.d_ctrl_trigger)
    np.testing.assert_allclose(black[0].get_xdata(), ep.ctrl_steps[finite] * ep.ts_s)
    # stems: one per event
    est_stems = axes[3].collections[0].get_segments()
    assert len(est_stems) == int(ep.gamma_est.sum())
    ctrl_stems = axes[5].collections[0].get_segments()
    assert len(ctrl_stems) == int(ep.gamma_ctrl.sum())
    assert sorted(s[0][0] for s in ctrl_stems) == sorted(ep.policy_steps * ep.ts_s)


def test_plot_episode_writes_png_without_pyplot(tmp_path: Path) -> None:
    had_pyplot = "matplotlib.pyplot" in sys.modules
    png = plot_episode(arm_episode_dir(), OUT_DIR / "arm" / "plot.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    w, h = Image.open(png).size
    assert h > w > 600  # the tall, six-panel layout
    if not had_pyplot:
        assert "matplotlib.pyplot" not in sys.modules
    # more than two joints: one shade per joint
    ep_dir = write_synthetic_episode(tmp_path / "ur5", "ur5", n_steps=50, replan_every=10)
    fig = episode_figure(load_episode(ep_dir))
    assert len(fig.axes[0].get_lines()) == 6
