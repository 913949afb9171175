"""CAN transport: python-can for the bus, can-isotp for segmentation.

Each endpoint is what a node would run on hardware: its own bus object, its
own :class:`can.Notifier` thread, one :class:`isotp.NotifierBasedCanStack` for
the messages it sends and one for those it receives, and a thread that
decodes completed payloads. A third bus object, the monitor, listens to the
whole channel like a bus analyser: it writes the candump log and counts every
frame for the accounting.

``interface="virtual"`` (the default) is python-can's in-process bus; each
transport gets a channel name of its own, so parallel episodes or tests never
see each other's traffic. ``interface="socketcan"`` with ``channel="vcan0"``
(or ``can0``) uses the kernel's bus; its bit rates are set outside Python
(``ip link set can0 type can bitrate ...``) and here only feed the timing
model.

Identifiers, frame layout and the bus-time model are in ``interfaces/PROTOCOL.md``.
"""

from __future__ import annotations

import logging
import queue
import shutil
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import isotp

from evtele.errors import TransportError
from evtele.transport import ids
from evtele.transport.base import DEFAULT_MAX_MESSAGE_BYTES, Endpoint, Side, Transport, bus_timing
from evtele.transport.canlog import LogEntry, read_can_log, read_can_log_entries
from evtele.transport.segmentation import PAD_BYTE
from evtele.transport.timing import Stuffing
from evtele.wire import FloatFormat

__all__ = ["CanTransport", "CanEndpoint", "read_can_log", "read_can_log_entries", "LogEntry"]

_log = logging.getLogger(__name__)
_ISOTP_LOGGER = f"{__name__}.isotp"
# how long a reader thread (a notifier's, an ISO-TP stack's relay) blocks in one read: only
# how soon it sees close(); frames wake it at once
_READ_TIMEOUT_S = 0.01
_MONITOR_QUIET_S = 0.1  # SocketCAN: no frame for this long means the monitor has read them all
_SETTLE_S = 0.05  # virtual bus: all frames processed for this long, with no new one, is idle
_QUIET_S = 0.25  # link idle this long, with nothing half-done, means nothing more will arrive

# can-isotp reports protocol violations through its error handler; these are
# the reasons they are counted under (see PROTOCOL.md, "Rejection reasons").
_ISOTP_REASONS = {
    "InvalidCanDataError": "isotp_bad_frame",
    "MissingEscapeSequenceError": "isotp_bad_frame",
    "ChangingInvalidRXDLError": "isotp_bad_frame",
    "InvalidCanFdFirstFrameRXDL": "isotp_bad_frame",
    "UnexpectedConsecutiveFrameError": "isotp_unexpected_cf",
    "WrongSequenceNumberError": "isotp_sequence",
    "ReceptionInterruptedWithSingleFrameError": "isotp_interrupted",
    "ReceptionInterruptedWithFirstFrameError": "isotp_interrupted",
    "ConsecutiveFrameTimeoutError": "isotp_timeout",
    "FrameTooLongError": "isotp_too_long",
    "UnexpectedFlowControlError": "isotp_unexpected_fc",
    "FlowControlTimeoutError": "isotp_fc_timeout",
    "OverflowError": "isotp_overflow",
    "UnsupportedWaitFrameError": "isotp_wait",
    "MaximumWaitFrameReachedError": "isotp_wait",
}

# (tx data id, rx flow-control id) of the stack that sends, per link
_SENDER_ADDR = {"est": (ids.EST_DATA, ids.EST_FC), "ctrl": (ids.CTRL_DATA, ids.CTRL_FC)}
# (tx data id, rx flow-control id) of the stack that sends receipts, per link confirmed
_RECEIPT_ADDR = {
    "est": (ids.EST_RCPT, ids.EST_RCPT_FC),
    "ctrl": (ids.CTRL_RCPT, ids.CTRL_RCPT_FC),
}
_ACK_ID = {"est": ids.EST_ACK, "ctrl": ids.CTRL_ACK}


class _TrackedStack(isotp.NotifierBasedCanStack):
    """A can-isotp stack that counts the frames it was given and those it has finished with.

    Every frame on the bus goes to every stack's reader; a relay thread hands it to the
    stack's main thread, which processes it (and may answer with flow control) before it
    reads the next one. ``backlog()`` is the number of frames given but not yet processed,
    so the transport can tell a link that is quiet from one whose receivers are behind (a
    187 kB policy leaves thousands of frames queued after its sender has finished).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.frames_in = 0  # written by the notifier thread only
        self.frames_done = 0  # written by the stack's main thread only
        self._frames_taken = 0
        super().__init__(*args, **kwargs)

    def _on_message_received(self, msg: can.Message) -> None:
        if self.buffered_reader is not None and not (msg.is_error_frame or msg.is_remote_frame):
            self.frames_in += 1
        super()._on_message_received(msg)

    def _read_relay_queue(self, timeout: float | None) -> Any:
        # the main thread calls this once it has processed (and answered) the frame before
        self.frames_done = self._frames_taken
        msg = super()._read_relay_queue(timeout)
        if msg is not None:
            self._frames_taken += 1
        return msg

    def backlog(self) -> int:
        return self.frames_in - self.frames_done


def _wait_for_item(q: queue.Queue[Any], timeout: float) -> None:
    """Block until ``q`` holds an item or ``timeout`` passes, without taking the item."""
    with q.not_empty:  # the queue's own condition, notified by every put()
        if not q._qsize():
            q.not_empty.wait(timeout)


def _in_parallel(calls: list[Callable[[], object]]) -> None:
    """Run ``calls`` in threads and wait: each stop() joins threads that block in a read."""
    threads = [threading.Thread(target=call, daemon=True) for call in calls]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=5.0)


class CanEndpoint(Endpoint):
    """One node on the CAN bus, with its own bus object and threads."""

    def __init__(self, transport: CanTransport, side: Side) -> None:
        super().__init__(transport, side)
        self._can = transport
        self._stop = threading.Event()
        self.handling = False  # the receive thread holds a payload it has not finished with
        # set before the notifier starts: a frame may arrive at once, and an exception in a
        # listener would end the notifier thread, leaving this endpoint deaf for good
        self._ack_rx_id = _ACK_ID[self.sends]
        self._ack_tx_id = _ACK_ID[self.receives]
        self.bus = transport._open_bus()
        try:
            self.notifier = can.Notifier(self.bus, [self._on_frame], timeout=_READ_TIMEOUT_S)
            tx_data, tx_fc = _SENDER_ADDR[self.sends]
            rx_data, rx_fc = _SENDER_ADDR[self.receives]
            self._tx_stack = self._make_stack(txid=tx_data, rxid=tx_fc)
            self._rx_stack = self._make_stack(txid=rx_fc, rxid=rx_data)
            # receipts: this side confirms what it receives, and gets receipts for what it sends
            rc_data, rc_fc = _RECEIPT_ADDR[self.receives]
            self._rcpt_tx_stack = self._make_stack(txid=rc_data, rxid=rc_fc)
            rr_data, rr_fc = _RECEIPT_ADDR[self.sends]
            self._rcpt_rx_stack = self._make_stack(txid=rr_fc, rxid=rr_data)
            for stack in self._stacks:
                stack.start()
            self._rx_thread = threading.Thread(
                target=self._rx_loop, name=f"evtele-can-{side}-rx", daemon=True
            )
            self._rx_thread.start()
        except Exception:
            self._close()
            raise

    def _make_stack(self, *, txid: int, rxid: int) -> _TrackedStack:
        address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid, rxid=rxid)
        return _TrackedStack(
            self.bus,
            self.notifier,
            address=address,
            error_handler=self._on_isotp_error,
            params=self._can._isotp_params(),
            read_timeout=_READ_TIMEOUT_S,
        )

    @property
    def _stacks(self) -> list[_TrackedStack]:
        names = ("_tx_stack", "_rx_stack", "_rcpt_tx_stack", "_rcpt_rx_stack")
        return [s for s in (getattr(self, n, None) for n in names) if s is not None]

    # ------------------------------------------------------------ sending
    def _transmit(self, data: bytes) -> None:
        self._send_on(self._tx_stack, data)

    def _transmit_receipt(self, data: bytes) -> None:
        self._send_on(self._rcpt_tx_stack, data)

    def _send_on(self, stack: isotp.NotifierBasedCanStack, data: bytes) -> None:
        try:
            stack.send(data)
        except (RuntimeError, ValueError) as err:
            raise TransportError(
                f"{self.side}: ISO-TP refused a {len(data)}-byte message: {err}"
            ) from err

    def _transmit_ack(self, data: bytes) -> None:
        fd = self._can.link_model.timing.fd
        frame = can.Message(
            arbitration_id=self._ack_tx_id,
            data=data,
            is_extended_id=False,
            is_fd=fd,
            bitrate_switch=fd and self._can.link_model.timing.brs,
        )
        try:
            self.bus.send(frame)
        except can.CanError as err:
            _log.warning("%s: could not send an ack: %s", self.side, err)

    # ---------------------------------------------------------- receiving
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            for stack, timeout in ((self._rcpt_rx_stack, 0.0), (self._rx_stack, 0.005)):
                if timeout > 0:
                    _wait_for_item(stack.rx_queue, timeout)  # outside the flag: idle while waiting
                # raised before the payload leaves the stack, so ``available() or handling``
                # (read in that order) never misses a payload on its way to the inbox
                self.handling = True
                try:
                    payload = stack.recv(block=False)
                    if payload is None:
                        continue
                    self._on_payload(bytes(payload))
                except Exception:  # a bug must not kill the receive thread
                    _log.exception("%s: unexpected error while decoding a payload", self.side)
                    self._transport.rejections.add("internal_error")
                finally:
                    self.handling = False

    def unfinished(self) -> bool:
        """Frames or payloads this endpoint has been given and not finished with."""
        waiting = any(s.available() for s in (self._rx_stack, self._rcpt_rx_stack))
        return waiting or self.handling or any(s.backlog() for s in self._stacks)

    def _on_frame(self, msg: can.Message) -> None:
        # Runs on the notifier thread; the ISO-TP stacks have their own listeners. Nothing may
        # escape: an exception here would end the notifier thread.
        try:
            if msg.arbitration_id != self._ack_rx_id or msg.is_extended_id:
                return
            self._on_ack_bytes(bytes(msg.data))
        except Exception:
            _log.exception("%s: unexpected error while decoding an ack", self.side)
            self._transport.rejections.add("internal_error")

    def _on_isotp_error(self, error: Exception) -> None:
        self._transport.rejections.add(_ISOTP_REASONS.get(type(error).__name__, "isotp_other"))

    def _close(self) -> None:
        self._stop.set()
        # the stacks and the notifier each wait out one read of their threads: all at once
        stops: list[Callable[[], object]] = [s.stop for s in self._stacks]
        notifier = getattr(self, "notifier", None)
        if notifier is not None:
            stops.append(lambda: notifier.stop(timeout=1.0))
        _in_parallel(stops)
        thread = getattr(self, "_rx_thread", None)
        if thread is not None:
            thread.join(timeout=1.0)
        self.bus.shutdown()


class _BusMonitor:
    """Listens to the whole channel: writes the log and counts frames per link."""

    def __init__(self, transport: CanTransport, log_path: Path) -> None:
        self._transport = transport
        self._timing = transport.link_model.timing
        self._lock = threading.Lock()
        self._totals: dict[str, list[float]] = {
            "est": [0, 0.0],
            "ctrl": [0, 0.0],
            "other": [0, 0.0],
        }
        self.last_frame = time.monotonic()
        self.frames_seen = 0  # logged and counted (written by the notifier thread only)
        self.bus = transport._open_bus()
        try:
            # the candump format whatever the file is called (can.Logger would pick a format by
            # the suffix, reading every installed package's entry points at each call: 30 ms)
            self.writer = can.CanutilsLogWriter(log_path)
            # the writer first: a frame counted in frames_seen is in the log
            self.notifier = can.Notifier(
                self.bus, [self.writer, self._on_frame], timeout=_READ_TIMEOUT_S
            )
        except Exception:
            self.bus.shutdown()
            raise

    def _on_frame(self, msg: can.Message) -> None:
        self.last_frame = time.monotonic()
        link = (
            None if msg.is_extended_id or msg.is_error_frame else ids.link_of_id(msg.arbitration_id)
        )
        n = min(len(msg.data), 64 if msg.is_fd else 8)
        duration = self._timing.frame_time_s(n, fd=msg.is_fd, brs=msg.bitrate_switch)
        with self._lock:
            totals = self._totals[link or "other"]
            totals[0] += 1
            totals[1] += duration
        if link is None:
            self._transport.rejections.add("unknown_id")
        self.frames_seen += 1

    def totals(self) -> dict[str, tuple[int, float]]:
        with self._lock:
            return {k: (int(v[0]), float(v[1])) for k, v in self._totals.items()}

    def drained(self) -> bool:
        """Every frame on the channel so far is logged and counted."""
        queue = getattr(self.bus, "queue", None)  # the virtual bus exposes its receive queue
        if queue is not None:
            # frames put in the queue (nothing takes them out with task_done()) against those
            # handled: exact, where an empty queue leaves out the frame a notifier holds
            return queue.unfinished_tasks == self.frames_seen
        return time.monotonic() - self.last_frame > _MONITOR_QUIET_S

    def flush(self) -> None:
        if not self.writer.file.closed:
            self.writer.file.flush()

    def close(self) -> None:
        self.notifier.stop(timeout=1.0)  # stops (and closes) the log writer too
        self.bus.shutdown()


class CanTransport(Transport):
    """The ``can`` transport.

    Options (besides ``float_format``, ``acks``, ``blocksize``, ``max_message_bytes``):

    - ``fd``: CAN FD frames (64 bytes) instead of classic (8 bytes);
    - ``bitrate``, ``data_bitrate``, ``brs``, ``stuffing``, ``ifs_bits``: the bit-timing model
      (:class:`~evtele.transport.timing.CanBitTiming`);
    - ``interface``: ``"virtual"`` or ``"socketcan"``; ``None`` picks socketcan
      when a ``channel`` is named, else virtual;
    - ``channel``: bus channel; ``None`` on the virtual bus makes a unique one;
    - ``log_path``: write the candump log there live (else to a temporary file
      that :meth:`write_artifacts` copies to ``out_dir/can.log``);
    - ``stmin``: ISO-TP separation time the receiver asks for (ms, 0..127);
    - ``isotp_timeout_s``: ISO-TP N_Bs/N_Cr timeout (flow control and
      consecutive frames).
    """

    name = "can"
    bus_time_source = "observed"

    def __init__(
        self,
        *,
        fd: bool = False,
        bitrate: int = 500_000,
        data_bitrate: int = 2_000_000,
        brs: bool = True,
        stuffing: Stuffing = "worst",
        ifs_bits: int = 3,
        interface: str | None = None,
        channel: str | None = None,
        float_format: FloatFormat = "float32",
        log_path: str | Path | None = None,
        acks: bool = True,
        blocksize: int = 0,
        stmin: int = 0,
        isotp_timeout_s: float = 1.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        timing = bus_timing(
            bitrate=bitrate,
            data_bitrate=data_bitrate,
            fd=fd,
            brs=brs,
            stuffing=stuffing,
            ifs_bits=ifs_bits,
        )
        super().__init__(
            float_format=float_format,
            acks=acks,
            timing=timing,
            blocksize=blocksize,
            max_message_bytes=max_message_bytes,
        )
        if interface is None:
            interface = "socketcan" if channel else "virtual"
        if interface not in ("virtual", "socketcan"):
            raise TransportError(
                f"unknown CAN interface {interface!r}; use 'virtual' or 'socketcan'"
            )
        if interface == "socketcan" and not channel:
            raise TransportError("the socketcan interface needs a channel, e.g. channel='vcan0'")
        if not 0 <= stmin <= 127:
            raise TransportError(f"stmin must be 0..127 ms, got {stmin}")
        if isotp_timeout_s <= 0:
            raise TransportError("isotp_timeout_s must be positive")
        self.interface = interface
        # 15 characters, the limit of a Linux interface name, so can-utils can replay the log
        self.channel = channel or f"evtele-{uuid.uuid4().hex[:8]}"
        self._stmin = stmin
        self._isotp_timeout_ms = max(1, round(isotp_timeout_s * 1000))
        self._tmpdir: tempfile.TemporaryDirectory[str] | None = None
        if log_path is None:
            self._tmpdir = tempfile.TemporaryDirectory(prefix="evtele-can-")
            self.log_path = Path(self._tmpdir.name) / "can.log"
        else:
            self.log_path = Path(log_path)
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._monitor: _BusMonitor | None = None
        self._idle_since: float | None = None
        self._idle_progress = -1
        try:
            self._monitor = _BusMonitor(self, self.log_path)
            for side in ("robot", "operator"):
                self._endpoints[side] = CanEndpoint(self, side)  # type: ignore[arg-type]
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------ plumbing
    def _open_bus(self) -> can.BusABC:
        kwargs: dict[str, Any] = {
            "interface": self.interface,
            "channel": self.channel,
            "receive_own_messages": False,
            "fd": self.link_model.timing.fd,
            "ignore_config": True,
        }
        if self.interface == "virtual":
            # Unbounded: a full queue would block the sender; a notifier drains every bus here.
            kwargs["rx_queue_size"] = 0
            kwargs["protocol"] = (
                can.CanProtocol.CAN_FD if self.link_model.timing.fd else can.CanProtocol.CAN_20
            )
        try:
            return can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise TransportError(
                f"cannot open CAN interface {self.interface!r} channel {self.channel!r}: {err}"
            ) from err

    def _isotp_params(self) -> dict[str, Any]:
        timing = self.link_model.timing
        return {
            "stmin": self._stmin,
            "blocksize": self.link_model.blocksize,
            "tx_data_length": 64 if timing.fd else 8,
            "tx_data_min_length": 8,
            "tx_padding": PAD_BYTE,
            "can_fd": timing.fd,
            "bitrate_switch": timing.fd and timing.brs,
            "max_frame_size": self.max_message_bytes,
            "rx_flowcontrol_timeout": self._isotp_timeout_ms,
            "rx_consecutive_frame_timeout": self._isotp_timeout_ms,
            "wftmax": 0,
            "blocking_send": False,
            "logger_name": _ISOTP_LOGGER,
        }

    def _frame_totals(self) -> dict[str, tuple[int, float]]:
        if self._monitor is None:
            return super()._frame_totals()
        self._wait_monitor()
        return self._monitor.totals()

    def _wait_monitor(self, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while (
            self._monitor is not None
            and not self._monitor.drained()
            and time.monotonic() < deadline
        ):
            time.sleep(0.001)

    def _link_idle(self) -> bool:
        # Called repeatedly by sync(). Idle once no endpoint is sending, every frame on the
        # bus has been read (on the virtual bus: the receive queues are empty) and processed
        # by every ISO-TP stack, no completed payload waits or is being decoded, and that has
        # held for a short while with no new frame. A half-received transfer whose sender has
        # stopped will not complete (a hostile first frame, a killed transfer), so it does
        # not count. The short while covers the few instructions in which a thread holds a
        # frame that no counter shows yet (a stack between its last state change and its bus
        # write, a notifier between its read and its listeners). On SocketCAN, whose queues
        # are not visible, a quiet bus stands in for empty queues.
        assert self._monitor is not None
        now = time.monotonic()
        eps = [ep for ep in self._endpoints.values() if isinstance(ep, CanEndpoint)]
        sending = any(ep._tx_stack.transmitting() or ep._rcpt_tx_stack.transmitting() for ep in eps)
        unfinished = any(ep.unfinished() for ep in eps)
        queues = [getattr(ep.bus, "queue", None) for ep in eps]
        if all(q is not None for q in queues):
            unread = any(q.qsize() for q in queues)  # type: ignore[union-attr]
            quiet_needed = _SETTLE_S
        else:
            unread = now - self._monitor.last_frame < _QUIET_S
            quiet_needed = _QUIET_S
        progress = sum(s.frames_in for ep in eps for s in ep._stacks)
        if sending or unfinished or unread or progress != self._idle_progress:
            self._idle_since = None
            self._idle_progress = progress
            return False
        if self._idle_since is None:
            self._idle_since = now
        return now - self._idle_since >= quiet_needed

    # ------------------------------------------------------------ public
    def wait_quiet(self, quiet_s: float = 0.05, timeout_s: float = 5.0) -> bool:
        """Wait until no endpoint is sending, each has read what its bus holds, and no frame
        has been seen for ``quiet_s``; False if that did not happen within ``timeout_s``."""
        assert self._monitor is not None
        endpoints = [ep for ep in self._endpoints.values() if isinstance(ep, CanEndpoint)]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sending = any(
                ep._tx_stack.transmitting() or ep._rcpt_tx_stack.transmitting() for ep in endpoints
            )
            unread = any(
                # virtual buses only: BusABC declares no queue (the getattr guards it)
                getattr(ep.bus, "queue", None) and ep.bus.queue.qsize()  # type: ignore[attr-defined]
                for ep in endpoints
            )
            if (
                not sending
                and not unread
                and time.monotonic() - self._monitor.last_frame >= quiet_s
            ):
                return True
            time.sleep(min(quiet_s / 2, 0.01))
        return False

    def write_artifacts(self, out_dir: str | Path) -> list[Path]:
        """Write the candump log as ``out_dir/can.log`` (unless it is logged there live)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        target = out / "can.log"
        if self._monitor is not None:
            self._wait_monitor()
            self._monitor.flush()
        if target.resolve() != self.log_path.resolve():
            shutil.copyfile(self.log_path, target)
        return [target]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        # endpoints first, so nothing new goes on the bus; then the monitor, once it has logged all
        _in_parallel([ep._close for ep in self._endpoints.values()])
        if self._monitor is not None:
            self._wait_monitor()
            self._monitor.close()
