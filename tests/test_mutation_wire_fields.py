"""The messages' fields as the wire takes them: each bad field refused naming it, the one-byte
dimensions up to 255, what makes two estimates or two reference trajectories differ, the
fields normalised to plain Python types, and the sizes a codec announces against the bytes
it writes.

Written against the survivors of ``make mutation`` in ``evtele/wire.py`` (docs/MUTATION.md):
each check is a direct call (no transport, no episode).
"""

from __future__ import annotations

import json
import re
import struct
import zlib

import numpy as np
import pytest

from evtele.errors import EvteleError
from evtele.wire import (
    AckMsg,
    Codec,
    EstimateMsg,
    MsgType,
    PolicyMsg,
    ReceiptMsg,
    ReceiptStatus,
    WireFormatError,
    estimate_size,
    policy_size,
)

POLICY, ESTIMATE = MsgType.POLICY, MsgType.ESTIMATE


def _estimate(n: int = 2, step: int = 3) -> EstimateMsg:
    return EstimateMsg(step, np.arange(1.0, n + 1), np.eye(n))


def _policy(M: int = 2, nu: int = 1, nx: int = 2, **kw) -> PolicyMsg:
    F = np.arange(M * nu * nx, dtype=float).reshape(M, nu, nx) / 7
    return PolicyMsg(kw.pop("k0", 5), F, np.ones((M, nu)) / 3, **kw)


def _receipt() -> ReceiptMsg:
    return ReceiptMsg(POLICY, 10, 10, ReceiptStatus.ADOPTED, 0)


def _retyped(data: bytes, msg_type: int) -> bytes:
    """``data`` with another type byte and a valid CRC-32 again (PROTOCOL.md section 7)."""
    body = data[:1] + bytes([msg_type]) + data[2:-4]
    return body + struct.pack("<I", zlib.crc32(body))


_BAD = [
    ("mean", lambda: EstimateMsg(0, "x", np.eye(1))),
    ("cov", lambda: EstimateMsg(0, np.zeros(2), "x")),
    ("nx", lambda: EstimateMsg(0, np.zeros(0), np.zeros((0, 0)))),
    ("F", lambda: PolicyMsg(0, "x", np.ones((1, 1)))),
    ("r", lambda: PolicyMsg(0, np.ones((1, 1, 1)), "x")),
    ("nu", lambda: PolicyMsg(0, np.ones((1, 0, 2)), np.ones((1, 0)))),
    ("nx", lambda: PolicyMsg(0, np.ones((1, 1, 0)), np.ones((1, 1)))),
    ("x_ref", lambda: _policy(x_ref="x")),
    ("origin", lambda: _policy(origin=-1)),
    ("seq", lambda: AckMsg(POLICY, 0x10000)),
    ("seq", lambda: Codec().encode(_estimate(), 0x10000)),
    ("seq", lambda: Codec().encode(_receipt(), 0x10000)),
    ("step", lambda: Codec().encode(_estimate(step=-1), 0)),
    ("k0", lambda: Codec().encode(_policy(k0=-1), 0)),
    ("at", lambda: ReceiptMsg(POLICY, 10, -1, ReceiptStatus.ADOPTED, 0)),
    ("ref", lambda: ReceiptMsg(POLICY, 10, 10, ReceiptStatus.ADOPTED, -1)),
    ("cover", lambda: ReceiptMsg(POLICY, 10, 10, ReceiptStatus.ADOPTED, 0, cover=0x10000)),
    ("ACK_POLICY", lambda: AckMsg(MsgType.ACK_POLICY, 1)),
    ("0x7f", lambda: Codec().decode(_retyped(Codec().encode(_estimate(), 1), 0x7F))),
    ("float16", lambda: Codec("float16")),  # type: ignore[arg-type]
    ("sequence number", lambda: Codec().encode(_estimate())),
    ("acked seq", lambda: Codec().encode(AckMsg(POLICY, 4), 5)),
]


@pytest.mark.parametrize(
    ("name", "make"), _BAD, ids=[f"{i}-{n.replace(' ', '_')}" for i, (n, _) in enumerate(_BAD)]
)
def test_a_bad_field_is_refused_by_its_name(name, make):
    """The error names the field (as a word, case kept), so that a user can find it."""
    with pytest.raises(EvteleError) as err:
        make()
    assert re.search(rf"(?<![\w]){re.escape(name)}(?![\w])", str(err.value)), str(err.value)


def test_refusals_of_a_type_say_type():
    for make in (lambda: AckMsg(MsgType.ACK_ESTIMATE, 1), lambda: Codec("float16")):
        with pytest.raises(WireFormatError) as err:
            make()  # type: ignore[arg-type]
        assert err.value.reason == "type"


def test_dimensions_travel_as_one_byte_up_to_255():
    codec = Codec()
    est = _estimate(255)
    assert codec.decode(codec.encode(est, 1)) == est
    with pytest.raises(EvteleError, match="nx=256"):
        _estimate(256)
    assert _policy(nu=255, nx=1).nu == 255


def test_estimates_differ_by_their_mean_or_their_covariance_alone():
    a = _estimate(3)
    assert a == EstimateMsg(a.step, a.mean.copy(), a.cov.copy())
    assert a != EstimateMsg(a.step, a.mean + 1.0, a.cov)
    assert a != EstimateMsg(a.step, a.mean, 2.0 * a.cov)
    assert a != EstimateMsg(a.step + 1, a.mean, a.cov)


def test_a_reference_trajectory_needs_a_state_row_for_each_step():
    M, nx = 3, 2
    with pytest.raises(EvteleError, match="x_ref"):
        _policy(M=M, nx=nx, x_ref=np.zeros((M - 1, nx)))  # too few rows, right width
    with pytest.raises(EvteleError, match="x_ref"):
        _policy(M=M, nx=nx, x_ref=np.zeros((M, nx + 1)))  # wrong width
    with pytest.raises(EvteleError, match="x_ref"):
        _policy(M=M, nx=nx, x_ref=np.zeros(M * nx))  # not a matrix
    longer = _policy(M=M, nx=nx, x_ref=np.arange(2.0 * (M + 2)).reshape(M + 2, nx))
    assert longer.x_ref is not None and longer.x_ref.shape == (M, nx)


def test_integer_fields_are_stored_as_plain_python_values():
    """A numpy integer given for ``origin`` or an int for ``acked`` is normalised: records
    of the messages are written with ``json`` and printed by name."""
    seg = _policy(origin=np.uint32(7))
    assert type(seg.origin) is int and json.dumps(seg.origin) == "7"
    ack = AckMsg(int(POLICY), 3)  # type: ignore[arg-type]
    assert ack.acked is MsgType.POLICY and ack.acked.name == "POLICY"


@pytest.mark.parametrize("fmt", ["float32", "float64"])
def test_a_packet_tells_the_size_of_the_bytes_it_came_from(fmt):
    codec = Codec(fmt)
    for msg in (AckMsg(ESTIMATE, 9), _receipt(), _estimate(3), _policy(), _policy(origin=2)):
        data = codec.encode(msg, None if isinstance(msg, AckMsg) else 4)
        packet = codec.unpack(data)
        assert packet.size == len(data) == codec.encoded_size(msg)


def test_the_announced_sizes_are_the_encoded_bytes_as_integers():
    for n in (1, 2, 5):
        size = estimate_size(n)  # the default format is float32
        assert type(size) is int
        assert size == len(Codec().encode(_estimate(n), 0)) == estimate_size(n, "float32")
        assert estimate_size(n, "float64") == len(Codec("float64").encode(_estimate(n), 0))
    for M, nu, nx in ((1, 1, 1), (3, 2, 4)):
        p = _policy(M, nu, nx)
        assert policy_size(nx, nu, M) == len(Codec().encode(p, 0))
        seg = _policy(M, nu, nx, origin=1)
        assert policy_size(nx, nu, M, segment=True) == len(Codec().encode(seg, 0))


def test_a_float64_segment_keeps_both_flags():
    """A segment in float64 is a segment and float64 after the round trip (its values
    exact, not rounded to float32)."""
    codec = Codec("float64")
    seg = _policy(origin=4)
    packet = codec.unpack(codec.encode(seg, 1))
    assert packet.float_format == "float64"
    assert packet.msg == seg and packet.msg.origin == 4
    assert np.array_equal(packet.msg.F, seg.F)
