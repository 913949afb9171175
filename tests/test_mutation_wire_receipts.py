"""RECEIPT messages and the belief digest (interfaces/PROTOCOL.md section 6a), and the size
``Codec.sized_preview`` announces before it encodes, against the bytes ``encode`` writes.

Written against the survivors of ``make mutation`` in ``evtele/wire.py``
(docs/MUTATION.md): each check is a direct call (no transport, no episode).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from evtele.policy_codec import make_encoding
from evtele.wire import (
    HEADER_SIZE,
    AckMsg,
    Codec,
    EstimateMsg,
    MsgType,
    PolicyMsg,
    ReceiptMsg,
    ReceiptStatus,
    WireFormatError,
    belief_digest,
)

POLICY, ESTIMATE = MsgType.POLICY, MsgType.ESTIMATE
ADOPTED, LATE = ReceiptStatus.ADOPTED, ReceiptStatus.LATE


def _spec_digest(mean, cov) -> int:
    """Section 6a: CRC-32 of the binary64 little-endian mean, then the covariance row-major."""
    m = [float(v) for v in np.ravel(mean)]
    c = [float(v) for v in np.ravel(cov)]
    return zlib.crc32(struct.pack(f"<{len(m)}d", *m) + struct.pack(f"<{len(c)}d", *c))


def test_the_digest_is_the_crc_of_the_binary64_little_endian_values(rng):
    for n in (1, 4, 6):
        mean = rng.standard_normal(n)
        A = rng.standard_normal((n, n))
        cov = A @ A.T + np.eye(n)
        d = belief_digest(mean, cov)
        assert d == _spec_digest(mean, cov)
        # the values count, not how the array holds them
        assert belief_digest(mean.astype(">f8"), cov.astype(">f8")) == d
        assert belief_digest(np.asfortranarray(cov)[0], cov) == belief_digest(cov[0], cov)
        m32 = mean.astype(np.float32)
        assert belief_digest(m32, cov) == _spec_digest(m32.astype(float), cov)
        c32 = cov.astype(np.float32)
        assert belief_digest(mean, c32) == _spec_digest(mean, c32.astype(float))


@pytest.mark.parametrize(
    ("kw", "reason", "names"),
    [
        ({"acked": MsgType.ACK_ESTIMATE}, "type", "ACK_ESTIMATE"),
        ({"status": 7}, "type", "7"),
        ({"step": -1}, "dims", "step"),
        ({"step": 1 << 32}, "dims", "step"),
        ({"at": -1}, "dims", "at"),
        ({"ref": 1 << 32}, "dims", "ref"),
        ({"cover": 0x10000, "step": 0x20000}, "dims", "cover"),
        ({"cover": 2, "status": LATE}, "reserved", "adopted"),
        ({"cover": 2, "acked": ESTIMATE}, "reserved", "adopted"),
        ({"cover": 11}, "dims", "cover 11"),
    ],
)
def test_a_bad_receipt_is_refused_for_its_reason_naming_the_field(kw, reason, names):
    args = {"acked": POLICY, "step": 10, "at": 10, "status": ADOPTED, "ref": 0, "cover": 0}
    args.update(kw)
    with pytest.raises(WireFormatError) as err:
        ReceiptMsg(**args)
    assert err.value.reason == reason
    assert names in str(err.value)


def test_a_receipt_at_the_limits_is_taken_with_its_enums():
    rc = ReceiptMsg(2, 0xFFFF_FFFF, 0xFFFF_FFFF, 1, 0xFFFF_FFFF)  # POLICY, LATE, as ints
    assert rc.acked is POLICY and rc.status is LATE and rc.msg_type is MsgType.RECEIPT_POLICY
    rc = ReceiptMsg(POLICY, 0xFFFF, 3, ADOPTED, 0, 0xFFFF)
    assert rc.cover == 0xFFFF and rc.step == 0xFFFF


@pytest.mark.parametrize("origin", [None, 7])
@pytest.mark.parametrize("name", ["full", "knots32", "knots16", "knots8z"])
@pytest.mark.parametrize("fmt", ["float32", "float64"])
def test_sized_preview_announces_the_bytes_encode_writes(rng, origin, name, fmt):
    codec = Codec(fmt)
    M = 12
    F, r = rng.standard_normal((M, 2, 4)), rng.standard_normal((M, 2))
    x_ref = rng.standard_normal((M, 4))
    msg = PolicyMsg(3, F, r, origin, x_ref=x_ref)
    size, preview = codec.sized_preview(msg, make_encoding(name))
    sent = preview()
    assert sent.k0 == 3 and sent.origin == origin
    assert size == len(codec.encode(sent, 5)) == codec.encoded_size(sent)
    assert (sent.encoding == "full") == (name == "full")


# ------------------------------------------------ refusals and their reasons
def _reseal(body: bytes) -> bytes:
    """``body`` with a valid CRC-32 (PROTOCOL.md section 7: little-endian, over all before)."""
    return body + struct.pack("<I", zlib.crc32(body))


def _cases():
    codec = Codec()
    ack = codec.encode(AckMsg(ESTIMATE, 9))
    rc = codec.encode(ReceiptMsg(POLICY, 10, 10, ADOPTED, 3), 7)
    est = codec.encode(EstimateMsg(2, np.zeros(4), np.eye(4)), 5)
    seg = codec.encode(PolicyMsg(0, np.zeros((2, 2, 4)), np.zeros((2, 2)), 4), 6)
    assert _reseal(rc[:-4]) == rc  # the CRC as the spec writes it
    status_bad = bytearray(rc[:-4])
    status_bad[4] = 9  # section 6a: byte 4 is the status
    reserved_bad = bytearray(rc[:-4])
    reserved_bad[5] = 1
    type_bad = bytearray(est[:-4])
    type_bad[1] = 0x7E
    return [
        ("ack too long", _reseal(ack[:-4] + b"\0"), "oversized"),
        ("receipt too short", _reseal(rc[:-5]), "truncated"),
        ("receipt too long", _reseal(rc[:-4] + b"\0"), "oversized"),
        ("receipt status", _reseal(bytes(status_bad)), "type"),
        ("receipt byte 5", _reseal(bytes(reserved_bad)), "reserved"),
        ("unknown type", _reseal(bytes(type_bad)), "type"),
        ("estimate header", _reseal(est[: HEADER_SIZE - 1]), "truncated"),
        ("segment header", _reseal(seg[:17]), "truncated"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_each_malformed_message_is_refused_for_its_reason(case):
    name, data, reason = _cases()[case]
    with pytest.raises(WireFormatError) as err:
        Codec().decode(data)
    assert err.value.reason == reason, name
    assert str(err.value)  # and says what is wrong


def test_what_cannot_be_encoded_is_refused_as_its_type_and_bad_integers_as_dims():
    codec = Codec()
    for call in (lambda: codec.encode(object(), 0), lambda: codec.encoded_size(object())):
        with pytest.raises(WireFormatError) as err:
            call()
        assert err.value.reason == "type" and "object" in str(err.value)
    with pytest.raises(WireFormatError) as err:
        ReceiptMsg(POLICY, 1.5, 1)
    assert err.value.reason == "dims" and "step must be an integer" in str(err.value)
    with pytest.raises(WireFormatError) as err:
        codec.encode(EstimateMsg(2, np.zeros(4), np.eye(4)), 0x10000)
    assert err.value.reason == "dims" and "seq" in str(err.value)
