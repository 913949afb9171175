"""The live viewer: a localhost-only server, driven by the per-step callback."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from viz_fixtures import listening_addresses, write_synthetic_episode

from evtele.viz import LiveViewer, load_episode

pytestmark = pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs Linux /proc")


@dataclass(frozen=True)
class _Belief:  # stands in for evtele.estimation.belief.Gaussian
    mean: np.ndarray


def test_server_listens_on_localhost_only_and_stops_on_close(tmp_path: Path) -> None:
    ep = load_episode(write_synthetic_episode(tmp_path, n_steps=120, replan_every=40))
    viewer = LiveViewer("two_link_arm", ep.x_goal, max_fps=None, trail_every=10)
    pid = viewer.server_pid
    try:
        addrs = listening_addresses(pid)
        # the ZMQ command socket and the HTTP/websocket server
        assert len(addrs) >= 2, addrs
        assert {ip for ip, _ in addrs} == {"127.0.0.1"}, addrs
        assert viewer.url in {f"http://127.0.0.1:{port}/static/" for _, port in addrs}
        ctrl = set(ep.policy_steps.tolist())
        for k in range(ep.n_steps):
            # beliefs as the simulator's callback passes them: objects with a mean
            viewer.update(
                k,
                ep.x_true[k],
                _Belief(ep.x_hat[k]),
                _Belief(ep.x_check[k]),
                bool(ep.gamma_est[k]),
                k in ctrl,
            )
        assert viewer.frames_drawn == ep.n_steps
        assert viewer._beads == 12 and viewer._marks == len(ctrl)
    finally:
        viewer.close()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    viewer.close()  # idempotent
    with pytest.raises(RuntimeError, match="after close"):
        viewer.update(0, ep.x_true[0], ep.x_hat[0], ep.x_check[0], False, False)


def test_drawing_is_throttled_but_cues_are_not_lost(tmp_path: Path) -> None:
    ep = load_episode(write_synthetic_episode(tmp_path, n_steps=50, replan_every=25))
    with LiveViewer("two_link_arm", ep.x_goal, max_fps=1e-3) as viewer:  # one frame, then none
        shown: list[tuple[str, bool]] = []
        real = viewer.scene.set_cue

        def spy(which: str, visible: bool, position: np.ndarray | None = None) -> None:
            shown.append((which, visible))
            real(which, visible, position)

        viewer.scene.set_cue = spy  # type: ignore[method-assign]
        viewer.update(0, ep.x_true[0], ep.x_hat[0], ep.x_check[0], False, False)
        for k in range(1, 50):
            viewer.update(k, ep.x_true[k], ep.x_hat[k], ep.x_check[k], k == 10, k == 20)
        assert viewer.frames_drawn == 1
        viewer._last_draw = -np.inf  # the next step is drawn: both cues light up
        viewer.update(50, ep.x_true[49], ep.x_hat[49], ep.x_check[49], False, False)
        assert ("est_halo", True) in shown and ("policy_ring", True) in shown


def test_realtime_paces_updates_to_the_sampling_time(tmp_path: Path) -> None:
    import time

    ep = load_episode(write_synthetic_episode(tmp_path, n_steps=30, replan_every=10))
    with LiveViewer("two_link_arm", ep.x_goal, realtime=True) as viewer:
        t0 = time.perf_counter()
        for k in range(ep.n_steps):
            viewer.update(k, ep.x_true[k], ep.x_hat[k], ep.x_check[k], False, False)
        elapsed = time.perf_counter() - t0
    assert elapsed >= (ep.n_steps - 1) * ep.ts_s * 0.99
