"""The replay page renders the robot in a real browser (headless Chromium).

The page is served by a plain static file server on 127.0.0.1 -- no evtele
and no meshcat process -- and rendered with WebGL on SwiftShader. A
screenshot passes only if, compared with the same page with the scene hidden
(background, grid, axes and legend only), it shows the arm's two links, the
violet ghost and the teal trail; an empty meshcat scene must fail the same
check. The screenshot stays next to the HTML as ``replay.png``.

Without Chromium the tests skip, saying so; with ``CI=true`` they fail.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np
import pytest
from viz_fixtures import (
    OUT_DIR,
    arm_episode_dir,
    arm_replay_html,
    chromium_screenshot,
    find_chromium,
    serve_directory,
    shows_arm_scene,
    write_synthetic_episode,
)

from evtele.viz import load_episode

IN_CI = os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")
SIZE = (1280, 800)


@pytest.fixture(scope="module")
def chromium() -> str:
    path = find_chromium()
    if path is None:
        msg = (
            "headless Chromium not found (looked for chromium, chromium-browser, google-chrome "
            "and $EVTELE_CHROMIUM); install it with 'apt-get install chromium' to run the "
            "browser test"
        )
        if IN_CI:
            pytest.fail("CI=true: " + msg)
        pytest.skip(msg)
    return path


def view_time_s() -> float:
    """A time where the ghost stands apart from the robot and the trail is long."""
    from evtele.robot import load_robot

    ep = load_episode(arm_episode_dir())
    robot = load_robot(ep.robot_name or "two_link_arm")
    K = ep.n_steps
    ks = np.arange(K // 4, K)
    nq = robot.nq
    gap = [
        np.linalg.norm(robot.ee_position(ep.x_check[k, :nq]) - robot.ee_position(ep.x_true[k, :nq]))
        for k in ks
    ]
    return float(ks[int(np.argmax(gap))] * ep.ts_s)


@pytest.fixture(scope="module")
def shots(chromium: str, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Screenshots of the arm replay and of the same page with its scene hidden."""
    profile = tmp_path_factory.mktemp("chromium-profile")
    html = arm_replay_html()
    t = view_time_s()
    with serve_directory(html.parent) as base:
        shot = chromium_screenshot(
            chromium,
            f"{base}/{html.name}#t={t:.2f}",
            html.parent / "replay.png",
            profile_dir=profile,
            size=SIZE,
        )
        ref = chromium_screenshot(
            chromium,
            f"{base}/{html.name}#t={t:.2f}&hide=1",
            html.parent / "replay_reference.png",
            profile_dir=profile,
            size=SIZE,
        )
    return {"replay": shot, "reference": ref}


def _empty_scene_page(out: Path) -> Path:
    """meshcat's static page of an empty scene: background, grid and axes only."""
    from evtele.viz._server import MeshcatServer

    out.mkdir(parents=True, exist_ok=True)
    with MeshcatServer() as server:
        page = server.visualizer.static_html()
    path = out / "empty.html"
    path.write_text(page, encoding="utf-8")
    return path


def test_replay_page_shows_arm_ghost_and_trail(shots: dict[str, Path]) -> None:
    ok, counts = shows_arm_scene(shots["replay"], shots["reference"])
    assert ok, f"the replay screenshot {shots['replay']} lacks part of the scene: {counts}"


def test_checker_rejects_a_page_with_only_background_and_grid(
    chromium: str, shots: dict[str, Path], tmp_path: Path
) -> None:
    # the replay page with its scene hidden ...
    ok, counts = shows_arm_scene(shots["reference"], shots["reference"])
    assert not ok, counts
    # ... and meshcat's own empty scene, with its default camera
    empty = _empty_scene_page(OUT_DIR / "empty")
    with serve_directory(empty.parent) as base:
        png = chromium_screenshot(
            chromium,
            f"{base}/{empty.name}",
            empty.parent / "empty.png",
            profile_dir=tmp_path / "profile",
            size=SIZE,
        )
    ok, counts = shows_arm_scene(png, shots["reference"])
    assert not ok, f"an empty scene passed the check: {counts}"
    assert max(counts.values()) < 100, counts


def test_live_viewer_page_shows_the_arm(chromium: str, tmp_path: Path) -> None:
    from evtele.viz import LiveViewer

    ep = load_episode(write_synthetic_episode(tmp_path / "ep", n_steps=400, replan_every=100))
    empty = _empty_scene_page(tmp_path / "empty")
    with serve_directory(empty.parent) as base:
        ref = chromium_screenshot(
            chromium,
            f"{base}/{empty.name}",
            tmp_path / "empty.png",
            profile_dir=tmp_path / "profile",
            size=SIZE,
        )
    viewer = LiveViewer("two_link_arm", ep.x_goal, max_fps=None)
    with contextlib.closing(viewer):
        ctrl = set(ep.policy_steps.tolist())
        for k in range(ep.n_steps):
            viewer.update(
                k, ep.x_true[k], ep.x_hat[k], ep.x_check[k], bool(ep.gamma_est[k]), k in ctrl
            )
        assert viewer.url.startswith("http://127.0.0.1:")
        png = chromium_screenshot(
            chromium,
            viewer.url,
            OUT_DIR / "live.png",
            profile_dir=tmp_path / "profile",
            size=SIZE,
        )
    ok, counts = shows_arm_scene(png, ref)
    assert ok, f"the live viewer screenshot {png} lacks part of the scene: {counts}"
