"""CAN arbitration identifiers of protocol version 2 (``interfaces/PROTOCOL.md``).

Lower identifiers win arbitration, so estimates (small, frequent) and all
flow control beat the long policy transfers.
"""

from __future__ import annotations

from typing import Final, Literal

__all__ = [
    "EST_DATA",
    "EST_FC",
    "EST_ACK",
    "CTRL_DATA",
    "CTRL_FC",
    "CTRL_ACK",
    "EST_RCPT",
    "EST_RCPT_FC",
    "CTRL_RCPT",
    "CTRL_RCPT_FC",
    "PROTOCOL_IDS",
    "link_of_id",
]

EST_DATA: Final = 0x110  # robot -> operator: ISO-TP frames of ESTIMATE messages
EST_FC: Final = 0x111  # operator -> robot: ISO-TP flow control for them
EST_ACK: Final = 0x112  # operator -> robot: ACK_ESTIMATE frames
CTRL_DATA: Final = 0x120  # operator -> robot: ISO-TP frames of POLICY messages
CTRL_FC: Final = 0x121  # robot -> operator: ISO-TP flow control for them
CTRL_ACK: Final = 0x122  # robot -> operator: ACK_POLICY frames
EST_RCPT: Final = 0x113  # operator -> robot: ISO-TP frames of RECEIPT_ESTIMATE messages
EST_RCPT_FC: Final = 0x114  # robot -> operator: ISO-TP flow control for them
# below every policy frame, so a receipt never waits for a policy stream to end
CTRL_RCPT: Final = 0x118  # robot -> operator: ISO-TP frames of RECEIPT_POLICY messages
CTRL_RCPT_FC: Final = 0x119  # operator -> robot: ISO-TP flow control for them

_LINK: Final[dict[int, Literal["est", "ctrl"]]] = {
    EST_DATA: "est",
    EST_FC: "est",
    EST_ACK: "est",
    CTRL_DATA: "ctrl",
    CTRL_FC: "ctrl",
    CTRL_ACK: "ctrl",
    EST_RCPT: "est",
    EST_RCPT_FC: "est",
    CTRL_RCPT: "ctrl",
    CTRL_RCPT_FC: "ctrl",
}
PROTOCOL_IDS: Final = frozenset(_LINK)


def link_of_id(can_id: int) -> Literal["est", "ctrl"] | None:
    """``"est"``/``"ctrl"`` for the protocol's identifiers, ``None`` for any other."""
    return _LINK.get(can_id)
