"""The codec of interfaces/PROTOCOL.md: round trips (hypothesis), sizes, every rejection rule."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from evtele.errors import DimensionError, WireError
from evtele.wire import (
    ACK_SIZE,
    REJECT_REASONS,
    AckMsg,
    Codec,
    EstimateMsg,
    MsgType,
    PolicyMsg,
    WireFormatError,
    crc32,
    estimate_size,
    policy_size,
)

FORMATS = ("float32", "float64")
# finite in float32 after rounding, and a few special values (signed zero, subnormals)
_f = st.floats(min_value=-1e38, max_value=1e38, allow_nan=False, allow_infinity=False)


def _vec(n: int) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (n,), elements=_f)


@st.composite
def estimates(draw: st.DrawFn) -> EstimateMsg:
    nx = draw(st.integers(1, 8))
    cov = draw(hnp.arrays(np.float64, (nx, nx), elements=_f))  # need not be symmetric
    return EstimateMsg(draw(st.integers(0, 2**32 - 1)), draw(_vec(nx)), cov)


@st.composite
def policies(draw: st.DrawFn) -> PolicyMsg:
    M, nu, nx = draw(st.integers(1, 12)), draw(st.integers(1, 4)), draw(st.integers(1, 6))
    F = draw(hnp.arrays(np.float64, (M, nu, nx), elements=_f))
    return PolicyMsg(
        draw(st.integers(0, 2**32 - 1)), F, draw(hnp.arrays(np.float64, (M, nu), elements=_f))
    )


def _as_wire(x: np.ndarray, fmt: str) -> np.ndarray:
    return x.astype(np.float32).astype(np.float64) if fmt == "float32" else x


def _reseal(data: bytes) -> bytes:
    """Recompute the CRC so that the rule under test, not the CRC, rejects."""
    return data[:-4] + struct.pack("<I", crc32(data[:-4]))


def _reason(data: bytes) -> str:
    with pytest.raises(WireFormatError) as info:
        Codec().decode(data)
    assert isinstance(info.value, WireError)
    assert info.value.reason in REJECT_REASONS
    return info.value.reason


# ------------------------------------------------------------------ round trips
@pytest.mark.parametrize("fmt", FORMATS)
@settings(max_examples=150, deadline=None)
@given(msg=estimates(), seq=st.integers(0, 0xFFFF))
def test_estimate_roundtrip(fmt: str, msg: EstimateMsg, seq: int) -> None:
    codec = Codec(fmt)  # type: ignore[arg-type]
    data, got = codec.roundtrip(msg, seq)
    assert len(data) == estimate_size(msg.nx, fmt) == codec.encoded_size(msg)  # type: ignore[arg-type]
    packet = codec.unpack(data)
    assert (packet.seq, packet.float_format, packet.msg_type) == (seq, fmt, MsgType.ESTIMATE)
    assert isinstance(got, EstimateMsg) and got.step == msg.step
    np.testing.assert_array_equal(got.mean, _as_wire(msg.mean, fmt))
    upper = np.triu(_as_wire(msg.cov, fmt))
    np.testing.assert_array_equal(got.cov, upper + np.triu(upper, 1).T)  # mirrored upper triangle
    # what the peer decodes is a fixed point: re-encoding it gives the same bytes
    assert codec.encode(got, seq) == data
    assert codec.roundtrip(got, seq)[1] == got


@pytest.mark.parametrize("fmt", FORMATS)
@settings(max_examples=150, deadline=None)
@given(msg=policies(), seq=st.integers(0, 0xFFFF))
def test_policy_roundtrip(fmt: str, msg: PolicyMsg, seq: int) -> None:
    codec = Codec(fmt)  # type: ignore[arg-type]
    data, got = codec.roundtrip(msg, seq)
    assert len(data) == policy_size(msg.nx, msg.nu, msg.horizon, fmt)  # type: ignore[arg-type]
    assert isinstance(got, PolicyMsg) and got.k0 == msg.k0
    np.testing.assert_array_equal(got.F, _as_wire(msg.F, fmt))
    np.testing.assert_array_equal(got.r, _as_wire(msg.r, fmt))
    assert codec.encode(got, seq) == data
    assert codec.unpack(data).seq == seq


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("origin", [None, 7])
def test_encoded_size_is_what_encode_writes_for_whole_policies_and_segments(
    fmt: str, origin: int | None
) -> None:
    """The bus-time model charges ``encoded_size``: a segment's 4 extra header bytes count."""
    codec = Codec(fmt)  # type: ignore[arg-type]
    rng = np.random.default_rng(3)
    msg = PolicyMsg(12, rng.normal(size=(5, 2, 4)), rng.normal(size=(5, 2)), origin=origin)
    n = len(codec.encode(msg, 1))
    assert codec.encoded_size(msg) == n
    assert n == policy_size(4, 2, 5, fmt, origin is not None)  # type: ignore[arg-type]


@given(acked=st.sampled_from([MsgType.ESTIMATE, MsgType.POLICY]), seq=st.integers(0, 0xFFFF))
def test_ack_roundtrip(acked: MsgType, seq: int) -> None:
    codec = Codec()
    data = codec.encode(AckMsg(acked, seq))
    assert len(data) == ACK_SIZE == codec.encoded_size(AckMsg(acked, seq))
    assert data[1] == 0x80 | acked
    packet = codec.unpack(data)
    assert packet.msg == AckMsg(acked, seq) and packet.seq == seq and packet.float_format is None


def test_decoder_reads_both_formats_whatever_it_encodes() -> None:
    msg = EstimateMsg(3, [0.1, 0.2], [[1.0, 0.1], [0.1, 2.0]])
    for fmt in FORMATS:
        data = Codec(fmt).encode(msg, 9)  # type: ignore[arg-type]
        for reader in FORMATS:
            assert Codec(reader).unpack(data).float_format == fmt  # type: ignore[arg-type]
    assert Codec("float64").roundtrip(msg, 0)[1] == msg  # float64 is exact
    assert Codec("float32").roundtrip(msg, 0)[1] != msg  # 0.1 is not a float32


def test_layout_matches_protocol_md() -> None:
    """Section 3-5 of PROTOCOL.md, checked field by field."""
    F = np.arange(2 * 2 * 3, dtype=float).reshape(2, 2, 3)
    r = np.array([[100.0, 101.0], [102.0, 103.0]])
    data = Codec("float32").encode(PolicyMsg(77, F, r), 0x1234)
    assert data[:16] == bytes([2, 2, 0x34, 0x12, 0, 3, 2, 0]) + struct.pack("<II", 77, 2)
    body = np.frombuffer(data[16:-4], "<f4")
    np.testing.assert_array_equal(body, [0, 1, 2, 3, 4, 5, 100, 101, 6, 7, 8, 9, 10, 11, 102, 103])
    est = Codec("float64").encode(EstimateMsg(5, [1.0, 2.0], [[3.0, 4.0], [4.0, 5.0]]), 1)
    assert est[:12] == bytes([2, 1, 1, 0, 1, 2, 0, 0]) + struct.pack("<I", 5)
    np.testing.assert_array_equal(np.frombuffer(est[12:-4], "<f8"), [1, 2, 3, 4, 5])
    assert struct.unpack("<I", est[-4:])[0] == crc32(est[:-4])


def test_crc32_check_value() -> None:
    assert crc32(b"123456789") == 0xCBF43926


# ------------------------------------------------------------- messages themselves
def test_messages_are_frozen_and_read_only() -> None:
    mean = np.zeros(2)
    msg = EstimateMsg(0, mean, np.eye(2))
    mean[0] = 5.0  # the message holds a copy
    assert msg.mean[0] == 0.0
    with pytest.raises(ValueError):
        msg.mean[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.step = 1  # type: ignore[misc]
    pol = PolicyMsg(0, np.zeros((2, 1, 2)), np.zeros((2, 1)))
    assert (pol.horizon, pol.nu, pol.nx) == (2, 1, 2)
    assert not pol.F.flags.writeable and not pol.r.flags.writeable


@pytest.mark.parametrize(
    "build",
    [
        lambda: EstimateMsg(0, np.zeros((2, 1)), np.eye(2)),
        lambda: EstimateMsg(0, np.zeros(2), np.eye(3)),
        lambda: EstimateMsg(0, np.zeros(256), np.eye(256)),
        lambda: EstimateMsg(0, np.zeros(0), np.zeros((0, 0))),
        lambda: EstimateMsg(0, ["a", "b"], np.eye(2)),
        lambda: PolicyMsg(0, np.zeros((3, 2)), np.zeros((3, 2))),
        lambda: PolicyMsg(0, np.zeros((0, 1, 1)), np.zeros((0, 1))),
        lambda: PolicyMsg(0, np.zeros((3, 2, 4)), np.zeros((3, 3))),
        lambda: PolicyMsg(0, np.zeros((1, 256, 1)), np.zeros((1, 256))),
    ],
)
def test_bad_shapes_raise_dimension_error(build) -> None:  # noqa: ANN001
    with pytest.raises(DimensionError):
        build()


@pytest.mark.parametrize(
    ("msg", "seq", "reason"),
    [
        (EstimateMsg(0, [np.nan], [[1.0]]), 0, "non_finite"),
        (EstimateMsg(0, [1.0], [[np.inf]]), 0, "non_finite"),
        (EstimateMsg(0, [1e39], [[1.0]]), 0, "non_finite"),  # overflows float32
        (EstimateMsg(0, [1.0], [[1.0]]), 65536, "dims"),
        (EstimateMsg(0, [1.0], [[1.0]]), -1, "dims"),
        (EstimateMsg(0, [1.0], [[1.0]]), None, "dims"),
        (EstimateMsg(2**32, [1.0], [[1.0]]), 0, "dims"),
        (EstimateMsg(-1, [1.0], [[1.0]]), 0, "dims"),
        (PolicyMsg(-5, np.zeros((1, 1, 1)), np.zeros((1, 1))), 0, "dims"),
        (AckMsg(MsgType.POLICY, 3), 4, "dims"),
    ],
)
def test_encode_refuses(msg, seq, reason: str) -> None:  # noqa: ANN001
    with pytest.raises(WireFormatError) as info:
        Codec("float32").encode(msg, seq)
    assert info.value.reason == reason


def test_bad_codec_and_ack_arguments() -> None:
    with pytest.raises(WireError):
        Codec("float16")  # type: ignore[arg-type]
    with pytest.raises(WireError):
        AckMsg(MsgType.ACK_POLICY, 1)
    with pytest.raises(WireError):
        AckMsg(MsgType.ESTIMATE, 70000)
    with pytest.raises(WireError):
        Codec().encode("not a message", 0)  # type: ignore[arg-type]


# ------------------------------------------------------- every receiver rule (sec. 9)
def _estimate_bytes(fmt: str = "float32") -> bytes:
    return Codec(fmt).encode(EstimateMsg(5, [1.0, 2.0], np.eye(2)), 3)  # type: ignore[arg-type]


def _policy_bytes() -> bytes:
    return Codec().encode(PolicyMsg(5, np.ones((2, 1, 2)), np.ones((2, 1))), 3)


def test_rule_truncated_and_oversized() -> None:
    good = _estimate_bytes()
    assert _reason(good[:7]) == "truncated"
    assert _reason(b"") == "truncated"
    assert _reason(_reseal(good[:-8] + good[-4:])) == "truncated"  # one number missing
    assert _reason(_reseal(good[:-4] + b"\0\0\0\0" + good[-4:])) == "oversized"
    assert _reason(_reseal(good[:12] + good[-4:])) == "truncated"  # header only
    assert _reason(_reseal(_policy_bytes()[:16])) == "truncated"  # shorter than a policy header
    ack = Codec().encode(AckMsg(MsgType.ESTIMATE, 1))
    assert _reason(_reseal(ack[:4] + b"\0" + ack[4:])) == "oversized"


def test_rule_version_before_crc() -> None:
    good = bytearray(_estimate_bytes())
    for version in (1, 3):  # protocol v1 and a future version may place the CRC elsewhere
        good[0] = version
        assert _reason(bytes(good)) == "version"


def test_rule_crc_detects_every_single_bit_flip() -> None:
    good = _estimate_bytes()
    for bit in range(8, len(good) * 8):  # byte 0 is the version, checked first
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert _reason(bytes(bad)) == "crc", bit


def test_rules_type_reserved_dims() -> None:
    def patched(data: bytes, offset: int, value: int) -> bytes:
        b = bytearray(data)
        b[offset] = value
        return _reseal(bytes(b))

    est = _estimate_bytes()
    assert _reason(patched(est, 1, 0x05)) == "type"
    assert _reason(patched(est, 1, 0x80)) == "type"
    assert _reason(patched(est, 4, 0x02)) == "reserved"
    assert _reason(patched(est, 7, 0x01)) == "reserved"
    assert _reason(patched(est, 5, 0)) == "dims"  # nx = 0
    assert _reason(patched(est, 6, 1)) == "dims"  # an estimate has nu = 0
    assert _reason(patched(est, 5, 3)) == "truncated"  # nx = 3 needs more numbers
    pol = _policy_bytes()
    assert _reason(patched(pol, 6, 0)) == "dims"  # nu = 0
    zero_horizon = bytearray(pol)
    zero_horizon[12:16] = b"\0\0\0\0"
    assert _reason(_reseal(bytes(zero_horizon))) == "dims"
    huge_horizon = bytearray(pol)
    huge_horizon[12:16] = b"\xff\xff\xff\xff"
    assert _reason(_reseal(bytes(huge_horizon))) == "truncated"


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_rule_non_finite(fmt: str, value: float) -> None:
    good = bytearray(_estimate_bytes(fmt))
    dtype = "<f4" if fmt == "float32" else "<f8"
    good[12 : 12 + np.dtype(dtype).itemsize] = np.array([value], dtype).tobytes()
    assert _reason(_reseal(bytes(good))) == "non_finite"


def test_a_cumulative_receipt_round_trips_and_bad_covers_are_refused() -> None:
    from evtele.wire import ReceiptMsg, ReceiptStatus

    codec = Codec()
    msg = ReceiptMsg(MsgType.POLICY, 260, 260, ReceiptStatus.ADOPTED, 200, cover=40)
    data = codec.encode(msg, 9)
    assert data[6:8] == struct.pack("<H", 40) and data[5] == 0
    assert codec.decode(data) == msg
    with pytest.raises(WireFormatError, match="only a receipt of an adopted policy"):
        ReceiptMsg(MsgType.ESTIMATE, 260, 260, ReceiptStatus.ADOPTED, 7, cover=1)
    with pytest.raises(WireFormatError, match="only a receipt of an adopted policy"):
        ReceiptMsg(MsgType.POLICY, 260, 265, ReceiptStatus.LATE, 200, cover=10)
    with pytest.raises(WireFormatError, match="reaches before step 0"):
        ReceiptMsg(MsgType.POLICY, 30, 30, ReceiptStatus.ADOPTED, 0, cover=40)
    for bad, reason in ((data[:5] + b"\x01" + data[6:], "reserved"),):
        bad = bad[:-4] + struct.pack("<I", crc32(bad[:-4]))
        with pytest.raises(WireFormatError) as err:
            codec.decode(bad)
        assert err.value.reason == reason
    est = bytearray(codec.encode(ReceiptMsg(MsgType.ESTIMATE, 5, 6, ReceiptStatus.ADOPTED, 3), 1))
    est[6] = 1  # a cover on an estimate receipt
    est[-4:] = struct.pack("<I", crc32(bytes(est[:-4])))
    with pytest.raises(WireFormatError):
        codec.decode(bytes(est))
