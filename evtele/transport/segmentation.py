"""ISO-TP (ISO 15765-2) segmentation as evtele uses it, in plain Python.

The live CAN transport lets can-isotp do the segmentation; this module is the
same profile written out as pure functions, so that

- the timing model can count the frames of a message without sending it,
- bus logs can be reassembled offline (:class:`Reassembler`),
- test vectors and the fuzz tests can produce exact frame sequences.

The profile (``interfaces/PROTOCOL.md``, "Segmentation"): normal 11-bit
addressing; TX_DL 8 (classic CAN) or 64 (CAN FD); every frame padded with
0xCC to at least 8 bytes and, on CAN FD, up to the next valid data length;
flow control with block size ``blocksize`` (0 = one FC per message) and
STmin 0; the 32-bit first-frame length escape for messages over 4095 bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = [
    "FD_LENGTHS",
    "PAD_BYTE",
    "IsoTpProfile",
    "Reassembler",
    "fd_frame_length",
]

#: The data lengths a CAN FD frame can have (DLC 0..15).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
PAD_BYTE = 0xCC
_MIN_FRAME = 8  # frames are padded to at least 8 bytes
_FF_SHORT_MAX = 0xFFF  # longest message whose length fits the 12-bit FF field


def fd_frame_length(n: int) -> int:
    """Smallest CAN FD data length >= ``n`` (``n`` <= 64)."""
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise ValueError(f"{n} bytes do not fit a CAN FD frame")


@dataclass(frozen=True)
class IsoTpProfile:
    """Frame layout of one ISO-TP link; ``fd`` selects TX_DL = 64, else 8."""

    fd: bool = False
    blocksize: int = 0

    @property
    def tx_dl(self) -> int:
        return 64 if self.fd else 8

    @property
    def sf_max(self) -> int:
        """Longest payload that goes as a single frame (7, or 62 on CAN FD)."""
        return self.tx_dl - (1 if self.tx_dl == 8 else 2)

    def frame_length(self, used: int) -> int:
        """Data length of a frame with ``used`` meaningful bytes, after padding."""
        if not self.fd:
            return _MIN_FRAME
        return max(_MIN_FRAME, fd_frame_length(used))

    def _ff_payload(self, n: int) -> int:
        return self.tx_dl - (2 if n <= _FF_SHORT_MAX else 6)

    def frame_lengths(self, n: int) -> tuple[list[tuple[int, int]], int]:
        """Frames of an ``n``-byte message without building them.

        Returns ``([(data_length, count), ...], fc_count)``: the sender's
        frames grouped by data length, and the number of flow-control frames
        the receiver answers with (each 8 bytes).
        """
        if n < 1:
            raise ValueError("an ISO-TP message has at least one byte")
        if n <= self.sf_max:
            pci = 1 if n <= 7 else 2
            return [(self.frame_length(pci + n), 1)], 0
        rest = n - self._ff_payload(n)
        per_cf = self.tx_dl - 1
        n_cf, last = divmod(rest, per_cf)
        groups = [(self.tx_dl, 1)]  # the first frame is always full
        if n_cf:
            groups.append((self.frame_length(1 + per_cf), n_cf))
        if last:
            groups.append((self.frame_length(1 + last), 1))
            n_cf += 1
        fc = 1 + ((n_cf - 1) // self.blocksize if self.blocksize else 0)
        return groups, fc

    def frame_count(self, n: int) -> int:
        """All frames of an ``n``-byte message: data frames plus flow control."""
        groups, fc = self.frame_lengths(n)
        return sum(count for _, count in groups) + fc

    def _pad(self, frame: bytes) -> bytes:
        return frame + bytes([PAD_BYTE]) * (self.frame_length(len(frame)) - len(frame))

    def segment(self, payload: bytes) -> list[bytes]:
        """The sender's frames (SF, or FF + CFs) for ``payload``, padded."""
        n = len(payload)
        if n < 1:
            raise ValueError("an ISO-TP message has at least one byte")
        if n <= self.sf_max:
            pci = bytes([n]) if n <= 7 else bytes([0x00, n])
            return [self._pad(pci + payload)]
        if n <= _FF_SHORT_MAX:
            pci = bytes([0x10 | (n >> 8), n & 0xFF])
        else:
            pci = bytes([0x10, 0x00]) + n.to_bytes(4)  # big-endian, as every ISO-TP length
        head = self._ff_payload(n)
        frames = [pci + payload[:head]]
        per_cf = self.tx_dl - 1
        for i, start in enumerate(range(head, n, per_cf)):
            frames.append(
                self._pad(bytes([0x20 | ((i + 1) & 0x0F)]) + payload[start : start + per_cf])
            )
        return frames

    def flow_control(self, status: int = 0, stmin: int = 0) -> bytes:
        """A flow-control frame: status 0 continue, 1 wait, 2 overflow."""
        return self._pad(bytes([0x30 | status, self.blocksize, stmin]))


@dataclass
class Reassembler:
    """Receive side of ISO-TP for one data identifier, tolerant of any input.

    :meth:`feed` takes one frame's data and returns a completed payload, or
    ``None``. Frames that break the protocol never raise: each is counted in
    :attr:`errors` under a reason (the same names the live transport uses),
    and the reassembler goes back to a state where the next valid first or
    single frame starts a new message.
    """

    max_size: int = 1 << 24
    errors: dict[str, int] = field(default_factory=dict)
    _buf: bytearray | None = field(default=None, repr=False)
    _expected: int = 0
    _next_sn: int = 0
    _rx_dl: int = 0

    def _error(self, reason: str) -> None:
        self.errors[reason] = self.errors.get(reason, 0) + 1

    @property
    def busy(self) -> bool:
        """True while a multi-frame message is half received."""
        return self._buf is not None

    def _interrupt(self) -> None:
        if self._buf is not None:
            self._error("isotp_interrupted")
            self._buf = None

    def feed(self, frame: bytes) -> bytes | None:
        if not frame:
            self._error("isotp_bad_frame")
            return None
        kind = frame[0] >> 4
        if kind == 0:
            return self._single(frame)
        if kind == 1:
            self._first(frame)
            return None
        if kind == 2:
            return self._consecutive(frame)
        if kind == 3:
            self._error("isotp_unexpected_fc")
        else:
            self._error("isotp_bad_frame")
        return None

    def _single(self, frame: bytes) -> bytes | None:
        length, start = frame[0] & 0x0F, 1
        if length == 0:  # CAN FD escape: the length is in byte 1
            if len(frame) < 2 or frame[1] == 0:
                self._error("isotp_bad_frame")
                return None
            length, start = frame[1], 2
        if length > len(frame) - start:
            self._error("isotp_bad_frame")
            return None
        self._interrupt()
        return bytes(frame[start : start + length])

    def _first(self, frame: bytes) -> None:
        if len(frame) < 8 or (len(frame) > 8 and len(frame) not in FD_LENGTHS):
            self._error("isotp_bad_frame")
            return
        length, start = ((frame[0] & 0x0F) << 8) | frame[1], 2
        if length == 0:
            length, start = int.from_bytes(frame[2:6]), 6
        if length <= len(frame) - start:  # would have fitted fewer frames
            self._error("isotp_bad_frame")
            return
        self._interrupt()
        if length > self.max_size:
            self._error("isotp_too_long")
            return
        self._buf = bytearray(frame[start:])
        self._expected = length
        self._next_sn = 1
        self._rx_dl = len(frame)

    def _consecutive(self, frame: bytes) -> bytes | None:
        if self._buf is None:
            self._error("isotp_unexpected_cf")
            return None
        if frame[0] & 0x0F != self._next_sn:
            self._error("isotp_sequence")
            self._buf = None
            return None
        remaining = self._expected - len(self._buf)
        if len(frame) != self._rx_dl and len(frame) - 1 < remaining:
            self._error("isotp_bad_frame")
            self._buf = None
            return None
        self._buf += frame[1 : 1 + remaining]
        self._next_sn = (self._next_sn + 1) & 0x0F
        if len(self._buf) < self._expected:
            return None
        payload, self._buf = bytes(self._buf), None
        return payload
