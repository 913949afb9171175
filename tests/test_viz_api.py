"""evtele.viz: no heavy imports at import time, and clear errors on bad folders."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from viz_fixtures import write_synthetic_episode

import evtele.viz as viz
from evtele.errors import EvteleError
from evtele.viz import EpisodeFileError, load_episode

HEAVY = ("meshcat", "matplotlib", "pinocchio.visualize", "PIL", "zmq", "tornado")


def test_importing_evtele_viz_loads_no_viewer_or_plotting_library() -> None:
    code = (
        "import sys, evtele, evtele.viz\n"
        f"heavy = [m for m in sys.modules if m.split('.')[0] in {HEAVY!r} "
        "or m == 'pinocchio.visualize']\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == ""


def test_public_names_resolve() -> None:
    for name in viz.__all__:
        assert getattr(viz, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        viz.nope  # noqa: B018


def test_missing_folder_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(EpisodeFileError, match="episode.npz' does not exist"):
        load_episode(tmp_path / "nowhere")
    assert issubclass(EpisodeFileError, EvteleError)


def test_missing_and_misshapen_arrays_are_named(tmp_path: Path) -> None:
    d = write_synthetic_episode(tmp_path / "ep", n_steps=30, replan_every=10)
    with np.load(d / "episode.npz") as z:
        arrays = dict(z)
    del arrays["x_check"]
    np.savez(d / "episode.npz", **arrays)
    with pytest.raises(EpisodeFileError, match=r"lacks the arrays \['x_check'\]"):
        load_episode(d)
    arrays["x_check"] = np.zeros((29, 4))
    np.savez(d / "episode.npz", **arrays)
    with pytest.raises(
        EpisodeFileError, match=r"'x_check' has shape \(29, 4\), expected \(30, 4\)"
    ):
        load_episode(d)


def test_summary_gives_robot_and_thresholds(tmp_path: Path) -> None:
    d = write_synthetic_episode(tmp_path / "ep", n_steps=30, replan_every=10)
    ep = load_episode(d)
    assert ep.robot_name == "two_link_arm"
    assert ep.delta_est == 10.0 and ep.delta_ctrl == 1e-6
    np.testing.assert_array_equal(ep.policy_steps, ep.ctrl_steps[ep.gamma_ctrl == 1])
    (d / "summary.json").write_text("{not json")
    with pytest.raises(EpisodeFileError, match="summary.json' is not valid JSON"):
        load_episode(d)
    (d / "summary.json").unlink()
    ep = load_episode(d)  # the plot still works without summary.json ...
    assert ep.robot_name is None and ep.delta_est is None
    from evtele.viz import write_replay_html

    with pytest.raises(EpisodeFileError, match="names no robot; pass robot="):
        write_replay_html(d, tmp_path / "r.html")  # ... the replay needs the robot
    (d / "summary.json").write_text(json.dumps({"robot": "ur5"}))
    with pytest.raises(EpisodeFileError, match="nx=4 but robot 'ur5' has nx=12"):
        write_replay_html(d, tmp_path / "r.html")


def test_robot_without_visual_geometry_is_refused(tmp_path: Path) -> None:
    from evtele.robot import RobotModel, load_robot
    from evtele.viz import VizError, write_replay_html

    arm = load_robot("two_link_arm")
    bare = RobotModel(name="bare_arm", model=arm.model, visual_model=None, ee_frame="ee")
    d = write_synthetic_episode(tmp_path / "ep", n_steps=20, replan_every=10)
    with pytest.raises(VizError, match="'bare_arm' has no visual geometry"):
        write_replay_html(d, tmp_path / "r.html", robot=bare)
    assert not (tmp_path / "r.html").exists()
