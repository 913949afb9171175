"""``evtele live``: the bus bridge and both nodes as processes, then one episode folder.

The launcher starts a python-can-remote bridge on 127.0.0.1 (unless a
SocketCAN channel is given), then ``evtele robot`` and ``evtele operator``
as child processes. Each child builds its node, warms up, and prints a ready
line; once both are ready the launcher sends both the same start time (a Unix
time half a second ahead) on their stdin. When both have ended it merges
their logs (:func:`evtele.live.merge.merge_logs`). Whatever happens, every
child is ended before the launcher returns: told to stop (SIGTERM: it writes
its log), then killed.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from evtele.errors import EvteleError
from evtele.live.common import READY_LINE
from evtele.sim.task import Task

__all__ = ["LiveRun", "run_live", "node_command"]

START_LEAD_S = 0.5  # between the start time sent and the start: both must have read it


def _fifo(pid: int, priority: int) -> None:
    """The bridge relays every frame: give it the nodes' real-time priority (if allowed)."""
    import os

    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(abs(priority)))
    except (OSError, AttributeError) as err:
        if priority > 0:  # asked for, not the default
            print(f"evtele: live: the bridge keeps the normal priority ({err})", file=sys.stderr)


def node_command(side: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", "evtele", side, *args]


class _Child:
    def __init__(self, side: str, cmd: list[str], log_dir: Path) -> None:
        self.side = side
        log_dir.mkdir(parents=True, exist_ok=True)
        self.ready = threading.Event()
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1
        )
        self._out = open(log_dir / f"{side}.stdout", "w")  # noqa: SIM115 - closed in close()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.strip() == READY_LINE:
                self.ready.set()
            else:
                self._out.write(line)
                self._out.flush()

    def start_at(self, unix_s: float) -> None:
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(f"{unix_s!r}\n")
            self.proc.stdin.close()
        except (BrokenPipeError, OSError) as err:
            # it died before its start time: the launcher reports its exit code when it waits
            self._out.write(f"evtele live: could not start the {self.side} node: {err}\n")
            self._out.flush()

    def stop(self, grace_s: float = 5.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10.0)
        self._reader.join(timeout=2.0)
        self._out.close()


class LiveRun:
    """The processes of one live episode; :meth:`run` starts, waits and merges."""

    def __init__(
        self,
        task: Task,
        out_dir: str | Path,
        node_args: list[str],
        *,
        can_channel: str | None = None,
        fd: bool = True,
        rt_priority: int = 0,
        robot_args: list[str] = (),  # type: ignore[assignment]
        operator_args: list[str] = (),  # type: ignore[assignment]
        ready_timeout_s: float = 600.0,
    ) -> None:
        self.task = task
        self.out = Path(out_dir)
        self.node_args = list(node_args)
        self.can_channel = can_channel
        self.fd = fd
        self.rt_priority = int(rt_priority)
        self.robot_args = list(robot_args)
        self.operator_args = list(operator_args)
        self.ready_timeout_s = ready_timeout_s
        self.children: dict[str, _Child] = {}
        self.bridge: Any = None

    def _bus_args(self) -> list[str]:
        if self.can_channel is not None:
            return ["--can-channel", self.can_channel]
        return ["--bus", self.bridge.url]

    def start(self) -> None:
        """Start the bridge and the nodes; return once both nodes are ready."""
        from evtele.live.bus import BusBridge

        self.out.mkdir(parents=True, exist_ok=True)
        if self.can_channel is None:
            self.bridge = BusBridge(0, fd=self.fd, log_path=self.out / "bridge.log")
            if self.rt_priority:
                _fifo(self.bridge.proc.pid, self.rt_priority)
        for side, extra in (("robot", self.robot_args), ("operator", self.operator_args)):
            args = [
                *self.node_args,
                *self._bus_args(),
                "--out",
                str(self.out / side),
                "--wait-start",
                # negative: the default priority where allowed (the nodes' own default)
                *(["--rt-priority", str(self.rt_priority)] if self.rt_priority >= 0 else []),
                *extra,
            ]
            self.children[side] = _Child(side, node_command(side, args), self.out / side)
        deadline = time.monotonic() + self.ready_timeout_s
        for child in self.children.values():
            while not child.ready.wait(0.1):
                if child.proc.poll() is not None:
                    raise EvteleError(
                        f"the {child.side} node exited with code {child.proc.returncode} "
                        "before it was ready (its error is above)"
                    )
                if time.monotonic() > deadline:
                    raise EvteleError(f"the {child.side} node was not ready in time")
        t0 = time.time() + START_LEAD_S
        for child in self.children.values():
            child.start_at(t0)

    def wait(self, timeout_s: float) -> dict[str, int | None]:
        """Exit codes of both nodes (``None``: still running after ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int | None] = {}
        for side, child in self.children.items():
            try:
                codes[side] = child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                codes[side] = None
        return codes

    def close(self) -> None:
        for child in self.children.values():
            child.stop()
        if self.bridge is not None:
            self.bridge.close()
            self.bridge = None

    def __enter__(self) -> LiveRun:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def run_live(task: Task, out_dir: str | Path, node_args: list[str], **kw: Any):
    """One live episode; returns ``(exit codes, EpisodeResult or None)``."""
    from evtele.live.merge import merge_logs

    out = Path(out_dir)
    with LiveRun(task, out, node_args, **kw) as run:
        run.start()
        codes = run.wait(task.duration_s + 120.0)
    if any(c != 0 for c in codes.values()):
        return codes, None
    return codes, merge_logs(task, out / "robot", out / "operator", out)
