"""The wire's limits and what its refusals say: a compact POLICY of 2^20 steps, the most the
protocol allows (interfaces/PROTOCOL.md section 19.1), both ways; the body a sized preview
encoded, handed on instead of encoded again; a refused message naming the value it refuses.

Written against the survivors of ``make mutation`` in ``evtele/wire.py`` (docs/MUTATION.md):
each check is a direct call (no transport, no episode).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from evtele.policy_codec import make_encoding
from evtele.wire import MAX_COMPACT_HORIZON, Codec, EstimateMsg, PolicyMsg, WireFormatError

_MAX_GAP = 0xFFFF  # knot gaps travel as u16 (section 19.2)


def _sealed(data: bytes) -> bytes:
    """``data`` with its CRC-32 trailer (section 7)."""
    return data + struct.pack("<I", zlib.crc32(data))


def _knots32_policy(M: int, seq: int = 7, k0: int = 5) -> tuple[bytes, int]:
    """``(bytes, N)``: a knots32 POLICY (wire id 1) of ``M`` steps, nx = nu = 1, written by
    hand from sections 19.1 and 19.2: N knots as evenly spread as u16 gaps allow; the
    gain's knot values 0, 1, .., N-1, the nominal input 1, the nominal state 0 (so r = 1)."""
    N = 1 + max(1, -(-(M - 1) // _MAX_GAP))
    gaps = [(M - 1) // (N - 1)] * (N - 1)
    gaps[-1] += M - 1 - sum(gaps)
    values = np.concatenate([np.arange(N), np.ones(N), np.zeros(N)]).astype("<f4")
    body = struct.pack(f"<I{N - 1}H", N, *gaps) + values.tobytes()
    head = struct.pack("<BBHBBBBII", 2, 0x02, seq, 0, 1, 1, 0x01, k0, M)
    return _sealed(head + body), N


def test_a_compact_policy_of_the_longest_horizon_goes_both_ways():
    data, N = _knots32_policy(MAX_COMPACT_HORIZON)
    codec = Codec()
    got = codec.unpack(data).msg
    assert isinstance(got, PolicyMsg)
    assert (got.horizon, got.k0, got.encoding) == (MAX_COMPACT_HORIZON, 5, "knots32")
    assert got.F[0, 0, 0] == 0.0 and got.F[-1, 0, 0] == N - 1  # the first and last knots
    assert np.all(got.r == 1.0)
    assert codec.encode(got, 7) == data  # its kept body, the same bytes


def test_a_compact_policy_beyond_the_longest_horizon_is_refused_both_ways():
    M = MAX_COMPACT_HORIZON + 1
    data, _ = _knots32_policy(M)
    with pytest.raises(WireFormatError) as err:
        Codec().decode(data)
    assert err.value.reason == "dims" and f"M={M}" in str(err.value)
    F, r = np.zeros((M, 1, 1)), np.zeros((M, 1))
    for msg in (  # a fresh encoding, and a body kept from elsewhere
        PolicyMsg(0, F, r, encoding="knots16"),
        PolicyMsg(0, F, r, encoding="knots32", body=data[16:-4]),
    ):
        with pytest.raises(WireFormatError) as err:
            Codec().encode(msg, 0)
        assert err.value.reason == "dims"
        assert str(MAX_COMPACT_HORIZON) in str(err.value)  # the limit, in the message


class _Counted:
    """A policy encoding that counts the bodies it writes (``Codec.preview`` and
    ``Codec.sized_preview`` use ``wire_id`` and ``encode_body``)."""

    def __init__(self, name: str) -> None:
        self.inner = make_encoding(name)
        self.wire_id = self.inner.wire_id
        self.bodies = 0

    def encode_body(self, F, r, x_ref, float_format):
        self.bodies += 1
        return self.inner.encode_body(F, r, x_ref, float_format)


@pytest.mark.parametrize("origin", [None, 4])
def test_a_sized_preview_encodes_the_body_once(origin):
    """The size is known after one encoding; the preview built later decodes that body,
    it does not write it again (``auto`` sizes several candidates and decodes one)."""
    rng = np.random.default_rng(3)
    M = 9
    F, r, x_ref = rng.normal(size=(M, 2, 3)), rng.normal(size=(M, 2)), rng.normal(size=(M, 3))
    msg = PolicyMsg(2, F, r, origin, x_ref=x_ref)
    codec = Codec()
    enc = _Counted("knots16z")
    size, make = codec.sized_preview(msg, enc)
    assert enc.bodies == 1
    sent = make()
    assert enc.bodies == 1
    assert size == len(codec.encode(sent, 1))
    assert sent == codec.preview(msg, make_encoding("knots16z"))


def _signalling_nan() -> float:
    """A binary64 signalling NaN (quiet bit clear): the one NaN whose cast to float32 raises
    IEEE 754's invalid flag."""
    return float(np.frombuffer(struct.pack("<Q", 0x7FF0_0000_0000_0001), "<f8")[0])


@pytest.mark.parametrize("value", [1e39, -1e300, "snan"])
def test_a_value_float32_cannot_hold_is_refused_without_a_numpy_warning(value):
    """The codec refuses it with its own error (``non_finite``); numpy's overflow or
    invalid-value warning of the cast does not leak to the caller (a node counts the
    refusal and goes on, its log stays clean)."""
    import warnings

    v = _signalling_nan() if value == "snan" else value
    msg = EstimateMsg(0, np.array([1.0, v]), np.eye(2))
    if value == "snan":
        assert np.isnan(msg.mean[1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(WireFormatError) as err:
            Codec("float32").encode(msg, 0)
    assert err.value.reason == "non_finite"


@pytest.mark.parametrize("nx", [1, 3])
def test_the_first_estimate_of_its_size_goes_both_ways(monkeypatch, nx):
    """What a fresh process does with the first estimate of a size (the codec keeps the
    upper-triangle indices of each size it has seen): the bytes section 4 gives (the mean,
    then the covariance's upper triangle row by row), decoded to the mirrored matrix, and
    the same again once the size is known."""
    from evtele import wire

    monkeypatch.setattr(wire, "_TRIU", {})  # nothing seen yet, as in a fresh process
    rng = np.random.default_rng(nx)
    mean, cov = rng.normal(size=nx), rng.normal(size=(nx, nx))
    msg = EstimateMsg(4, mean, cov)
    upper = [cov[i, j] for i in range(nx) for j in range(i, nx)]
    body = np.array([*mean, *upper], "<f8").tobytes()
    head = struct.pack("<BBHBBBBI", 2, 0x01, 9, 0x01, nx, 0, 0, 4)
    codec = Codec("float64")
    for _ in range(2):  # the first of its size, then a known size
        data = codec.encode(msg, 9)
        assert data == _sealed(head + body)
        got = codec.decode(data)
        np.testing.assert_array_equal(got.mean, mean)
        np.testing.assert_array_equal(got.cov, np.triu(cov) + np.triu(cov, 1).T)
    monkeypatch.setattr(wire, "_TRIU", {})
    got = codec.decode(data)  # a size first seen by the decoder
    np.testing.assert_array_equal(got.cov, np.triu(cov) + np.triu(cov, 1).T)


# ------------------------------------------- a refusal names what it refuses
def _cut(data: bytes, n: int) -> bytes:
    """The first ``n - 4`` bytes of ``data``, sealed: a message of ``n`` bytes."""
    return _sealed(data[: n - 4])


def _patched(data: bytes, at: int, value: bytes) -> bytes:
    """``data`` with ``value`` written at byte ``at``, sealed again."""
    body = data[:-4]
    return _sealed(body[:at] + value + body[at + len(value) :])


def _refusals() -> list[tuple[str, bytes, str, list[str]]]:
    from evtele.wire import AckMsg, MsgType, ReceiptMsg, ReceiptStatus

    codec = Codec()
    est = codec.encode(EstimateMsg(2, np.zeros(1), np.eye(1)), 5)  # 24 bytes
    pol = codec.encode(PolicyMsg(0, np.zeros((1, 1, 1)), np.zeros((1, 1))), 6)  # 28
    seg = codec.encode(PolicyMsg(0, np.zeros((1, 1, 1)), np.zeros((1, 1)), 4), 6)  # 32
    ack = codec.encode(AckMsg(MsgType.ESTIMATE, 9))
    rc = codec.encode(ReceiptMsg(MsgType.POLICY, 10, 10, ReceiptStatus.ADOPTED, 3), 7)
    rng = np.random.default_rng(5)
    plain = PolicyMsg(0, rng.normal(size=(6, 1, 2)), rng.normal(size=(6, 1)))
    cpt = codec.encode(codec.preview(plain, make_encoding("knots16")), 1)
    (crc_sent,) = struct.unpack("<I", est[-4:])
    bad_crc = est[:-4] + struct.pack("<I", crc_sent ^ 1)
    nan = np.array([np.nan], "<f4").tobytes()
    return [
        ("5 bytes", b"\x02\x01\x00\x00\x00", "truncated", ["5"]),
        ("version", _patched(est, 0, b"\x03"), "version", ["3"]),
        ("crc", bad_crc, "crc", [f"{crc_sent ^ 1:#010x}"]),
        ("ack of 9", _sealed(ack[:-4] + b"\0"), "oversized", ["ack", "9"]),
        ("receipt of 23", _cut(rc, 23), "truncated", ["receipt", "23"]),
        ("receipt of 25", _sealed(rc[:-4] + b"\0"), "oversized", ["receipt", "25"]),
        ("receipt byte 5", _patched(rc, 5, b"\x01"), "reserved", ["receipt", "5"]),
        ("receipt status", _patched(rc, 4, b"\x09"), "type", ["9"]),
        # shorter than the header: refused before the header is read
        ("estimate of 10", _cut(est, 10), "truncated", ["10", "ESTIMATE"]),
        ("policy of 14", _cut(pol, 14), "truncated", ["14", "POLICY"]),
        ("policy of 17", _cut(pol, 17), "truncated", ["17", "header"]),  # no whole horizon
        ("segment of 21", _cut(seg, 21), "truncated", ["21", "segment", "header"]),
        # a whole header: the size its dimensions need
        ("estimate of 16", _cut(est, 16), "truncated", ["ESTIMATE", "16", "24"]),
        ("segment of 24", _cut(seg, 24), "truncated", ["POLICY", "24", "32"]),
        ("estimate of 28", _sealed(est[:-4] + bytes(4)), "oversized", ["28", "24"]),
        ("flags", _patched(est, 4, b"\x04"), "reserved", ["0x04"]),
        ("nx", _patched(est, 5, b"\x00"), "dims", ["nx"]),
        ("nu of an estimate", _patched(est, 6, b"\x03"), "dims", ["nu", "3"]),
        ("nu of a policy", _patched(pol, 6, b"\x00"), "dims", ["nu=0"]),
        ("M", _patched(pol, 12, bytes(4)), "dims", ["M=0"]),
        ("NaN estimate", _patched(est, 12, nan), "non_finite", ["ESTIMATE"]),
        ("NaN policy", _patched(pol, 16, nan), "non_finite", ["POLICY"]),
        ("compact flags", _patched(cpt, 4, b"\x01"), "reserved", ["0x01"]),
        ("compact segment of 21", _cut(_patched(cpt, 4, b"\x02"), 21), "truncated", ["21"]),
        ("compact M", _patched(cpt, 12, bytes(4)), "dims", ["M=0"]),
        ("compact nx", _patched(cpt, 5, b"\x00"), "dims", ["nx=0"]),
    ]


_NAMES = [case[0] for case in _refusals()]


@pytest.mark.parametrize("case", range(len(_NAMES)), ids=_NAMES)
def test_a_refused_message_names_what_is_wrong(case):
    """Each refusal's reason, and its message names the value refused (as a word): the
    byte count, the version, the CRC sent, the flags, the dimension; a whole header
    too short for its dimensions, the bytes those need."""
    import re

    name, data, reason, words = _refusals()[case]
    with pytest.raises(WireFormatError) as err:
        Codec().decode(data)
    assert err.value.reason == reason, name
    for word in words:
        assert re.search(rf"(?<!\w){re.escape(word)}(?!\w)", str(err.value)), str(err.value)
