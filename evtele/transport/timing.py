"""CAN bit-timing model: how long a frame, a message and an episode occupy the bus.

The model (written out in ``interfaces/PROTOCOL.md``, "Bus-time model") counts
the bits of each frame as ISO 11898-1 lays them out, with worst-case bit
stuffing, and divides by the bit rate of the phase they are sent in.

Classic CAN, 11-bit identifier, n data bytes::

    stuffed region  g = 34 + 8n  (SOF, ID, RTR, IDE, r0, DLC, data, CRC-15)
    stuff bits      floor((g - 1) / 4)                    (worst case)
    fixed tail      13           (CRC delimiter, ACK, ACK delimiter, EOF 7, IFS 3)
    n = 8 gives 135 bits; a 29-bit identifier adds 20 (g = 54 + 8n), giving 160.

CAN FD, 11-bit identifier, n in {0..8, 12, ..., 64}::

    arbitration phase (nominal rate)  SOF, ID, RRS, IDE, FDF, res, BRS = 17 bits
                                      + floor(16 / 4) = 4 stuff bits
                                      + CRC delimiter, ACK, ACK delimiter, EOF, IFS = 13
    data phase (data rate if BRS)     ESI, DLC, data = 5 + 8n
                                      + floor((22 + 8n - 1) / 4) - 4 stuff bits
                                      + stuff count 4 + CRC 17 (n <= 16) or 21
                                      + fixed stuff bits 6 (CRC-17) or 7 (CRC-21)

Times are in seconds; bus load is bus time over the episode's duration.
Everything here is a pure function, importable without python-can, so the
simulator and ``tools/bench_bus.py`` can use it too.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal

from evtele.transport.segmentation import IsoTpProfile, fd_frame_length

__all__ = [
    "ACK_FRAME_BYTES",
    "CanBitTiming",
    "LinkModel",
    "MessageCost",
    "TrafficCost",
    "bus_load",
    "traffic_cost",
    "classic_frame_bits",
    "fd_frame_bits",
]

ACK_FRAME_BYTES = 8
Stuffing = Literal["worst", "none"]


def _stuff_bits(region_bits: int, stuffing: Stuffing) -> int:
    # A stuff bit follows 5 equal bits and itself starts the next run, so at
    # worst one every 4 bits after the first.
    return (region_bits - 1) // 4 if stuffing == "worst" else 0


def classic_frame_bits(
    n: int, *, extended_id: bool = False, stuffing: Stuffing = "worst", ifs_bits: int = 3
) -> int:
    """Bits of a classic CAN data frame with ``n`` (0..8) data bytes, interframe space included."""
    if not 0 <= n <= 8:
        raise ValueError(f"a classic CAN frame has 0..8 data bytes, not {n}")
    g = (54 if extended_id else 34) + 8 * n
    return g + _stuff_bits(g, stuffing) + 10 + ifs_bits


def fd_frame_bits(
    n: int, *, extended_id: bool = False, stuffing: Stuffing = "worst", ifs_bits: int = 3
) -> tuple[int, int]:
    """``(arbitration-phase bits, data-phase bits)`` of a CAN FD frame with ``n`` data bytes.

    ``n`` is rounded up to the next valid CAN FD length (the frame is padded).
    """
    n = fd_frame_length(n)
    arb = 36 if extended_id else 17  # SOF .. BRS (SRR, IDE and the 18-bit extension if extended)
    data = 5 + 8 * n  # ESI, DLC, data
    arb_stuff = _stuff_bits(arb, stuffing)
    data_stuff = _stuff_bits(arb + data, stuffing) - arb_stuff
    crc = 17 if n <= 16 else 21
    fixed_stuff = 6 if n <= 16 else 7
    nominal = arb + arb_stuff + 10 + ifs_bits
    return nominal, data + data_stuff + 4 + crc + fixed_stuff


@dataclass(frozen=True)
class CanBitTiming:
    """Bit rates and frame format of a CAN bus.

    ``bitrate`` is the nominal (arbitration) rate in bit/s; with ``fd`` and
    ``brs`` the data phase runs at ``data_bitrate``. ``ifs_bits`` is the
    interframe space counted per frame; ``stuffing`` is ``"worst"`` (the
    default, an upper bound) or ``"none"`` (a lower bound).
    """

    bitrate: int = 500_000
    data_bitrate: int = 2_000_000
    fd: bool = False
    brs: bool = True
    extended_id: bool = False
    stuffing: Stuffing = "worst"
    ifs_bits: int = 3

    def __post_init__(self) -> None:
        if self.bitrate <= 0 or self.data_bitrate <= 0:
            raise ValueError("bit rates must be positive")
        if self.stuffing not in ("worst", "none"):
            raise ValueError("stuffing must be 'worst' or 'none'")
        if self.ifs_bits < 0:
            raise ValueError("ifs_bits must be >= 0")

    def frame_time_s(self, n: int, *, fd: bool | None = None, brs: bool | None = None) -> float:
        """Bus time of one frame with ``n`` data bytes (``fd``/``brs`` default to the bus's)."""
        fd = self.fd if fd is None else fd
        if not fd:
            bits = classic_frame_bits(
                n, extended_id=self.extended_id, stuffing=self.stuffing, ifs_bits=self.ifs_bits
            )
            return bits / self.bitrate
        nominal, data = fd_frame_bits(
            n, extended_id=self.extended_id, stuffing=self.stuffing, ifs_bits=self.ifs_bits
        )
        switch = self.brs if brs is None else brs
        return nominal / self.bitrate + data / (self.data_bitrate if switch else self.bitrate)


@dataclass(frozen=True)
class MessageCost:
    """What one message costs on the bus: all of its frames (data, flow control, ack)."""

    payload_bytes: int
    frames: int
    bus_time_s: float


@dataclass(frozen=True)
class LinkModel:
    """Frames and bus time of whole messages: bit timing + ISO-TP profile + acks."""

    timing: CanBitTiming = field(default_factory=CanBitTiming)
    blocksize: int = 0
    acks: bool = True

    @property
    def profile(self) -> IsoTpProfile:
        return IsoTpProfile(fd=self.timing.fd, blocksize=self.blocksize)

    def cost(self, payload_bytes: int) -> MessageCost:
        """Cost of an ``payload_bytes``-byte estimate or policy, its ack included if ``acks``."""
        groups, fc = self.profile.frame_lengths(payload_bytes)
        frames = sum(count for _, count in groups) + fc
        time_s = sum(count * self.timing.frame_time_s(length) for length, count in groups)
        time_s += fc * self.timing.frame_time_s(8)
        if self.acks:
            frames += 1
            time_s += self.timing.frame_time_s(ACK_FRAME_BYTES)
        return MessageCost(payload_bytes, frames, time_s)


def bus_load(bus_time_s: float, duration_s: float) -> float:
    """Fraction of ``duration_s`` the bus is busy; above 1 the traffic cannot fit."""
    if duration_s <= 0:
        raise ValueError("the episode duration must be positive")
    return bus_time_s / duration_s


@dataclass(frozen=True)
class TrafficCost:
    """Bus use of an episode's messages on one bus (see :func:`traffic_cost`)."""

    messages_est: int
    messages_ctrl: int
    payload_bytes_est: int
    payload_bytes_ctrl: int
    frames_est: int
    frames_ctrl: int
    bus_time_est_s: float
    bus_time_ctrl_s: float
    bus_load: float  # (bus_time_est_s + bus_time_ctrl_s) / duration
    longest_message_s: float  # bus time of the largest single message


def traffic_cost(
    model: LinkModel, est_bytes: Iterable[int], ctrl_bytes: Iterable[int], duration_s: float
) -> TrafficCost:
    """Cost of sending estimates of sizes ``est_bytes`` and policies of sizes ``ctrl_bytes``.

    Sizes of 0 are skipped, so the episode arrays ``bytes_est_msg`` [K] and
    ``bytes_ctrl_msg`` [C] (0 where nothing was sent) can be passed as they are.
    """
    totals = {}
    longest = 0.0
    for kind, sizes in (("est", est_bytes), ("ctrl", ctrl_bytes)):
        n = payload = frames = 0
        time_s = 0.0
        cache: dict[int, MessageCost] = {}
        for size in sizes:
            size = int(size)
            if size <= 0:
                continue
            cost = cache.get(size) or cache.setdefault(size, model.cost(size))
            n, payload, frames = n + 1, payload + size, frames + cost.frames
            time_s += cost.bus_time_s
            longest = max(longest, cost.bus_time_s)
        totals[kind] = (n, payload, frames, time_s)
    (ne, be, fe, te), (nc, bc, fc, tc) = totals["est"], totals["ctrl"]
    return TrafficCost(ne, nc, be, bc, fe, fc, te, tc, bus_load(te + tc, duration_s), longest)
