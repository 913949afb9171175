"""Reassemble the messages of a CAN bus log (candump ``.log`` or any format python-can reads).

The reassembly is independent of can-isotp: it follows the segmentation
profile of ``interfaces/PROTOCOL.md`` (:class:`~evtele.transport.segmentation.Reassembler`)
and decodes payloads with :class:`~evtele.wire.Codec`. Frames and payloads
that break the protocol are skipped and counted, never raised.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import can

from evtele.errors import TransportError
from evtele.transport import ids
from evtele.transport.segmentation import Reassembler
from evtele.wire import AckMsg, Codec, Message, MsgType, ReceiptMsg, WireFormatError

__all__ = ["LogEntry", "LogReadResult", "read_can_log", "read_can_log_entries"]

_DATA_IDS = {
    ids.EST_DATA: MsgType.ESTIMATE,
    ids.CTRL_DATA: MsgType.POLICY,
    ids.EST_RCPT: MsgType.RECEIPT_ESTIMATE,
    ids.CTRL_RCPT: MsgType.RECEIPT_POLICY,
}
_ACK_IDS = {ids.EST_ACK: MsgType.ACK_ESTIMATE, ids.CTRL_ACK: MsgType.ACK_POLICY}
_FC_IDS = {ids.EST_FC, ids.CTRL_FC, ids.EST_RCPT_FC, ids.CTRL_RCPT_FC}


@dataclass(frozen=True)
class LogEntry:
    """One message found in a log: when its last frame was seen, on which identifier."""

    timestamp: float
    can_id: int
    seq: int
    msg: Message


@dataclass
class LogReadResult:
    entries: list[LogEntry] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)
    frames: int = 0


def read_can_log_entries(path: str | Path, *, max_size: int = 1 << 24) -> LogReadResult:
    """All messages (acks included) of the log at ``path``, in bus order, with what was rejected."""
    path = Path(path)
    if not path.is_file():
        raise TransportError(f"no CAN log at {path}")
    codec = Codec()
    result = LogReadResult()
    assemblers = {can_id: Reassembler(max_size=max_size) for can_id in _DATA_IDS}
    try:
        reader = can.LogReader(str(path))
    except ValueError as err:
        raise TransportError(f"cannot read {path} as a CAN log: {err}") from err
    with reader:
        for frame in reader:
            result.frames += 1
            can_id = frame.arbitration_id
            if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
                result.rejected["unknown_id"] += 1
                continue
            data = bytes(frame.data)
            if can_id in _DATA_IDS:
                payload = assemblers[can_id].feed(data)
                expected = _DATA_IDS[can_id]
            elif can_id in _ACK_IDS:
                payload, expected = data, _ACK_IDS[can_id]
            elif can_id in _FC_IDS:
                continue
            else:
                result.rejected["unknown_id"] += 1
                continue
            if payload is None:
                continue
            try:
                packet = codec.unpack(payload)
            except WireFormatError as err:
                result.rejected[err.reason] += 1
                continue
            if packet.msg_type != expected:
                result.rejected["wrong_type"] += 1
                continue
            result.entries.append(LogEntry(float(frame.timestamp), can_id, packet.seq, packet.msg))
    for assembler in assemblers.values():
        result.rejected.update(assembler.errors)
        if assembler.busy:
            result.rejected["isotp_truncated_at_end"] += 1
    return result


def read_can_log(
    path: str | Path, *, include_acks: bool = False, include_receipts: bool = False
) -> list[Message]:
    """The estimates and policies in the log at ``path``, in bus order (acks and receipts
    too if asked).

    Every message appears as it was on the wire; a repeated sequence number
    (a retransmission) appears as often as it was sent.
    """
    entries = read_can_log_entries(path).entries
    return [
        e.msg
        for e in entries
        if (include_acks or not isinstance(e.msg, AckMsg))
        and (include_receipts or not isinstance(e.msg, ReceiptMsg))
    ]
