"""Live meshcat view of a running episode (``evtele run --viz``).

:class:`LiveViewer` starts a meshcat server bound to 127.0.0.1 (see
:mod:`evtele.viz._server`), draws the scene of :mod:`evtele.viz.scene` and
moves it on every :meth:`LiveViewer.update`. Its ``update`` has the signature
of the simulator's per-step callback, so ``run_closed_loop(setup,
on_step=viewer.update)`` works; beliefs may be passed as arrays or as objects
with a ``mean`` (e.g. :class:`~evtele.estimation.belief.Gaussian`).

Drawing is throttled to ``max_fps`` frames per wall-clock second so that a
fast simulation is not slowed down by the viewer; events that happen between
two drawn frames still light their cue on the next one, and trail beads are
laid on schedule whether or not the step is drawn.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from evtele.robot import RobotModel, load_robot

__all__ = ["LiveViewer"]

log = logging.getLogger(__name__)


def _mean(x: Any) -> np.ndarray:
    """The state of an array, or the ``mean`` of a belief such as ``Gaussian``."""
    if isinstance(x, np.ndarray):
        return x.astype(float, copy=False)
    mean = getattr(x, "mean", None)
    return np.asarray(x if mean is None or callable(mean) else mean, dtype=float)


class LiveViewer:
    """Shows an episode in meshcat while it runs.

    ``robot``: a :class:`RobotModel` or a name for :func:`load_robot`;
    ``x_goal [nx]``: the goal state. ``trail_every`` steps lay one trail bead
    (at most ``max_beads``, the oldest are reused); the estimate halo stays lit
    ``est_flash_steps`` steps after an estimate is sent, the policy ring
    ``policy_flash_steps`` after a policy is sent (defaults: 0.15 s and 0.5 s).
    ``realtime=True`` makes :meth:`update` wait until step ``k`` is due in
    wall-clock time (``k * ts_s`` after the first update), so that a fast
    simulation plays at the robot's speed. ``url`` is the page to open; with
    ``open_browser=True`` it is opened in the default browser. Call
    :meth:`close` (or use ``with``) to stop the server.
    """

    def __init__(
        self,
        robot: RobotModel | str,
        x_goal: np.ndarray,
        *,
        trail_every: int = 10,
        max_beads: int = 1000,
        est_flash_steps: int | None = None,
        policy_flash_steps: int | None = None,
        max_fps: float | None = 30.0,
        realtime: bool = False,
        open_browser: bool = False,
    ) -> None:
        from evtele.viz._server import MeshcatServer
        from evtele.viz.scene import EpisodeScene

        self.robot = robot if isinstance(robot, RobotModel) else load_robot(robot)
        ts = self.robot.ts_s
        self.trail_every = max(1, int(trail_every))
        self.max_beads = max(1, int(max_beads))
        self.est_flash_steps = est_flash_steps or max(1, round(0.15 / ts))
        self.policy_flash_steps = policy_flash_steps or max(1, round(0.5 / ts))
        self._min_period_s = 0.0 if not max_fps else 1.0 / float(max_fps)
        self._server: MeshcatServer | None = MeshcatServer()
        self.url: str = self._server.web_url
        self.server_pid: int = self._server.pid
        self.scene = EpisodeScene(self._server.visualizer, self.robot, x_goal)
        self._beads = 0
        self._marks = 0
        self._est_until = -1
        self._policy_until = -1
        self._halo_on = False
        self._ring_on = False
        self._est_pending = False
        self._policy_pending = False
        self._last_draw = -np.inf
        self._camera_set = False
        self._realtime = bool(realtime)
        self._t0: float | None = None
        self.frames_drawn = 0
        log.info("live viewer at %s", self.url)
        if open_browser:
            import webbrowser

            webbrowser.open(self.url, new=2)

    def update(
        self,
        k: int,
        x_true: np.ndarray,
        x_hat: Any,
        x_check: Any,
        est_sent: bool,
        ctrl_sent: bool,
    ) -> None:
        """Show step ``k``: true state, estimate ``x_hat`` and prediction ``x_check``."""
        if self._server is None:
            raise RuntimeError("LiveViewer.update() after close()")
        robot, scene = self.robot, self.scene
        nq = robot.nq
        xt, xh, xc = _mean(x_true), _mean(x_hat), _mean(x_check)
        ee_true = robot.ee_position(xt[:nq])
        if not self._camera_set:
            scene.set_camera(scene.robot_points([xt[:nq], scene.q_goal]))
            self._camera_set = True
        if k % self.trail_every == 0:
            i = self._beads % self.max_beads
            if self._beads < self.max_beads:
                scene.add_bead(i, ee_true)
            else:
                scene.move_bead(i, ee_true)
            self._beads += 1
        if ctrl_sent:
            scene.add_policy_mark(self._marks, ee_true)
            self._marks += 1
            self._policy_until = k + self.policy_flash_steps
            self._policy_pending = True
        if est_sent:
            self._est_until = k + self.est_flash_steps
            self._est_pending = True
        now = time.perf_counter()
        if self._realtime:
            if self._t0 is None:
                self._t0 = now - k * robot.ts_s
            due = self._t0 + k * robot.ts_s  # a fixed schedule, never re-anchored
            if due > now:
                time.sleep(due - now)
                now = time.perf_counter()
        if now - self._last_draw < self._min_period_s:
            return
        self._last_draw = now
        scene.show_state(xt, xh, xc)
        # a cue whose window closed between two drawn frames still shows once
        halo = self._est_pending or k < self._est_until
        if halo or halo != self._halo_on:
            scene.set_cue("est_halo", halo, robot.ee_position(xc[:nq]) if halo else None)
            self._halo_on = halo
        ring = self._policy_pending or k < self._policy_until
        if ring != self._ring_on:
            scene.set_cue("policy_ring", ring)
            self._ring_on = ring
        self._est_pending = self._policy_pending = False
        self.frames_drawn += 1

    def close(self) -> None:
        """Stop the meshcat server (idempotent)."""
        server, self._server = self._server, None
        if server is not None:
            server.close()

    def __enter__(self) -> LiveViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
