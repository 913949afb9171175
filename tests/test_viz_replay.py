"""The HTML replay: one self-contained file, one keyframe per (decimated) step."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from viz_fixtures import (
    OUT_DIR,
    arm_episode_dir,
    arm_replay_html,
    decode_static_html,
    external_references,
    write_synthetic_episode,
)

from evtele.viz import load_episode
from evtele.viz.replay import MAX_AUTO_FRAMES, replay_steps, resolve_decimation

REPO = Path(__file__).resolve().parent.parent
MAX_HTML_BYTES = 10 * 1024 * 1024


def _animation(commands: list[dict]) -> dict[str, dict]:
    """Animation clips by path, from the page's single set_animation command."""
    anims = [c for c in commands if c["type"] == "set_animation"]
    assert len(anims) == 1, f"expected one set_animation command, got {len(anims)}"
    return {a["path"]: a["clip"] for a in anims[0]["animations"]}


def _track(clip: dict, name: str) -> dict:
    for t in clip["tracks"]:
        if t["name"] == "." + name:
            return t
    raise AssertionError(f"clip has no track {name!r}: {[t['name'] for t in clip['tracks']]}")


def test_arm_episode_html_is_one_small_self_contained_file() -> None:
    html = arm_replay_html()
    size = html.stat().st_size
    assert size <= MAX_HTML_BYTES, f"{html} is {size / 1e6:.1f} MB > 10 MiB"
    page = html.read_text(encoding="utf-8")
    assert external_references(page) == []
    # the viewer's JavaScript is inlined, not loaded
    assert "MeshCat" in page and "new MeshCat.Viewer" in page
    assert not re.search(r"<script[^>]*\ssrc\s*=", page)


def test_arm_animation_has_one_keyframe_per_logged_step() -> None:
    ep = load_episode(arm_episode_dir())
    assert ep.n_steps == 2000 and ep.n_steps <= MAX_AUTO_FRAMES
    steps = replay_steps(ep.n_steps)  # "auto": every step up to MAX_AUTO_FRAMES
    np.testing.assert_array_equal(steps, np.arange(ep.n_steps))
    clips = _animation(decode_static_html(arm_replay_html().read_text(encoding="utf-8")))
    moving = {p: c for p, c in clips.items() if "/evtele/robot/visuals/" in p}
    ghost = {p: c for p, c in clips.items() if "/evtele/ghost/visuals/" in p}
    # the arm: link1 (2 geometries), link2 (2), ee (1) move; the base does not
    assert len(moving) == len(ghost) == 5
    for clip in [*moving.values(), *ghost.values()]:
        assert clip["fps"] == pytest.approx(1.0 / ep.ts_s)
        for name in ("position", "quaternion"):
            times = [key["time"] for key in _track(clip, name)["keys"]]
            assert times == steps.tolist()
    # one keyframe's pose is the logged state: end-effector at x_true[k]
    from evtele.robot import load_robot

    robot = load_robot("two_link_arm")
    ee_clip = next(c for p, c in moving.items() if p.endswith("/ee_0"))
    k = 1234
    pos = _track(ee_clip, "position")["keys"][k]["value"]
    np.testing.assert_allclose(pos, robot.ee_position(ep.x_true[k, :2]), atol=1e-9)
    # estimate cue: lit at exactly the steps an estimate was sent
    halo = next(c for p, c in clips.items() if p.endswith("/evtele/est_halo"))
    vis = _track(halo, "visible")["keys"]
    on = {key["time"] for key in vis if key["value"]}
    assert on and on <= set(ep.est_steps.tolist())
    assert ep.est_steps[0] in on
    # policy cue and trail marks at the policy steps
    ring = next(c for p, c in clips.items() if p.endswith("/evtele/policy_ring"))
    on_ring = {key["time"] for key in _track(ring, "visible")["keys"] if key["value"]}
    assert on_ring <= set(ep.policy_steps.tolist()) and on_ring
    marks = [p for p in clips if "/evtele/trail/p" in p]
    assert len(marks) == int((ep.policy_steps > 0).sum())


@pytest.mark.parametrize("decimation", [3, 7])
def test_decimated_animation_has_documented_frames(tmp_path: Path, decimation: int) -> None:
    K = 100
    ep_dir = write_synthetic_episode(tmp_path, n_steps=K, replan_every=25)
    from evtele.viz import write_replay_html

    html = write_replay_html(ep_dir, tmp_path / "r.html", decimation=decimation)
    clips = _animation(decode_static_html(html.read_text(encoding="utf-8")))
    clip = next(c for p, c in clips.items() if p.endswith("/evtele/robot/visuals/ee_0"))
    times = [key["time"] for key in _track(clip, "position")["keys"]]
    assert len(times) == math.ceil(K / decimation)
    assert times == list(range(0, K, decimation))
    # events are keyed at their exact step whatever the decimation
    ep = load_episode(ep_dir)
    halo = next(c for p, c in clips.items() if p.endswith("/evtele/est_halo"))
    on = [key["time"] for key in _track(halo, "visible")["keys"] if key["value"]]
    if ep.est_steps.size:
        assert on[0] == ep.est_steps[0]


def test_auto_decimation_caps_the_number_of_keyframes() -> None:
    assert resolve_decimation(2000) == 1
    assert resolve_decimation(MAX_AUTO_FRAMES + 1) == 2
    assert len(replay_steps(10_000)) <= MAX_AUTO_FRAMES
    with pytest.raises(ValueError, match="must be >= 1"):
        resolve_decimation(100, 0)
    with pytest.raises(ValueError, match="positive integer or 'auto'"):
        resolve_decimation(100, "often")


def test_example_script_writes_replay_and_plot(tmp_path: Path) -> None:
    ep_dir = write_synthetic_episode(tmp_path / "ep", n_steps=150, replan_every=50)
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "examples" / "replay_episode.py"),
            str(ep_dir),
            "--decimation",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert (ep_dir / "replay.html").stat().st_size > 0
    assert (ep_dir / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "replay:" in proc.stdout and "plot:" in proc.stdout


@pytest.mark.parametrize("robot_name", ["ur5", "panda"])
def test_mesh_robot_scene_builds_and_embeds_its_meshes(robot_name: str) -> None:
    out = OUT_DIR / robot_name
    ep_dir = write_synthetic_episode(out, robot_name, n_steps=40, replan_every=20)
    from evtele.robot import load_robot
    from evtele.viz import write_replay_html

    robot = load_robot(robot_name)
    html = write_replay_html(ep_dir, out / "replay.html")
    page = html.read_text(encoding="utf-8")
    assert external_references(page) == []
    cmds = decode_static_html(page)
    objects = [c for c in cmds if c["type"] == "set_object"]

    def mesh_formats(prefix: str) -> list[str]:
        found = []
        for c in objects:
            if c["path"].startswith(prefix):
                obj = c["object"]
                found += [obj["object"].get("format")] if obj["object"].get("format") else []
                found += [g["format"] for g in obj.get("geometries", []) if "format" in g]
        return found

    n = robot.visual_model.ngeoms
    # the true robot keeps the meshes' own materials; the ghost gets its tint
    assert mesh_formats("/meshcat/evtele/robot/visuals/") == ["dae"] * n
    assert mesh_formats("/meshcat/evtele/ghost/visuals/") == ["dae"] * n
    ghost_materials = [
        m
        for c in objects
        if c["path"].startswith("/meshcat/evtele/ghost/visuals/")
        for m in c["object"]["materials"]
    ]
    assert len(ghost_materials) == n
    assert all(m["transparent"] and m["opacity"] < 1 for m in ghost_materials)
    clips = _animation(cmds)
    moving = [p for p in clips if "/evtele/robot/visuals/" in p]
    assert len(moving) == sum(g.parentJoint != 0 for g in robot.visual_model.geometryObjects)
