"""The transport interface: a link with a robot endpoint and an operator endpoint.

A :class:`Transport` owns the codec, the accounting and the bookkeeping that
:meth:`Transport.sync` needs; an :class:`Endpoint` is one side of the link
(Fig. 3: the robot sends estimates, the operator sends policies). The base
classes own the public loop -- sequence numbers, encoding, what the peer will
decode, rejection counting, acknowledgements -- and a subclass only fills the
hooks that move bytes (:meth:`Endpoint._transmit`, :meth:`Endpoint._transmit_ack`)
and reports its frames (:meth:`Transport._frame_totals`).

Nothing that arrives can crash an endpoint: bytes that fail to decode, come on
the wrong channel or repeat the last sequence number are dropped and counted
under a reason (:attr:`Transport.rejections`).
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections import Counter, deque
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar, Literal, TypeAlias

from evtele.errors import TransportError
from evtele.transport.timing import CanBitTiming, LinkModel, bus_load
from evtele.wire import (
    AckMsg,
    Codec,
    EstimateMsg,
    FloatFormat,
    MsgType,
    PolicyMsg,
    ReceiptMsg,
    WireFormatError,
)

__all__ = [
    "SIDES",
    "Side",
    "Kind",
    "Endpoint",
    "Transport",
    "SendRecord",
    "Rejections",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "SeqWindow",
]

Side: TypeAlias = Literal["robot", "operator"]
Kind: TypeAlias = Literal["est", "ctrl"]  # robot -> operator, operator -> robot
SIDES: tuple[Side, Side] = ("robot", "operator")
DEFAULT_MAX_MESSAGE_BYTES = 1 << 24  # 16 MiB; a UR5 policy over 2000 steps in float64 is 1.2 MB

_SENDS: dict[str, Kind] = {"robot": "est", "operator": "ctrl"}
_MSG_CLASS: dict[Kind, type] = {"est": EstimateMsg, "ctrl": PolicyMsg}
_MSG_TYPE: dict[Kind, MsgType] = {"est": MsgType.ESTIMATE, "ctrl": MsgType.POLICY}
_ACK_TYPE: dict[Kind, MsgType] = {"est": MsgType.ACK_ESTIMATE, "ctrl": MsgType.ACK_POLICY}
# the receipt a side sends confirms what it receives
_RECEIPT_TYPE: dict[Kind, MsgType] = {
    "est": MsgType.RECEIPT_ESTIMATE,
    "ctrl": MsgType.RECEIPT_POLICY,
}
SEQ_WINDOW = 64  # sequence numbers a receiver remembers (PROTOCOL.md, "Sequence numbers")


class SeqWindow:
    """Which 16-bit sequence numbers a receiver has accepted (serial-number arithmetic).

    A number ahead of the newest (by 1 .. 32767, modulo 2^16) is new; one up to
    :data:`SEQ_WINDOW` behind it is accepted once (a message overtaken on the
    way) and a repeat of it is a ``duplicate``; anything further behind is
    ``stale``.
    """

    def __init__(self, size: int = SEQ_WINDOW) -> None:
        self.size = int(size)
        self._newest: int | None = None
        self._seen: set[int] = set()

    def check(self, seq: int) -> str | None:
        """``None`` if ``seq`` is to be accepted (and remembers it), else the reason."""
        if self._newest is None:
            self._newest = seq
            self._seen = {seq}
            return None
        ahead = (seq - self._newest) & 0xFFFF
        if ahead == 0:
            return "duplicate"
        if ahead < 0x8000:
            self._newest = seq
            self._seen = {s for s in self._seen if ((seq - s) & 0xFFFF) < self.size}
            self._seen.add(seq)
            return None
        behind = (self._newest - seq) & 0xFFFF
        if behind >= self.size:
            return "stale"
        if seq in self._seen:
            return "duplicate"
        self._seen.add(seq)
        return None


def bus_timing(**params: Any) -> CanBitTiming:
    """The :class:`CanBitTiming` of a transport's options; bad values are a TransportError."""
    try:
        return CanBitTiming(**params)
    except ValueError as err:
        raise TransportError(f"invalid bus timing: {err}") from err


@dataclass(frozen=True)
class SendRecord:
    """Accounting of one sent message (frames and bus time from the link model)."""

    kind: Kind
    seq: int
    step: int  # the estimate's step, or the policy's k0
    payload_bytes: int
    frames: int  # data + flow-control frames, plus the ack frame if acks are on
    bus_time_s: float
    what: str = ""  # "estimate", "policy" or "receipt"


class Rejections:
    """Thread-safe counter of rejected input, by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, reason: str, n: int = 1) -> None:
        with self._lock:
            self._counts[reason] += n

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def by_reason(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))


class _Ledger:
    """Messages sent and not yet delivered (or, with acks, not yet acknowledged)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self._pending: dict[tuple[Kind, int], str] = {}  # -> "sent" | "delivered"

    def sent(self, kind: Kind, seq: int) -> None:
        with self.cond:
            self._pending[(kind, seq)] = "sent"

    def delivered(self, kind: Kind, seq: int, need_ack: bool) -> None:
        with self.cond:
            if (kind, seq) in self._pending:
                if need_ack:
                    self._pending[(kind, seq)] = "delivered"
                else:
                    del self._pending[(kind, seq)]
            self.cond.notify_all()

    def acked(self, kind: Kind, seq: int) -> bool:
        with self.cond:
            known = self._pending.pop((kind, seq), None) is not None
            self.cond.notify_all()
            return known

    def pending(self) -> dict[tuple[Kind, int], str]:
        with self.cond:
            return dict(self._pending)

    def forget(self, keys: list[tuple[Kind, int]]) -> None:
        with self.cond:
            for key in keys:
                self._pending.pop(key, None)

    def wait(self, timeout_s: float) -> None:
        with self.cond:
            if self._pending:
                self.cond.wait(timeout_s)


class Endpoint(ABC):
    """One side of the link: the robot sends EstimateMsg, the operator PolicyMsg."""

    def __init__(self, transport: Transport, side: Side) -> None:
        self.side: Side = side
        self.sends: Kind = _SENDS[side]
        self.receives: Kind = "ctrl" if self.sends == "est" else "est"
        self._transport = transport
        self._send_lock = threading.Lock()
        self._inbox_lock = threading.Lock()
        self._inbox: deque[EstimateMsg | PolicyMsg | ReceiptMsg] = deque()
        self._next_seq = 0
        self._window = SeqWindow()
        self.last_sent: SendRecord | None = None

    # ----------------------------------------------------------- public API
    def send(
        self, msg: EstimateMsg | PolicyMsg | ReceiptMsg
    ) -> EstimateMsg | PolicyMsg | ReceiptMsg:
        """Send ``msg``; returns the message exactly as the peer decodes it.

        The robot sends estimates and receipts of policies, the operator
        policies and receipts of estimates.

        The returned message is what went over the wire (e.g. rounded to
        float32, covariance symmetrised from its upper triangle); a node
        keeps that, not its own ``msg``, so both sides hold the same thing.
        Non-blocking: use :meth:`Transport.sync` to wait for delivery.
        """
        expected = _MSG_CLASS[self.sends]
        is_receipt = isinstance(msg, ReceiptMsg) and msg.msg_type == _RECEIPT_TYPE[self.receives]
        if not (isinstance(msg, expected) or is_receipt):
            raise TransportError(
                f"the {self.side} endpoint sends {expected.__name__} and receipts of "
                f"{_MSG_TYPE[self.receives].name.lower()}s, not {type(msg).__name__}"
            )
        t = self._transport
        t._check_open()
        size = t.codec.encoded_size(msg)
        if size > t.max_message_bytes:
            raise TransportError(
                f"{type(msg).__name__} of {size} bytes exceeds "
                f"max_message_bytes={t.max_message_bytes}"
            )
        with self._send_lock:
            seq = self._next_seq
            data, received = t.codec.roundtrip(msg, seq)
            data = t._protect(self.side, data)  # issue 11: every transmission, fresh MAC
            self._next_seq = (seq + 1) & 0xFFFF
            cost = t.link_model.cost(len(data))
            if isinstance(msg, ReceiptMsg):
                kind, step, what = self.receives, msg.step, "receipt"
            else:
                kind, what = self.sends, "estimate" if self.sends == "est" else "policy"
                step = msg.step if isinstance(msg, EstimateMsg) else msg.k0
            record = SendRecord(kind, seq, step, len(data), cost.frames, cost.bus_time_s, what)
            t._record(record, self.sends)
            self.last_sent = record
            if is_receipt:
                self._transmit_receipt(data)
            else:
                self._transmit(data)
        assert isinstance(received, EstimateMsg | PolicyMsg | ReceiptMsg)
        return received

    def receive(self) -> list[EstimateMsg | PolicyMsg | ReceiptMsg]:
        """Everything that has arrived since the last call, oldest first (non-blocking)."""
        with self._inbox_lock:
            out = list(self._inbox)
            self._inbox.clear()
        return out

    # ------------------------------------------------- hooks for subclasses
    @abstractmethod
    def _transmit(self, data: bytes) -> None:
        """Put one encoded estimate/policy on the link towards the peer."""

    def _transmit_receipt(self, data: bytes) -> None:
        """Put one encoded receipt on the link (by default the way estimates/policies go)."""
        self._transmit(data)

    @abstractmethod
    def _transmit_ack(self, data: bytes) -> None:
        """Put one encoded acknowledgement on the link towards the peer."""

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Release what the endpoint holds (threads, buses)."""

    # ------------------------------------------ called when bytes arrive
    def _on_payload(self, data: bytes) -> None:
        """A complete estimate/policy payload arrived for this endpoint."""
        t = self._transport
        inner = t._verify(self.side, data)  # authenticate before anything is parsed
        if inner is None:
            return
        try:
            packet = t.codec.unpack(inner)
        except WireFormatError as err:
            t.rejections.add(err.reason)
            return
        receipt = packet.msg_type == _RECEIPT_TYPE[self.sends]
        if packet.msg_type != _MSG_TYPE[self.receives] and not receipt:
            t.rejections.add("wrong_type")
            return
        verdict = self._window.check(packet.seq)
        if verdict is not None:
            # A repeat (e.g. a retransmission after a lost ack): confirm, do not deliver twice.
            t.rejections.add(verdict)
            if verdict == "duplicate":
                self._ack(packet.seq)
            return
        assert isinstance(packet.msg, EstimateMsg | PolicyMsg | ReceiptMsg)
        with self._inbox_lock:
            self._inbox.append(packet.msg)
        t._ledger.delivered(self.receives, packet.seq, need_ack=t.acks)  # keyed by sender
        self._ack(packet.seq)

    def _ack(self, seq: int) -> None:
        t = self._transport
        if t.acks:
            ack = t.codec.encode(AckMsg(_MSG_TYPE[self.receives], seq))
            self._transmit_ack(t._protect(self.side, ack))

    def _on_ack_bytes(self, data: bytes) -> None:
        """An acknowledgement frame arrived for this endpoint."""
        t = self._transport
        inner = t._verify(self.side, data)
        if inner is None:
            return
        try:
            packet = t.codec.unpack(inner)
        except WireFormatError as err:
            t.rejections.add(err.reason)
            return
        if packet.msg_type != _ACK_TYPE[self.sends]:
            t.rejections.add("wrong_type")
            return
        if not t._ledger.acked(self.sends, packet.seq):
            t.rejections.add("unexpected_ack")


class Transport(ABC):
    """A link between a robot endpoint and an operator endpoint.

    Options common to all transports: ``float_format`` ("float32" or
    "float64", what the codec writes), ``acks`` (the receiver acknowledges
    every accepted message), ``max_message_bytes`` (larger messages are
    refused by the sender and by the receiver), and the link model used for
    accounting (``timing``, ``blocksize``).
    """

    name: ClassVar[str]
    #: "model": frames and bus time come from the link model; "observed": counted on the bus.
    bus_time_source: ClassVar[str] = "model"

    def __init__(
        self,
        *,
        float_format: FloatFormat = "float32",
        acks: bool = True,
        timing: CanBitTiming | None = None,
        blocksize: int = 0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        try:
            self.codec = Codec(float_format)
        except WireFormatError as err:
            raise TransportError(str(err)) from err
        if not 0 <= blocksize <= 0xFF:
            raise TransportError(f"blocksize must be 0..255, got {blocksize}")
        self.link_model = LinkModel(timing or CanBitTiming(), blocksize=blocksize, acks=acks)
        self.max_message_bytes = int(max_message_bytes)
        self.rejections = Rejections()
        self._ledger = _Ledger()
        self._records_lock = threading.Lock()
        self._records: list[SendRecord] = []
        self._endpoints: dict[str, Endpoint] = {}
        self._closed = False
        self.security: Any = None  # evtele.security.session.LinkSecurity, set_security()

    @property
    def acks(self) -> bool:
        return self.link_model.acks

    # ------------------------------------------------ authentication (issue 11)
    def set_security(self, security: Any) -> None:
        """Authenticate every message from now on (``interfaces/PROTOCOL.md`` section 18).

        ``security`` is a :class:`~evtele.security.session.LinkSecurity`
        (``None``: unauthenticated). Call it before the link is built and
        before anything is sent.

        An authenticated ACK is 20 bytes: on CAN FD one 24-byte frame, on
        classic CAN no longer one frame. There the acks are turned off; the
        receipts of protocol v2, authenticated like every message, confirm
        each estimate and policy instead.
        """
        self.security = security
        if security is not None and not self.link_model.timing.fd and self.link_model.acks:
            self.link_model = replace(self.link_model, acks=False)

    @property
    def auth_overhead(self) -> int:
        """Bytes that authentication adds to every message (0 without a key)."""
        return 0 if self.security is None else int(self.security.overhead_bytes)

    def wire_size(self, msg: Any) -> int:
        """Bytes of ``msg`` on the link: the encoded message plus its MAC and freshness."""
        return self.codec.encoded_size(msg) + self.auth_overhead

    def _protect(self, side: str, data: bytes) -> bytes:
        sec = self.security
        if sec is None:
            return data
        from evtele.security.secoc import KIND_OF_TYPE

        return sec.side(side).protect(data, KIND_OF_TYPE[data[1]])

    def _verify(self, side: str, data: bytes) -> bytes | None:
        """The inner message, or ``None`` after counting why it was rejected."""
        sec = self.security
        if sec is None:
            return data
        from evtele.security.secoc import TRAILER_BYTES, AuthError, kind_of

        ep = sec.side(side)
        kind = kind_of(data)
        if kind is None or kind not in ep._receives:
            # no kind this side receives: no MAC can be valid for it
            self.rejections.add("malformed" if len(data) <= TRAILER_BYTES + 1 else "auth_failed")
            return None
        try:
            return ep.verify(data, kind)
        except AuthError as err:
            self.rejections.add(err.reason)
            return None

    @property
    def float_format(self) -> FloatFormat:
        return self.codec.float_format

    @property
    def records(self) -> tuple[SendRecord, ...]:
        """One :class:`SendRecord` per message sent so far, in sending order."""
        with self._records_lock:
            return tuple(self._records)

    def endpoint(self, side: Side) -> Endpoint:
        """The ``"robot"`` or ``"operator"`` endpoint (the same object on every call)."""
        if side not in SIDES:
            raise TransportError(f"unknown side {side!r}; the sides are {', '.join(SIDES)}")
        return self._endpoints[side]

    def sync(self, timeout_s: float = 10.0) -> None:
        """Lockstep barrier: return once every message sent so far is delivered or rejected.

        With acks on, delivered means acknowledged too, so the accounting is
        complete when this returns. A message that the link lost or the
        receiver rejected is counted under ``"lost"`` once the link has gone
        idle. What is still pending after ``timeout_s`` (a bus kept busy by a
        hostile participant, say) is counted under ``"sync_timeout"``: a run
        is never aborted because of the bus.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            pending = self._ledger.pending()
            if not pending:
                return
            if self._link_idle():
                pending = self._ledger.pending()
                for state in pending.values():
                    self.rejections.add("lost" if state == "sent" else "ack_lost")
                self._ledger.forget(list(pending))
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.rejections.add("sync_timeout", len(pending))
                self._ledger.forget(list(pending))
                return
            self._ledger.wait(min(remaining, 0.02))

    def stats(self, episode_duration_s: float | None = None) -> dict[str, Any]:
        """Episode accounting (the summary.json transport keys and a few more).

        ``frames_est``/``bus_time_est_s`` cover the robot-to-operator link
        (estimate frames, their flow control and acks), ``*_ctrl`` the
        operator-to-robot link. ``bus_load`` is their bus time over
        ``episode_duration_s`` (``None`` without a duration). ``rejected``
        is the number of rejected inputs, ``rejected_by_reason`` its breakdown.
        """
        totals = self._frame_totals()
        records = self.records
        bus_time = totals["est"][1] + totals["ctrl"][1]
        timing = self.link_model.timing
        return {
            "transport": self.name,
            "float_format": self.float_format,
            "frames_est": totals["est"][0],
            "frames_ctrl": totals["ctrl"][0],
            "bus_time_est_s": totals["est"][1],
            "bus_time_ctrl_s": totals["ctrl"][1],
            "bus_load": None
            if episode_duration_s is None
            else bus_load(bus_time, episode_duration_s),
            "rejected": self.rejections.total,
            "rejected_by_reason": self.rejections.by_reason(),
            "messages_est": sum(r.what == "estimate" for r in records),
            "messages_ctrl": sum(r.what == "policy" for r in records),
            "messages_receipt": sum(r.what == "receipt" for r in records),
            "payload_bytes_est": sum(r.payload_bytes for r in records if r.what == "estimate"),
            "payload_bytes_ctrl": sum(r.payload_bytes for r in records if r.what == "policy"),
            "frames_other": totals["other"][0],
            "bus_time_other_s": totals["other"][1],
            "bus_time_source": self.bus_time_source,
            "fd": timing.fd,
            "bitrate": timing.bitrate,
            "data_bitrate": timing.data_bitrate if timing.fd else None,
            "acks": self.acks,
            "episode_duration_s": episode_duration_s,
        }

    def write_artifacts(self, out_dir: str | Path) -> list[Path]:
        """Write what the transport recorded into ``out_dir``; returns the files written."""
        return []

    def close(self) -> None:
        """Stop the endpoints and release their resources; idempotent."""
        if self._closed:
            return
        self._closed = True
        for ep in self._endpoints.values():
            ep._close()

    def __enter__(self) -> Transport:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------- hooks for subclasses
    def _frame_totals(self) -> dict[str, tuple[int, float]]:
        """``{"est"|"ctrl"|"other": (frames, bus_time_s)}``; by default from the link model."""
        totals = {"est": [0, 0.0], "ctrl": [0, 0.0], "other": [0, 0.0]}
        for r in self.records:
            totals[r.kind][0] += r.frames
            totals[r.kind][1] += r.bus_time_s
        return {k: (int(v[0]), float(v[1])) for k, v in totals.items()}

    def _link_idle(self) -> bool:
        """True when nothing more can arrive (what is still pending is lost)."""
        return True

    # ------------------------------------------------------------ helpers
    def _check_open(self) -> None:
        if self._closed:
            raise TransportError(f"the {self.name} transport is closed")

    def _record(self, record: SendRecord, channel: Kind) -> None:
        """Keep ``record``; ``channel`` is the sender's (its sequence numbers are its own)."""
        with self._records_lock:
            self._records.append(record)
        self._ledger.sent(channel, record.seq)
