"""Fuzzing the receive path offline: the decoder and the ISO-TP reassembler never crash.

The property: whatever bytes arrive, :meth:`Codec.unpack` either raises
:class:`WireFormatError` with a documented reason or returns a message that
re-encodes to exactly those bytes (nothing malformed is ever accepted). The
bus-level fuzz (frames through can-isotp) is in ``test_transport_can.py``.
"""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evtele.transport.segmentation import FD_LENGTHS, IsoTpProfile, Reassembler
from evtele.wire import (
    REJECT_REASONS,
    AckMsg,
    Codec,
    EstimateMsg,
    PolicyMsg,
    WireFormatError,
    crc32,
)

_CODEC = Codec()


def _fast(n: int) -> settings:
    return settings(
        max_examples=n, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None
    )


def _check(data: bytes) -> str:
    """Decode ``data``; return the rejection reason or "accepted" (after checking canonicity)."""
    try:
        packet = _CODEC.unpack(data)
    except WireFormatError as err:
        assert err.reason in REJECT_REASONS
        return err.reason
    msg = packet.msg
    codec = Codec(packet.float_format or "float32")
    assert codec.encode(msg, None if isinstance(msg, AckMsg) else packet.seq) == data
    return "accepted"


@_fast(10_000)
@given(data=st.binary(max_size=200))
def test_random_bytes_never_crash_the_decoder(data: bytes) -> None:
    _check(data)


@st.composite
def _sealed(draw: st.DrawFn) -> bytes:
    """Plausible headers with a random body and a *valid* CRC, to reach the rules after the CRC."""
    head = bytes(
        [
            1,
            draw(st.sampled_from([0x01, 0x02, 0x81, 0x82, 0x00, 0x03, 0xFF])),
            *draw(st.binary(min_size=2, max_size=2)),
            draw(st.sampled_from([0, 1, 2, 0x81])),
            draw(st.integers(0, 5)),
            draw(st.integers(0, 3)),
            draw(st.sampled_from([0, 0, 0, 1])),
        ]
    )
    rest = draw(st.binary(max_size=160))
    body = head + rest
    return body + struct.pack("<I", crc32(body))


@_fast(1_000)
@given(data=_sealed())
def test_sealed_random_payloads_are_rejected_for_a_reason_or_exact(data: bytes) -> None:
    _check(data)


@_fast(500)
@given(
    fmt=st.sampled_from(["float32", "float64"]),
    nx=st.integers(1, 4),
    cut=st.integers(0, 400),
    flips=st.lists(st.integers(0, 8 * 400), max_size=3),
    extra=st.binary(max_size=8),
)
def test_mutated_valid_messages(
    fmt: str, nx: int, cut: int, flips: list[int], extra: bytes
) -> None:
    rng = np.random.default_rng(nx)
    msg = (
        EstimateMsg(1, rng.normal(size=nx), np.eye(nx))
        if nx % 2
        else PolicyMsg(1, rng.normal(size=(3, 2, nx)), rng.normal(size=(3, 2)))
    )
    data = bytearray(Codec(fmt).encode(msg, 7))  # type: ignore[arg-type]
    for bit in flips:
        if bit // 8 < len(data):
            data[bit // 8] ^= 1 << (bit % 8)
    mutated = bytes(data[: max(0, len(data) - cut % (len(data) + 1))]) + extra
    reason = _check(mutated)
    assert reason != "accepted" or mutated == Codec(fmt).encode(msg, 7)  # type: ignore[arg-type]


_frame = st.one_of(
    st.binary(min_size=0, max_size=64),
    st.builds(lambda t, rest: bytes([t]) + rest, st.integers(0, 0x3F), st.binary(max_size=63)),
)


@_fast(500)
@given(frames=st.lists(_frame, max_size=40), valid_len=st.integers(1, 300), fd=st.booleans())
def test_reassembler_survives_garbage_and_recovers(
    frames: list[bytes], valid_len: int, fd: bool
) -> None:
    """Random frames never raise; a valid message sent afterwards still comes out whole."""
    assembler = Reassembler(max_size=4096)
    for frame in frames:
        out = assembler.feed(frame)
        assert out is None or isinstance(out, bytes)
    payload = bytes(range(256)) * 2
    payload = payload[:valid_len]
    result = [assembler.feed(f) for f in IsoTpProfile(fd=fd).segment(payload)]
    assert result[-1] == payload and all(r is None for r in result[:-1])


def test_fd_lengths_are_the_iso_table() -> None:
    assert FD_LENGTHS[-8:] == (8, 12, 16, 20, 24, 32, 48, 64)
