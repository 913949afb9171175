"""Self-contained HTML replay of an episode (``evtele replay DIR [--html FILE]``).

The scene of :mod:`evtele.viz.scene` is built in a localhost-only meshcat
server, the episode becomes one meshcat :class:`~meshcat.animation.Animation`,
and :meth:`meshcat.Visualizer.static_html` exports everything -- the viewer's
JavaScript, the meshes and the animation, as base64 msgpack commands -- into a
single file. Opening it needs only a browser (or any static file server): no
evtele, no meshcat process, no external URL.

Animation timing: a keyframe's time is its step index ``k`` and each clip
plays at ``1 / ts_s`` frames per second, so the replay runs in real time and
keyframe ``k`` shows the state logged at step ``k``. The robot, ghost and
estimate have a keyframe at the steps ``0, d, 2d, ... < K`` (see
:func:`replay_steps`); events (gamma_est, gamma_ctrl) are keyed at their exact
steps whatever the decimation ``d``.

Extras in the page: a legend (bottom left), and a URL fragment ``#t=SECONDS``
that opens the replay paused at that time (``#t=12.5``); ``&hide=1`` hides the
evtele scene (background and grid only, used as the reference image by the
browser test).
"""

from __future__ import annotations

import html as html_lib
import logging
import math
from pathlib import Path

import numpy as np

from evtele.robot import RobotModel, load_robot
from evtele.viz.episode_log import EpisodeLog, load_episode

__all__ = [
    "write_replay_html",
    "replay_steps",
    "resolve_decimation",
    "MAX_AUTO_FRAMES",
    "DEFAULT_TRAIL_EVERY_S",
]

log = logging.getLogger(__name__)

#: ``decimation="auto"`` keeps at most this many robot keyframes: one per step
#: for the paper's 20 s episode at 100 Hz (2000 steps, about 3.6 MB of HTML for
#: the two-link arm), every second step for a 40 s episode, and so on.
MAX_AUTO_FRAMES = 2000
#: a trail bead every this many seconds of episode time
DEFAULT_TRAIL_EVERY_S = 0.1
#: how long the estimate halo and the policy ring stay lit after an event
EST_FLASH_S = 0.15
POLICY_FLASH_S = 0.5


def resolve_decimation(n_steps: int, decimation: int | str = "auto") -> int:
    """The keyframe stride ``d`` for an episode of ``n_steps`` steps."""
    if decimation == "auto":
        return max(1, math.ceil(n_steps / MAX_AUTO_FRAMES))
    if isinstance(decimation, bool) or not isinstance(decimation, (int, np.integer)):
        raise ValueError(f"decimation={decimation!r} must be a positive integer or 'auto'")
    if decimation < 1:
        raise ValueError(f"decimation={decimation} must be >= 1 (1 = every logged step)")
    return int(decimation)


def replay_steps(n_steps: int, decimation: int | str = "auto") -> np.ndarray:
    """``[F]`` steps that get a robot keyframe: ``0, d, 2d, ... < n_steps``."""
    return np.arange(0, n_steps, resolve_decimation(n_steps, decimation), dtype=np.int64)


def _intervals(starts: np.ndarray, length: int) -> list[tuple[int, int]]:
    """Merge ``[s, s + length)`` for sorted starts into disjoint intervals."""
    out: list[tuple[int, int]] = []
    for s in (int(v) for v in starts):
        if out and s <= out[-1][1]:
            out[-1] = (out[-1][0], s + length)
        else:
            out.append((s, s + length))
    return out


def _visibility_track(intervals: list[tuple[int, int]]):  # type: ignore[no-untyped-def]
    from meshcat.animation import AnimationTrack

    frames: list[float] = []
    values: list[bool] = []
    if not intervals or intervals[0][0] > 0:
        frames.append(0)
        values.append(False)
    for a, b in intervals:
        frames += [a, b]
        values += [True, False]
    return AnimationTrack("visible", "boolean", frames, values)


def _build_animation(scene, log_: EpisodeLog, steps: np.ndarray, trail_every: int):  # type: ignore[no-untyped-def]
    """The meshcat Animation of the episode; also creates the trail nodes."""
    from meshcat.animation import Animation, AnimationClip, AnimationTrack

    robot: RobotModel = scene.robot
    nq = robot.nq
    fps = 1.0 / log_.ts_s
    frames = steps.tolist()
    clips: dict = {}

    def clip(path, *tracks):  # type: ignore[no-untyped-def]
        clips[path] = AnimationClip(tracks={t.name: t for t in tracks}, fps=fps)

    for inst, X in ((scene.true_robot, log_.x_true), (scene.ghost, log_.x_check)):
        placed = [inst.placements(X[k, :nq]) for k in steps]
        P = np.stack([p for p, _ in placed])  # [F, G, 3]
        Q = np.stack([q for _, q in placed])  # [F, G, 4]
        for g, path in enumerate(inst.paths):
            clip(
                path,
                AnimationTrack("position", "vector3", frames, P[:, g].tolist()),
                AnimationTrack("quaternion", "quaternion", frames, Q[:, g].tolist()),
            )
    ee_hat = np.array([robot.ee_position(log_.x_hat[k, :nq]) for k in steps])
    clip(scene.estimate_path, AnimationTrack("position", "vector3", frames, ee_hat.tolist()))

    # estimate cue: the halo sits on the ghost's end-effector while lit
    ee_check = np.array([robot.ee_position(log_.x_check[k, :nq]) for k in steps])
    est_len = max(1, round(EST_FLASH_S / log_.ts_s))
    clip(
        scene.est_halo_path,
        AnimationTrack("position", "vector3", frames, ee_check.tolist()),
        _visibility_track(_intervals(log_.est_steps, est_len)),
    )
    pol_len = max(1, round(POLICY_FLASH_S / log_.ts_s))
    clip(scene.policy_ring_path, _visibility_track(_intervals(log_.policy_steps, pol_len)))

    # trail: beads appear at their step and stay; policy marks likewise
    K = log_.n_steps
    for j, k in enumerate(range(0, K, trail_every)):
        p = robot.ee_position(log_.x_true[k, :nq])
        path = scene.add_bead(j, p, visible=(k == 0))
        if k > 0:
            clip(path, AnimationTrack("visible", "boolean", [0, k], [False, True]))
    for j, k in enumerate(log_.policy_steps.tolist()):
        p = robot.ee_position(log_.x_true[k, :nq])
        path = scene.add_policy_mark(j, p, visible=(k == 0))
        if k > 0:
            clip(path, AnimationTrack("visible", "boolean", [0, k], [False, True]))
    return Animation(clips=clips, default_framerate=fps)


def write_replay_html(
    episode_dir: str | Path,
    html_path: str | Path,
    *,
    decimation: int | str = "auto",
    robot: RobotModel | str | None = None,
    trail_every_s: float = DEFAULT_TRAIL_EVERY_S,
) -> Path:
    """Write a self-contained HTML animation of the episode in ``episode_dir``.

    ``decimation``: a robot keyframe every ``d`` logged steps (1 = every step);
    ``"auto"`` uses 1 up to :data:`MAX_AUTO_FRAMES` steps and thins longer
    episodes to at most that many keyframes. ``robot`` overrides the robot
    named in ``summary.json``. Returns the path written.
    """
    from evtele.viz._server import MeshcatServer
    from evtele.viz.scene import EpisodeScene

    ep = load_episode(episode_dir)
    model = _episode_robot(ep, robot)
    steps = replay_steps(ep.n_steps, decimation)
    trail_every = max(1, round(trail_every_s / ep.ts_s))
    nq = model.nq
    sample = ep.x_true[:: max(1, ep.n_steps // 200), :nq]
    ee_path = [model.ee_position(q) for q in sample]
    with MeshcatServer() as server:
        vis = server.visualizer
        scene = EpisodeScene(vis, model, ep.x_goal, reference_points=ee_path)
        scene.set_camera(scene.robot_points(sample))
        scene.show_state(ep.x_true[0], ep.x_hat[0], ep.x_check[0])
        anim = _build_animation(scene, ep, steps, trail_every)
        vis.set_animation(anim, play=True, repetitions=1)
        page = vis.static_html()
    title = (
        f"evtele replay: {model.name}, {ep.n_steps} steps of {ep.ts_s:g} s, "
        f"keyframe every {int(steps[1] - steps[0]) if len(steps) > 1 else 1} step(s)"
    )
    page = _decorate(page, title, scene.legend)
    out = Path(html_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    log.info("wrote %s (%.1f MB, %d keyframes)", out, out.stat().st_size / 1e6, len(steps))
    return out


def _episode_robot(ep: EpisodeLog, robot: RobotModel | str | None) -> RobotModel:
    if isinstance(robot, RobotModel):
        model = robot
    else:
        name = robot if robot is not None else ep.robot_name
        if name is None:
            from evtele.viz.episode_log import EpisodeFileError

            raise EpisodeFileError(
                f"{str(ep.directory)!r}: summary.json names no robot; pass robot=..."
            )
        model = load_robot(name, ts_s=ep.ts_s)
    if model.nx != ep.nx:
        from evtele.viz.episode_log import EpisodeFileError

        raise EpisodeFileError(
            f"{str(ep.directory)!r}: the episode has nx={ep.nx} but robot {model.name!r} has "
            f"nx={model.nx}; pass the robot the episode was run with"
        )
    return model


# Runs before meshcat's command script: count the commands as the viewer
# handles them, and once all are in, honour "#t=...&hide=1".
_HOOK = """<script>
(function () {
  var total = %(total)d, done = 0;
  var proto = MeshCat.Viewer.prototype, handle = proto.handle_command_bytearray;
  proto.handle_command_bytearray = function (bytes) {
    try {
      handle.call(this, bytes);
    } finally {
      done += 1;
      if (done === total) { evteleReady(this); }
    }
  };
  function evteleReady(viewer) {
    var p = new URLSearchParams(window.location.hash.slice(1));
    if (p.has("t")) {
      viewer.animator.pause();
      viewer.animator.seek(parseFloat(p.get("t")));
    }
    if (p.get("hide") === "1") {
      viewer.scene_tree.find(["meshcat", "%(root)s"]).object.visible = false;
    }
    viewer.set_dirty();
    document.documentElement.setAttribute("data-evtele-ready", "1");
  }
})();
</script>
"""

_LEGEND_CSS = (
    "position:fixed;left:8px;bottom:8px;z-index:10;background:rgba(255,255,255,0.85);"
    "font:12px/1.45 sans-serif;padding:6px 9px;border-radius:4px;color:#222;"
    "pointer-events:none"
)


def _decorate(page: str, title: str, legend) -> str:  # type: ignore[no-untyped-def]
    """Add the ready/seek hook and the legend to meshcat's static page."""
    from evtele.viz.scene import SCENE_ROOT

    total = page.count('fetch("data:')
    hook = _HOOK % {"total": total, "root": SCENE_ROOT}
    anchor = page.find("var viewer = new MeshCat.Viewer")
    script_open = page.rfind("<script>", 0, anchor) if anchor >= 0 else -1
    if script_open < 0:  # pragma: no cover - a meshcat template we do not know
        raise RuntimeError("meshcat's static_html() layout changed; cannot add the replay hook")
    page = page[:script_open] + hook + page[script_open:]
    rows = "".join(
        f'<div><span style="display:inline-block;width:10px;height:10px;margin-right:6px;'
        f"background:rgba({round(255 * c[0])},{round(255 * c[1])},{round(255 * c[2])},"
        f'{max(c[3], 0.6):.2f})"></span>{html_lib.escape(label)}</div>'
        for label, c in legend.rows()
    )
    box = (
        f'<div id="evtele-legend" style="{_LEGEND_CSS}"><b>{html_lib.escape(title)}</b>'
        f"<div>robot: true state x_true (its own colours)</div>{rows}"
        f"<div>open at a time: append #t=SECONDS to the URL</div></div>\n"
    )
    page = page.replace("<title>MeshCat</title>", f"<title>{html_lib.escape(title)}</title>", 1)
    end = page.rfind("</body>")
    return page[:end] + box + page[end:]
