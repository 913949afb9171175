"""A CAN bus that several processes share, and one node's end of it.

Two buses work across processes:

- SocketCAN (``vcan0`` for a virtual bus in the kernel, ``can0`` for a real
  interface): every process opens the channel itself;
- python-can-remote, a python-can network bridge: one server process holds a
  virtual bus (``python -m can_remote -i virtual -c NAME -H 127.0.0.1 -p PORT``,
  or :class:`BusBridge`, which is what ``evtele bus`` runs) and every node
  connects with ``can.Bus("ws://127.0.0.1:PORT/", interface="remote")``.

:class:`LiveCanTransport` is the CAN transport of :mod:`evtele.transport.can`
with one endpoint only: the node's own, with its own bus object, notifier and
ISO-TP stacks, exactly as in one process. The wire and the protocol are
unchanged.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can

from evtele.errors import TransportError
from evtele.transport.base import DEFAULT_MAX_MESSAGE_BYTES, Side, Transport, bus_timing
from evtele.transport.can import CanEndpoint, CanTransport, _BusMonitor

__all__ = ["BusBridge", "LiveCanTransport", "BRIDGE_HOST", "bridge_url"]

BRIDGE_HOST = "127.0.0.1"  # the bridge never listens on other interfaces


def bridge_url(port: int) -> str:
    return f"ws://{BRIDGE_HOST}:{int(port)}/"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((BRIDGE_HOST, 0))
        return int(s.getsockname()[1])


class BusBridge:
    """A python-can-remote server on 127.0.0.1 in a child process, over a virtual bus.

    ``port=0`` picks a free port. Use as a context manager, or call
    :meth:`close`; the child is ended even if the caller fails.
    """

    def __init__(
        self,
        port: int = 0,
        channel: str = "evtele-live",
        *,
        fd: bool = True,
        log_path: str | Path | None = None,
        start_timeout_s: float = 20.0,
    ) -> None:
        self.port = int(port) or _free_port()
        self.channel = channel
        self.url = bridge_url(self.port)
        cmd = [
            sys.executable,
            "-m",
            "can_remote",
            "-i",
            "virtual",
            "-c",
            channel,
            "-H",
            BRIDGE_HOST,
            "-p",
            str(self.port),
        ]
        if fd:
            cmd.append("--fd")
        self._log = (
            open(log_path, "wb")  # noqa: SIM115 - closed in close()
            if log_path is not None
            else tempfile.TemporaryFile()
        )
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT
        )
        try:
            self._wait_listening(start_timeout_s)
        except BaseException:
            self.close()
            raise

    def _wait_listening(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise TransportError(
                    f"the CAN bridge (python -m can_remote) on port {self.port} exited with "
                    f"code {self.proc.returncode}; is the port in use?"
                )
            try:
                with socket.create_connection((BRIDGE_HOST, self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise TransportError(
            f"the CAN bridge on {BRIDGE_HOST}:{self.port} did not start within {timeout_s} s"
        )

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self._log.close()

    def __enter__(self) -> BusBridge:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class LiveCanTransport(CanTransport):
    """The CAN transport with only ``side``'s endpoint, on a bus other processes share.

    ``url`` (``ws://127.0.0.1:PORT/``) connects through a python-can-remote
    bridge; otherwise ``channel`` is a SocketCAN interface (``vcan0``,
    ``can0``). With ``log_path`` a bus monitor (a second connection) writes
    the candump log there and counts the frames on the bus. The other
    options are :class:`~evtele.transport.can.CanTransport`'s.
    """

    def __init__(
        self,
        side: Side,
        *,
        url: str | None = None,
        channel: str | None = None,
        fd: bool = True,
        bitrate: int = 500_000,
        data_bitrate: int = 2_000_000,
        float_format: Any = "float32",
        log_path: str | Path | None = None,
        acks: bool = True,
        blocksize: int = 0,
        stmin: int = 0,
        isotp_timeout_s: float = 1.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        if (url is None) == (channel is None):
            raise TransportError(
                "a live node needs either a bridge url (ws://127.0.0.1:PORT/) or a "
                "SocketCAN channel (--can-channel vcan0), not both"
            )
        timing = bus_timing(bitrate=bitrate, data_bitrate=data_bitrate, fd=fd)
        Transport.__init__(
            self,
            float_format=float_format,
            acks=acks,
            timing=timing,
            blocksize=blocksize,
            max_message_bytes=max_message_bytes,
        )
        self.side = side
        self.interface = "remote" if url is not None else "socketcan"
        self.channel = url if url is not None else str(channel)
        self._stmin = int(stmin)
        self._isotp_timeout_ms = max(1, round(isotp_timeout_s * 1000))
        self._tmpdir = None
        self._monitor = None
        self._idle_since = None
        # no monitor (and no candump log) without a log path
        self.log_path = Path(log_path) if log_path is not None else Path()
        try:
            if log_path is not None:
                self.log_path.parent.mkdir(parents=True, exist_ok=True)
                self._monitor = _BusMonitor(self, self.log_path)
            self._endpoints[side] = CanEndpoint(self, side)
        except Exception:
            self.close()
            raise

    def _open_bus(self) -> can.BusABC:
        fd = self.link_model.timing.fd
        kwargs: dict[str, Any] = {
            "interface": self.interface,
            "channel": self.channel,
            "receive_own_messages": False,
            "fd": fd,
        }
        if self.interface == "socketcan":
            kwargs["ignore_config"] = True
        try:
            return can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise TransportError(
                f"cannot open CAN bus {self.interface!r} {self.channel!r}: {err}"
            ) from err

    def _link_idle(self) -> bool:
        return True  # a node alone cannot see its peer's stacks; nothing waits for them

    def write_artifacts(self, out_dir: str | Path) -> list[Path]:
        if self._monitor is None:
            return []
        return super().write_artifacts(out_dir)
