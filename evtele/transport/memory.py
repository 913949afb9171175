"""In-process transport: the encoded bytes go straight to the peer.

The bytes pass through the same :class:`~evtele.wire.Codec` as on CAN, so
float32 rounding and every rejection rule are identical; only the bus is
missing. Delivery is synchronous (``send`` returns after the peer has decoded
the message), so :meth:`~evtele.transport.base.Transport.sync` returns at once.

Frames and bus time in :meth:`stats` come from the link model: what the same
traffic would have cost on the CAN bus described by ``fd``/``bitrate``/
``data_bitrate``. That lets sweeps run on this fast transport and still report
bus load.
"""

from __future__ import annotations

import threading

from evtele.errors import TransportError
from evtele.transport.base import (
    DEFAULT_MAX_MESSAGE_BYTES,
    SIDES,
    Endpoint,
    Side,
    Transport,
    bus_timing,
)
from evtele.transport.timing import Stuffing
from evtele.wire import FloatFormat

__all__ = ["MemoryTransport", "MemoryEndpoint"]


class MemoryEndpoint(Endpoint):
    """An endpoint whose peer is another object in the same process."""

    _peer: MemoryEndpoint

    def _transmit(self, data: bytes) -> None:
        transport = self._transport
        assert isinstance(transport, MemoryTransport)
        with transport._wire_lock:
            self._peer._on_payload(bytes(data))

    def _transmit_ack(self, data: bytes) -> None:
        self._peer._on_ack_bytes(bytes(data))


class MemoryTransport(Transport):
    """The ``memory`` transport. Options as :class:`~evtele.transport.base.Transport`, plus
    the modelled bus: ``fd``, ``bitrate``, ``data_bitrate``, ``brs``, ``stuffing``, ``ifs_bits``."""

    name = "memory"
    bus_time_source = "model"

    def __init__(
        self,
        *,
        float_format: FloatFormat = "float32",
        acks: bool = True,
        fd: bool = False,
        bitrate: int = 500_000,
        data_bitrate: int = 2_000_000,
        brs: bool = True,
        stuffing: Stuffing = "worst",
        ifs_bits: int = 3,
        blocksize: int = 0,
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
        self._wire_lock = threading.RLock()
        robot, operator = MemoryEndpoint(self, "robot"), MemoryEndpoint(self, "operator")
        robot._peer, operator._peer = operator, robot
        self._endpoints = {"robot": robot, "operator": operator}

    def inject(self, side: Side, data: bytes, *, ack: bool = False) -> None:
        """Hand raw ``data`` to the ``side`` endpoint as if it had come over the link.

        For tests of the receive path: whatever ``data`` is, the endpoint
        either accepts it or counts a rejection. ``ack=True`` delivers it as
        an acknowledgement frame instead of a message payload.
        """
        if side not in SIDES:
            raise TransportError(f"unknown side {side!r}; the sides are {', '.join(SIDES)}")
        endpoint = self._endpoints[side]
        with self._wire_lock:
            if ack:
                endpoint._on_ack_bytes(bytes(data))
            else:
                endpoint._on_payload(bytes(data))
