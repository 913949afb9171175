"""Messages on the wire and the codec that turns them into bytes.

This module implements the byte layout fixed in ``interfaces/PROTOCOL.md``
(protocol version 2); that document is the contract, this is one
implementation of it. The robot sends :class:`EstimateMsg` (the Gaussian
p_hat_{k|k} of Sec. III-A: mean and covariance, the covariance as its upper
triangle); the operator sends :class:`PolicyMsg` (the time-varying affine
policy u_k = F_k x_k + r_k of eq. (10), Sec. III-B, valid from its first
step k0); the link layer confirms a message with an :class:`AckMsg`; the
nodes confirm what they adopted with a :class:`ReceiptMsg` (the step of the
estimate or policy, the step at which it took effect, and a digest of the
predictor), which is what keeps the two predictors in step over a link with
delay and loss.

A POLICY's body is written in one of the encodings of
:mod:`evtele.policy_codec` (PROTOCOL.md section 19), named by header byte 7:
``full`` (0, every step) or a compact one that carries the policy at a few
knots in time.

Every encoded message carries a version byte, a 16-bit sequence number and a
CRC-32 trailer. Estimates and policies carry their numbers as float32 or
float64 (a flag in the header); :meth:`Codec.decode` reads either, whatever
format the codec encodes with. Decoded arrays are float64 and read-only.

The codec never lets malformed input through: :meth:`Codec.decode` either
returns a message that re-encodes to exactly the same bytes or raises
:class:`WireFormatError` (a :class:`~evtele.errors.WireError`) whose ``reason``
says what was wrong.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, TypeAlias

import numpy as np
import numpy.typing as npt

from evtele.errors import DimensionError, WireError

__all__ = [
    "PROTOCOL_VERSION",
    "WireFormatError",
    "FloatFormat",
    "MsgType",
    "EstimateMsg",
    "PolicyMsg",
    "AckMsg",
    "ReceiptMsg",
    "ReceiptStatus",
    "Message",
    "Packet",
    "Codec",
    "crc32",
    "belief_digest",
    "estimate_size",
    "policy_size",
    "ACK_SIZE",
    "RECEIPT_SIZE",
    "HEADER_SIZE",
    "MAX_U32",
    "REJECT_REASONS",
    "MAX_COMPACT_HORIZON",
]

PROTOCOL_VERSION = 2
FloatFormat: TypeAlias = Literal["float32", "float64"]

HEADER_SIZE = 12  # version, type, seq, flags, nx, nu, reserved, step/k0
_POLICY_HEADER_SIZE = 16  # ... plus the horizon M
CRC_SIZE = 4
ACK_SIZE = 8
MAX_U32 = 0xFFFF_FFFF
_MAX_DIM = 255
_FLAG_FLOAT64 = 0x01
_FLAG_SEGMENT = 0x02  # POLICY: a u32 origin follows the horizon (section 5)
_SEGMENT_HEADER_SIZE = _POLICY_HEADER_SIZE + 4

# version u8, type u8, seq u16, flags u8, nx u8, nu u8, reserved u8, step u32
_HEADER = struct.Struct("<BBHBBBBI")
_U32 = struct.Struct("<I")
_ACK_HEAD = struct.Struct("<BBH")
# version u8, type u8, seq u16, status u8, reserved u8, cover u16, step u32, at u32, ref u32
_RECEIPT = struct.Struct("<BBHBxHIII")
RECEIPT_SIZE = _RECEIPT.size + CRC_SIZE  # 24

#: Every reason the codec gives for refusing bytes (``WireFormatError.reason``).
REJECT_REASONS = (
    "truncated",  # shorter than the header or than the header's dimensions imply
    "oversized",  # longer than the header's dimensions imply
    "version",  # version byte is not PROTOCOL_VERSION
    "crc",  # CRC-32 trailer does not match
    "type",  # unknown message type
    "reserved",  # a reserved bit or byte is not zero
    "dims",  # nx, nu or the horizon is out of range for the type
    "non_finite",  # a NaN or infinity among the numbers
    "encoding",  # a POLICY's encoding id (header byte 7) is unknown
    "body",  # a compact POLICY body breaks its rules (knot gaps, zlib stream)
)

#: Largest horizon a compact POLICY may announce (a full one is bounded by its size).
MAX_COMPACT_HORIZON = 1 << 20


class WireFormatError(WireError):
    """A :class:`~evtele.errors.WireError` that says which rule was broken.

    ``reason`` is one of :data:`REJECT_REASONS`; transports count rejections
    under it.
    """

    def __init__(self, message: str, *, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class MsgType(IntEnum):
    """Message type codes (header byte 1)."""

    ESTIMATE = 0x01
    POLICY = 0x02
    RECEIPT_ESTIMATE = 0x03  # operator -> robot: an estimate was adopted
    RECEIPT_POLICY = 0x04  # robot -> operator: a policy took effect (or was refused)
    ACK_ESTIMATE = 0x81
    ACK_POLICY = 0x82


_WIDTH = {"float32": 4, "float64": 8}
_DTYPE: dict[str, np.dtype[np.floating]] = {"float32": np.dtype("<f4"), "float64": np.dtype("<f8")}


def crc32(data: bytes | bytearray | memoryview) -> int:
    """CRC-32 as in IEEE 802.3 / zlib (reflected poly 0xEDB88320, init and xorout 0xFFFFFFFF).

    The check value of ``b"123456789"`` is ``0xCBF43926``.
    """
    return zlib.crc32(data) & 0xFFFF_FFFF


def _frozen_array(values: npt.ArrayLike, name: str) -> np.ndarray:
    try:
        arr = np.array(values, dtype=np.float64)  # a copy (np.array copies by default)
    except (TypeError, ValueError) as err:
        raise DimensionError(f"{name} must be an array of real numbers") from err
    arr.setflags(write=False)
    return arr


def _check_uint(value: int, name: str, limit: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise WireFormatError(f"{name} must be an integer, got {value!r}", reason="dims")
    value = int(value)
    if not 0 <= value <= limit:
        raise WireFormatError(f"{name}={value} is outside 0..{limit}", reason="dims")
    return value


def _check_dim(n: int, name: str) -> None:
    if not 1 <= n <= _MAX_DIM:
        raise DimensionError(f"{name}={n} is outside 1..{_MAX_DIM} (it travels as one byte)")


def _wrong_size(what: str, expected: int, n: int) -> WireFormatError:
    """The refusal of ``n`` bytes (not ``expected``) as ``what``."""
    reason = "oversized" if n > expected else "truncated"
    return WireFormatError(f"{what} is {expected} bytes, got {n}", reason=reason)


def _arrays_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b))


@dataclass(frozen=True, eq=False)
class EstimateMsg:
    """The robot's state estimate p_hat_{k|k} = N(mean, cov) at step ``step`` (Sec. III-A).

    ``mean`` [nx], ``cov`` [nx, nx]; both are stored as read-only float64
    copies. Only the upper triangle of ``cov`` travels, so the decoded
    covariance is exactly symmetric.
    """

    step: int
    mean: np.ndarray
    cov: np.ndarray

    def __post_init__(self) -> None:
        mean = _frozen_array(self.mean, "mean")
        cov = _frozen_array(self.cov, "cov")
        if mean.ndim != 1:
            raise DimensionError(f"mean must have shape [nx], got {mean.shape}")
        _check_dim(mean.shape[0], "nx")
        if cov.shape != (mean.shape[0], mean.shape[0]):
            raise DimensionError(
                f"cov must have shape [{mean.shape[0]}, {mean.shape[0]}], got {cov.shape}"
            )
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)

    @property
    def nx(self) -> int:
        return int(self.mean.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, EstimateMsg):
            return NotImplemented
        return (
            self.step == other.step
            and _arrays_equal(self.mean, other.mean)
            and _arrays_equal(self.cov, other.cov)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class PolicyMsg:
    """The affine policy pi_{k0}: u_k = F[k-k0] x_k + r[k-k0] for k = k0 .. k0+M-1 (eq. 10).

    ``F`` [M, nu, nx], ``r`` [M, nu]; read-only float64 copies. The input
    limits of :class:`~evtele.control.policies.AffinePolicy` do not travel:
    the robot knows its own.

    ``encoding`` names how the body is written (:mod:`evtele.policy_codec`;
    ``"full"``: every step, protocol v1's layout). ``x_ref`` [M, nx], the
    nominal states the policy was designed around, is what compact encodings
    need besides F and r; it does not travel as such. ``body`` is the compact
    body as it is on the wire: a decoded compact message keeps it, so that it
    re-encodes to the same bytes. Equality compares ``k0``, ``F`` and ``r``.
    """

    k0: int
    F: np.ndarray
    r: np.ndarray
    origin: int | None = None  # a segment: the decision step of the policy it belongs to
    encoding: str = "full"
    x_ref: np.ndarray | None = None
    body: bytes | None = None

    def __post_init__(self) -> None:
        if self.origin is not None:
            _check_uint(self.origin, "origin", MAX_U32)
            object.__setattr__(self, "origin", int(self.origin))
        F = _frozen_array(self.F, "F")
        r = _frozen_array(self.r, "r")
        if F.ndim != 3:
            raise DimensionError(f"F must have shape [M, nu, nx], got {F.shape}")
        M, nu, nx = F.shape
        if M < 1:
            raise DimensionError("a policy needs a horizon M >= 1")
        _check_dim(nu, "nu")
        _check_dim(nx, "nx")
        if r.shape != (M, nu):
            raise DimensionError(f"r must have shape [{M}, {nu}], got {r.shape}")
        object.__setattr__(self, "F", F)
        object.__setattr__(self, "r", r)
        if self.x_ref is not None:
            x_ref = _frozen_array(self.x_ref, "x_ref")
            if x_ref.ndim != 2 or x_ref.shape[0] < M or x_ref.shape[1] != nx:
                raise DimensionError(f"x_ref must have shape [>= {M}, {nx}], got {x_ref.shape}")
            object.__setattr__(self, "x_ref", x_ref[:M])

    @property
    def horizon(self) -> int:
        return int(self.F.shape[0])

    @property
    def origin_step(self) -> int:
        """The decision step of the policy: ``origin``, or ``k0`` for a whole policy."""
        return self.k0 if self.origin is None else int(self.origin)

    @property
    def nu(self) -> int:
        return int(self.F.shape[1])

    @property
    def nx(self) -> int:
        return int(self.F.shape[2])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PolicyMsg):
            return NotImplemented
        return (
            self.k0 == other.k0
            and self.origin == other.origin
            and _arrays_equal(self.F, other.F)
            and _arrays_equal(self.r, other.r)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class AckMsg:
    """Positive acknowledgement of the message of type ``acked`` with sequence number ``seq``."""

    acked: MsgType
    seq: int

    def __post_init__(self) -> None:
        if self.acked not in (MsgType.ESTIMATE, MsgType.POLICY):
            raise WireFormatError(
                f"only estimates and policies are acknowledged, not {self.acked!r}", reason="type"
            )
        object.__setattr__(self, "acked", MsgType(self.acked))
        _check_uint(self.seq, "seq", 0xFFFF)


class ReceiptStatus(IntEnum):
    """What a node did with the estimate or policy a :class:`ReceiptMsg` confirms."""

    ADOPTED = 0  # estimate: the operator reset its predictor to it; policy: switched at k0
    LATE = 1  # policy: arrived after k0, the robot switched at ``at`` > k0
    REFUSED = 2  # policy: older than the one in use (or unusable); the robot did not switch


@dataclass(frozen=True)
class ReceiptMsg:
    """A node's confirmation of an estimate (``acked=ESTIMATE``) or a policy (``POLICY``).

    ``step`` identifies what is confirmed: the estimate's step, or the
    policy's first step k0. ``at`` is when it took effect: the operator's
    step when it adopted the estimate, or the robot's switch step of the
    policy. ``ref`` is, for an estimate, :func:`belief_digest` of the
    operator's predictor at step ``at``, which lets the robot detect that the
    two predictors disagree; for a policy, the policy's origin (the decision
    step it was computed at), which with ``step`` names the segment.

    ``cover`` (policies only) makes the receipt cumulative: every segment of
    the same origin with ``step - cover <= k0 < step`` also took effect at its
    own k0, so one receipt that arrives makes up for earlier ones lost.
    """

    acked: MsgType
    step: int
    at: int
    status: ReceiptStatus = ReceiptStatus.ADOPTED
    ref: int = 0
    cover: int = 0

    def __post_init__(self) -> None:
        if self.acked not in (MsgType.ESTIMATE, MsgType.POLICY):
            raise WireFormatError(
                f"receipts confirm estimates and policies, not {self.acked!r}", reason="type"
            )
        object.__setattr__(self, "acked", MsgType(self.acked))
        try:
            object.__setattr__(self, "status", ReceiptStatus(self.status))
        except ValueError:
            raise WireFormatError(
                f"unknown receipt status {self.status!r}", reason="type"
            ) from None
        _check_uint(self.step, "step", MAX_U32)
        _check_uint(self.at, "at", MAX_U32)
        _check_uint(self.ref, "ref", MAX_U32)
        _check_uint(self.cover, "cover", 0xFFFF)
        if self.cover and (self.acked != MsgType.POLICY or self.status != ReceiptStatus.ADOPTED):
            raise WireFormatError(
                "only a receipt of an adopted policy segment covers earlier ones", reason="reserved"
            )
        if self.cover > self.step:
            raise WireFormatError(
                f"cover {self.cover} reaches before step 0 (step {self.step})", reason="dims"
            )

    @property
    def msg_type(self) -> MsgType:
        if self.acked == MsgType.ESTIMATE:
            return MsgType.RECEIPT_ESTIMATE
        return MsgType.RECEIPT_POLICY


def belief_digest(mean: np.ndarray, cov: np.ndarray) -> int:
    """CRC-32 of a belief's float64 mean and covariance (little-endian, row-major)."""
    m = np.ascontiguousarray(mean, dtype="<f8")
    c = np.ascontiguousarray(cov, dtype="<f8")
    return zlib.crc32(c.tobytes(), zlib.crc32(m.tobytes())) & 0xFFFF_FFFF


Message: TypeAlias = EstimateMsg | PolicyMsg | AckMsg | ReceiptMsg


@dataclass(frozen=True)
class Packet:
    """A decoded message together with its header fields."""

    msg: Message
    msg_type: MsgType
    seq: int
    float_format: FloatFormat | None  # None for acknowledgements
    size: int  # encoded bytes, CRC included
    version: int = PROTOCOL_VERSION


def estimate_size(nx: int, float_format: FloatFormat = "float32") -> int:
    """Encoded bytes of an estimate: 12 + w (nx + nx(nx+1)/2) + 4, w = 4 or 8."""
    return HEADER_SIZE + _WIDTH[float_format] * (nx + nx * (nx + 1) // 2) + CRC_SIZE


def policy_size(
    nx: int, nu: int, horizon: int, float_format: FloatFormat = "float32", segment: bool = False
) -> int:
    """Encoded bytes of a policy: 16 (20 for a segment) + w M nu (nx + 1) + 4, w = 4 or 8."""
    head = _SEGMENT_HEADER_SIZE if segment else _POLICY_HEADER_SIZE
    return head + _WIDTH[float_format] * horizon * nu * (nx + 1) + CRC_SIZE


_TRIU: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(n)``, read-only and kept per ``n``: it costs about 40 us, and
    every estimate is encoded and decoded twice (its wire image, then the link)."""
    iu = _TRIU.get(n)
    if iu is None:
        rows, cols = np.triu_indices(n)
        rows.setflags(write=False)
        cols.setflags(write=False)
        iu = _TRIU[n] = (rows, cols)
    return iu


@dataclass(frozen=True)
class Codec:
    """Encoder/decoder of protocol version 1; ``float_format`` is what :meth:`encode` writes."""

    float_format: FloatFormat = "float32"

    def __post_init__(self) -> None:
        if self.float_format not in _WIDTH:
            raise WireFormatError(
                f"float_format must be 'float32' or 'float64', got {self.float_format!r}",
                reason="type",
            )

    # ---------------------------------------------------------------- encode
    def encode(self, msg: Message, seq: int | None = None) -> bytes:
        """Bytes of ``msg`` with sequence number ``seq`` (0..65535), CRC-32 appended.

        For an :class:`AckMsg` the header's sequence field is the acknowledged
        message's, so ``seq`` must be omitted or equal ``msg.seq``. Raises
        :class:`WireError` for a sequence number out of range and for
        numbers that are not finite in the chosen float format.
        """
        if isinstance(msg, AckMsg):
            if seq is not None and seq != msg.seq:
                raise WireFormatError(
                    f"an ack carries the acked seq {msg.seq}, not {seq}", reason="dims"
                )
            head = _ACK_HEAD.pack(PROTOCOL_VERSION, int(msg.acked) | 0x80, msg.seq)
            return head + _U32.pack(crc32(head))
        if seq is None:
            raise WireFormatError(
                "estimates, policies and receipts need a sequence number", reason="dims"
            )
        if isinstance(msg, ReceiptMsg):
            seq = _check_uint(seq, "seq", 0xFFFF)
            fields = (msg.status, msg.cover, msg.step, msg.at, msg.ref)
            head = _RECEIPT.pack(PROTOCOL_VERSION, msg.msg_type, seq, *fields)
            return head + _U32.pack(crc32(head))
        seq = _check_uint(seq, "seq", 0xFFFF)
        flags = _FLAG_FLOAT64 if self.float_format == "float64" else 0
        if isinstance(msg, EstimateMsg):
            step = _check_uint(msg.step, "step", MAX_U32)
            head = _HEADER.pack(PROTOCOL_VERSION, MsgType.ESTIMATE, seq, flags, msg.nx, 0, 0, step)
            iu = _triu(msg.nx)
            body = np.concatenate([msg.mean, msg.cov[iu]])
        elif isinstance(msg, PolicyMsg):
            k0 = _check_uint(msg.k0, "k0", MAX_U32)
            M, nu, nx = msg.F.shape
            _check_uint(M, "horizon", MAX_U32)
            if msg.body is not None or msg.encoding != "full":
                wire_id, pbody = self._compact_body(msg)
                cflags = 0 if msg.origin is None else _FLAG_SEGMENT
                out = _HEADER.pack(
                    PROTOCOL_VERSION, MsgType.POLICY, seq, cflags, nx, nu, wire_id, k0
                )
                out += _U32.pack(M)
                if msg.origin is not None:
                    out += _U32.pack(msg.origin)
                out += pbody
                return out + _U32.pack(crc32(out))
            if msg.origin is not None:
                flags |= _FLAG_SEGMENT
            head = _HEADER.pack(PROTOCOL_VERSION, MsgType.POLICY, seq, flags, nx, nu, 0, k0)
            head += _U32.pack(M)
            if msg.origin is not None:
                head += _U32.pack(msg.origin)
            # per step: F_k row-major [nu, nx], then r_k [nu]
            body = np.concatenate([msg.F.reshape(M, nu * nx), msg.r], axis=1)
        else:
            raise WireFormatError(f"cannot encode {type(msg).__name__}", reason="type")
        with np.errstate(over="ignore", invalid="ignore"):
            raw = body.astype(_DTYPE[self.float_format])
        if not np.isfinite(raw).all():
            raise WireFormatError(
                f"{type(msg).__name__} holds values that are not finite in {self.float_format}",
                reason="non_finite",
            )
        out = head + raw.tobytes()
        return out + _U32.pack(crc32(out))

    def _compact_body(self, msg: PolicyMsg) -> tuple[int, bytes]:
        """(encoding id, body) of a compact policy: its kept body, or a fresh encoding."""
        from evtele import policy_codec

        if msg.horizon > MAX_COMPACT_HORIZON:
            raise WireFormatError(
                f"a compact policy covers at most {MAX_COMPACT_HORIZON} steps", reason="dims"
            )
        if msg.body is not None:
            return policy_codec.wire_id_of(msg.encoding), msg.body
        enc = policy_codec.make_encoding(msg.encoding)
        return enc.wire_id, enc.encode_body(msg.F, msg.r, msg.x_ref, self.float_format)

    def preview(self, msg: PolicyMsg, encoding, body: bytes | None = None) -> PolicyMsg:
        """``msg`` as a peer decodes it when written with ``encoding`` (a PolicyEncoding).

        A compact result keeps its body, so sending it puts exactly these
        numbers on the robot. ``body``: the compact body ``encoding`` already
        wrote for ``msg`` (it is then not encoded again).
        """
        from evtele import policy_codec

        if encoding.wire_id == 0:
            plain = PolicyMsg(msg.k0, msg.F, msg.r, msg.origin)
            decoded = self.decode(self.encode(plain, 0))
            assert isinstance(decoded, PolicyMsg)
            return decoded
        if body is None:
            body = encoding.encode_body(msg.F, msg.r, msg.x_ref, self.float_format)
        F, r = policy_codec.decode_body(encoding.wire_id, body, msg.horizon, msg.nu, msg.nx)
        name = policy_codec.encoding_name(encoding.wire_id)
        return PolicyMsg(msg.k0, F, r, origin=msg.origin, encoding=name, body=body)

    def sized_preview(self, msg: PolicyMsg, encoding) -> tuple[int, Callable[[], PolicyMsg]]:
        """``(bytes of msg written with encoding, a function returning preview(msg, encoding))``:
        the body is encoded now, decoded only if the function is called."""
        if encoding.wire_id == 0:
            size = policy_size(
                msg.nx, msg.nu, msg.horizon, self.float_format, msg.origin is not None
            )
            return size, lambda: self.preview(msg, encoding)
        body = encoding.encode_body(msg.F, msg.r, msg.x_ref, self.float_format)
        head = _POLICY_HEADER_SIZE if msg.origin is None else _SEGMENT_HEADER_SIZE
        return head + len(body) + CRC_SIZE, lambda: self.preview(msg, encoding, body=body)

    def encoded_size(self, msg: Message) -> int:
        """Bytes :meth:`encode` produces for ``msg`` (a fresh compact policy is encoded)."""
        if isinstance(msg, AckMsg):
            return ACK_SIZE
        if isinstance(msg, ReceiptMsg):
            return RECEIPT_SIZE
        if isinstance(msg, EstimateMsg):
            return estimate_size(msg.nx, self.float_format)
        if isinstance(msg, PolicyMsg):
            if msg.body is not None:
                head = _POLICY_HEADER_SIZE if msg.origin is None else _SEGMENT_HEADER_SIZE
                return head + len(msg.body) + CRC_SIZE
            if msg.encoding != "full":
                return len(self.encode(msg, 0))
            return policy_size(
                msg.nx, msg.nu, msg.horizon, self.float_format, msg.origin is not None
            )
        raise WireFormatError(f"cannot encode {type(msg).__name__}", reason="type")

    def roundtrip(self, msg: Message, seq: int | None = None) -> tuple[bytes, Message]:
        """``(encode(msg, seq), decode(those bytes))``: the bytes and what a peer decodes."""
        data = self.encode(msg, seq)
        return data, self.decode(data)

    # ---------------------------------------------------------------- decode
    def decode(self, data: bytes | bytearray | memoryview) -> Message:
        """The message in ``data``; raises :class:`WireError` (with ``reason``) if malformed."""
        return self.unpack(data).msg

    def unpack(self, data: bytes | bytearray | memoryview) -> Packet:
        """Like :meth:`decode`, with the header fields (sequence number, float format, size)."""
        data = bytes(data)
        n = len(data)
        if n < ACK_SIZE:
            raise WireFormatError(
                f"{n} bytes is shorter than any message ({ACK_SIZE})", reason="truncated"
            )
        if data[0] != PROTOCOL_VERSION:
            raise WireFormatError(
                f"protocol version {data[0]} is not supported (expected {PROTOCOL_VERSION})",
                reason="version",
            )
        (crc_sent,) = _U32.unpack_from(data, n - CRC_SIZE)
        crc_calc = crc32(memoryview(data)[: n - CRC_SIZE])
        if crc_sent != crc_calc:
            raise WireFormatError(
                f"CRC-32 mismatch: sent {crc_sent:#010x}, computed {crc_calc:#010x}", reason="crc"
            )
        try:
            msg_type = MsgType(data[1])
        except ValueError:
            raise WireFormatError(f"unknown message type {data[1]:#04x}", reason="type") from None
        if msg_type in (MsgType.ACK_ESTIMATE, MsgType.ACK_POLICY):
            if n != ACK_SIZE:
                raise _wrong_size("an ack", ACK_SIZE, n)
            _, _, seq = _ACK_HEAD.unpack_from(data)
            ack = AckMsg(MsgType(int(msg_type) & 0x7F), seq)
            return Packet(ack, msg_type, seq, None, n)
        if msg_type in (MsgType.RECEIPT_ESTIMATE, MsgType.RECEIPT_POLICY):
            if n != RECEIPT_SIZE:
                raise _wrong_size("a receipt", RECEIPT_SIZE, n)
            if data[5]:
                raise WireFormatError("reserved receipt byte 5 is not zero", reason="reserved")
            _, _, seq, status, cover, step, at, ref = _RECEIPT.unpack_from(data)
            acked = MsgType.ESTIMATE if msg_type == MsgType.RECEIPT_ESTIMATE else MsgType.POLICY
            if status not in ReceiptStatus._value2member_map_:
                raise WireFormatError(f"unknown receipt status {status}", reason="type")
            receipt = ReceiptMsg(acked, step, at, ReceiptStatus(status), ref, cover)
            return Packet(receipt, msg_type, seq, None, n)
        return self._unpack_numeric(data, msg_type)

    def _unpack_numeric(self, data: bytes, msg_type: MsgType) -> Packet:
        n = len(data)
        min_size = (HEADER_SIZE if msg_type == MsgType.ESTIMATE else _POLICY_HEADER_SIZE) + CRC_SIZE
        if n < min_size:
            raise WireFormatError(
                f"{n} bytes is shorter than the {msg_type.name} header", reason="truncated"
            )
        _, _, seq, flags, nx, nu, reserved, step = _HEADER.unpack_from(data)
        if msg_type == MsgType.POLICY and reserved:  # byte 7 of a POLICY: its encoding id
            return self._unpack_compact(data, seq, flags, nx, nu, reserved, step)
        allowed = (_FLAG_FLOAT64 | _FLAG_SEGMENT) if msg_type == MsgType.POLICY else _FLAG_FLOAT64
        segment = bool(flags & _FLAG_SEGMENT) and msg_type == MsgType.POLICY
        if segment and n < _SEGMENT_HEADER_SIZE + CRC_SIZE:
            raise WireFormatError(f"{n} bytes is shorter than a segment header", reason="truncated")
        if flags & ~allowed or reserved:
            raise WireFormatError(
                f"reserved bits set (flags {flags:#04x}, byte 7 {reserved:#04x})", reason="reserved"
            )
        fmt: FloatFormat = "float64" if flags & _FLAG_FLOAT64 else "float32"
        if nx == 0:
            raise WireFormatError("nx = 0", reason="dims")
        if msg_type == MsgType.ESTIMATE:
            if nu != 0:
                raise WireFormatError(f"an estimate has nu = 0, got {nu}", reason="dims")
            expected = estimate_size(nx, fmt)
        else:
            (M,) = _U32.unpack_from(data, HEADER_SIZE)
            if nu == 0 or M == 0:
                raise WireFormatError(
                    f"a policy needs nu >= 1 and M >= 1, got nu={nu}, M={M}", reason="dims"
                )
            expected = policy_size(nx, nu, M, fmt, segment)
        if n != expected:
            raise _wrong_size(f"{msg_type.name} of these dimensions", expected, n)
        offset = HEADER_SIZE if msg_type == MsgType.ESTIMATE else _POLICY_HEADER_SIZE
        origin = None
        if segment:
            (origin,) = _U32.unpack_from(data, _POLICY_HEADER_SIZE)
            offset = _SEGMENT_HEADER_SIZE
        count = (n - offset - CRC_SIZE) // _WIDTH[fmt]
        # float32 values are widened (exactly) to float64 by the messages, which copy them
        values = np.frombuffer(data, dtype=_DTYPE[fmt], count=count, offset=offset)
        if not np.isfinite(values).all():
            raise WireFormatError(
                f"{msg_type.name} holds NaN or infinite values", reason="non_finite"
            )
        msg: Message
        if msg_type == MsgType.ESTIMATE:
            mean = values[:nx]
            cov = np.zeros((nx, nx))
            iu = _triu(nx)
            cov[iu] = values[nx:]
            cov.T[iu] = values[nx:]
            msg = EstimateMsg(step, mean, cov)
        else:
            per_step = values.reshape(M, nu * (nx + 1))
            F = per_step[:, : nu * nx].reshape(M, nu, nx)
            msg = PolicyMsg(step, F, per_step[:, nu * nx :], origin)
        return Packet(msg, msg_type, seq, fmt, n)

    def _unpack_compact(
        self, data: bytes, seq: int, flags: int, nx: int, nu: int, wire_id: int, k0: int
    ) -> Packet:
        from evtele import policy_codec

        if flags & ~_FLAG_SEGMENT:
            raise WireFormatError(
                f"a compact policy has flags 0 or 2 (segment), got {flags:#04x}", reason="reserved"
            )
        segment = bool(flags & _FLAG_SEGMENT)
        offset = _SEGMENT_HEADER_SIZE if segment else _POLICY_HEADER_SIZE
        if len(data) < offset + CRC_SIZE:
            raise WireFormatError(
                f"{len(data)} bytes is shorter than a segment header", reason="truncated"
            )
        name = policy_codec.encoding_name(wire_id)
        (M,) = _U32.unpack_from(data, HEADER_SIZE)
        if nx == 0 or nu == 0 or not 1 <= M <= MAX_COMPACT_HORIZON:
            raise WireFormatError(
                f"a compact policy needs nx, nu >= 1 and 1 <= M <= {MAX_COMPACT_HORIZON}, "
                f"got nx={nx}, nu={nu}, M={M}",
                reason="dims",
            )
        origin = _U32.unpack_from(data, _POLICY_HEADER_SIZE)[0] if segment else None
        body = data[offset : len(data) - CRC_SIZE]
        F, r = policy_codec.decode_body(wire_id, body, M, nu, nx)
        msg = PolicyMsg(k0, F, r, origin=origin, encoding=name, body=body)
        return Packet(msg, MsgType.POLICY, seq, "float32", len(data))
