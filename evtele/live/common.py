"""What both live nodes share: their setup, the message book, start and stop, the log."""

from __future__ import annotations

import io
import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from evtele.errors import ConfigError, TransportError
from evtele.sim.episode import EpisodeSetup, atomic_write_bytes, build_setup
from evtele.sim.task import Task
from evtele.transport.link import LinkSettings
from evtele.wire import EstimateMsg, Message, PolicyMsg, ReceiptMsg

__all__ = [
    "BusOptions",
    "LIVE_LATENCY_S",
    "live_link",
    "node_setup",
    "MessageBook",
    "StopFlag",
    "wait_for_start",
    "write_side_log",
    "read_side_log",
    "READY_LINE",
]

#: The latency that the nodes' lead times and timeouts assume on a live bus, s: a node's
#: polling (one phase, Ts/3) plus the bridge, which relays every frame through two
#: websockets (measured: a 2.5 kB policy, 40 CAN FD frames, takes 10-40 ms on a loaded
#: 2-core machine).
LIVE_LATENCY_S = 0.02
READY_LINE = "evtele-live: ready"


@dataclass(frozen=True)
class BusOptions:
    """Where a live node finds the bus: a bridge ``url`` or a SocketCAN ``channel``."""

    url: str | None = None
    channel: str | None = None
    fd: bool = True
    bitrate: int = 500_000
    data_bitrate: int = 2_000_000

    def __post_init__(self) -> None:
        if (self.url is None) == (self.channel is None):
            raise ConfigError(
                "give the bus: --bus ws://127.0.0.1:PORT/ (a bridge: evtele bus) or "
                "--can-channel vcan0 (SocketCAN), one of them"
            )

    def transport(self, side: str, float_format: str, log_path: Path | None = None):
        from evtele.live.bus import LiveCanTransport

        return LiveCanTransport(
            side,  # type: ignore[arg-type]
            url=self.url,
            channel=self.channel,
            fd=self.fd,
            bitrate=self.bitrate,
            data_bitrate=self.data_bitrate,
            float_format=float_format,
            log_path=log_path,
        )

    def transport_options(self) -> dict[str, Any]:
        """The options of the simulator's transport with the same bit timing."""
        return {"fd": self.fd, "bitrate": self.bitrate, "data_bitrate": self.data_bitrate}


def live_link(task: Task, latency_s: float | None = None) -> LinkSettings:
    """The link model the nodes plan with: the task's ``[link]`` if timed, else a lossless
    timed link with :data:`LIVE_LATENCY_S` (what the simulator runs for comparison too)."""
    base = getattr(task, "link", None)
    if base is not None and base.kind == "timed":
        return base if latency_s is None else replace(base, latency_s=float(latency_s))
    lat = LIVE_LATENCY_S if latency_s is None else float(latency_s)
    return LinkSettings(kind="timed", latency_s=lat)


def node_setup(
    task: Task, seed: int, bus: BusOptions, link: LinkSettings, *, watchdog_silence_s=None
) -> EpisodeSetup:
    """The simulator's setup of ``task`` (plant, both nodes, controller) with the link model
    of ``link``; a live node uses its half of it and the real bus instead of the memory
    transport built here (which only gives the codec and the bus-time model)."""
    if watchdog_silence_s is not None:
        task = replace(task, security={**task.security, "watchdog_silence_s": watchdog_silence_s})
    # with [security] key_file the setup plans with the authenticated message sizes (and, on
    # classic CAN, without acks) but opens no freshness state: node_transport() opens this
    # process's own side
    return build_setup(
        task,
        seed,
        transport="memory",
        transport_options=bus.transport_options(),
        link=link,
        security_sides=(),
    )


def node_transport(task: Task, bus: BusOptions, side: str, log_path: Path | None = None):
    """``side``'s transport on the live bus. With ``[security] key_file`` every message is
    authenticated with this process's side of the key: its freshness file
    (``<state_dir>/<side>.json``, default ``<key file>.state/``) is locked while the node
    runs, so the other side's process, on this machine or another, keeps its own."""
    tr = bus.transport(side, task.float_format, log_path)
    key = task.security.get("key_file")
    if key:
        from evtele.security.session import LinkSecurity

        try:
            tr.set_security(LinkSecurity.from_key_file(key, sides=(side,)))
        except BaseException:
            tr.close()
            raise
    return tr


def close_node_transport(tr: Any) -> None:
    """Close ``tr`` and release its side's freshness state."""
    try:
        tr.close()
    finally:
        if tr.security is not None:
            tr.security.close()


def _key(msg: Message) -> tuple:
    if isinstance(msg, EstimateMsg):
        return ("estimate", int(msg.step))
    if isinstance(msg, PolicyMsg):
        return ("policy", int(msg.origin_step), int(msg.k0))
    if isinstance(msg, ReceiptMsg):
        return ("receipt", int(msg.acked), int(msg.step), int(msg.at), int(msg.status))
    return ("other",)


class MessageBook:
    """Every message a node sent (kind, key, time, bytes) and took from the bus (kind, key,
    time). Times are seconds after the node's ``t0``; both nodes share ``t0``."""

    def __init__(self, wire_size: Callable[[Message], int]) -> None:
        self.wire_size = wire_size
        self.sent: list[tuple[tuple, float, int]] = []
        self.received: list[tuple[tuple, float]] = []
        self.send_errors = 0

    def send(self, ep, msgs, t_s: float) -> None:
        for msg in msgs:
            try:
                ep.send(msg)
            except TransportError as err:
                self.send_errors += 1
                print(f"evtele: {ep.side}: could not send: {err}", file=sys.stderr)
                continue
            self.sent.append((_key(msg), t_s, int(self.wire_size(msg))))

    def took(self, msgs, t_s: float) -> list:
        for msg in msgs:
            self.received.append((_key(msg), t_s))
        return msgs

    def to_json(self) -> dict[str, Any]:
        return {
            "sent": [[list(k), t, n] for k, t, n in self.sent],
            "received": [[list(k), t] for k, t in self.received],
            "send_errors": self.send_errors,
        }


class StopFlag:
    """Set by SIGTERM/SIGINT: the node stops after the current step and writes its log."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        self.signal = signum
        self.event.set()

    def __bool__(self) -> bool:
        return self.event.is_set()


def wait_for_start(start_at: float | None, wait_stdin: bool, stop: StopFlag) -> float:
    """The Unix time to start at: ``start_at``, or a line read from stdin after the ready
    line (``evtele live`` sends one to both nodes), or one second from now."""
    print(READY_LINE, flush=True)
    if start_at is not None:
        return float(start_at)
    if wait_stdin:
        line = sys.stdin.readline()
        if not line.strip():
            raise ConfigError("no start time on stdin (the launcher went away)")
        return float(line)
    return time.time() + 1.0


def write_side_log(out_dir: Path, side: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """``<side>.npz`` and ``<side>.json`` in ``out_dir``, each written atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    atomic_write_bytes(out_dir / f"{side}.npz", buf.getvalue())
    text = json.dumps(meta, indent=1, sort_keys=True, default=_json_default)
    atomic_write_bytes(out_dir / f"{side}.json", (text + "\n").encode())


def read_side_log(out_dir: Path, side: str) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(out_dir / f"{side}.npz") as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads((out_dir / f"{side}.json").read_text())
    return arrays, meta


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def counters_json(counters) -> dict[str, Any]:
    return {
        "sent": counters.sent,
        "received": counters.received,
        "retransmissions": counters.retransmissions,
        "receipts": counters.receipts,
        "late_policies": counters.late_policies,
        "desyncs_detected": counters.desyncs_detected,
        "rejected": dict(counters.rejected),
    }


def events_json(events) -> list[list]:
    return [[e.side, e.start, e.end, e.resolved] for e in events]
