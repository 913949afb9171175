"""Policy encodings: how the body of a POLICY message carries ``F [M, nu, nx]`` and ``r [M, nu]``.

The byte layouts are fixed in ``interfaces/PROTOCOL.md`` (section "Policy
encodings"); this module is one implementation. The encoding travels in byte
7 of the POLICY header (the *encoding id*):

- ``0x00`` ``full``: every step's F_t and r_t as float32/float64 (protocol v1's
  policy body, unchanged byte for byte);
- ``0x01`` / ``0x02`` / ``0x03`` ``knots32`` / ``knots16`` / ``knots8``: the
  policy in its *nominal form* ``u = u_bar_t + F_t (x - x_bar_t)``, with
  ``u_bar_t = F_t x_bar_t + r_t`` and ``x_bar_t`` the nominal state the policy
  was designed around, sampled at a few *knots* in time and linearly
  interpolated between them; knot values as float32, or as 16/8-bit integers
  with a float32 offset and step per block of 16 knots;
- bit 7 set (``0x81``..``0x83``, names ending in ``z``): the same body
  compressed as one zlib stream (RFC 1950).

Why the nominal form: near the end of a horizon the gains reach 10^3 and
``r_t`` nearly cancels ``F_t x_t``; any rounding of ``F`` and ``r`` separately
is multiplied by ``|x|`` and swamps the input (float16 of F and r raises J
a hundredfold on the paper's arm). In the nominal form a gain error only
multiplies the deviation ``x - x_bar_t``, which is small.

The decoder is deterministic and fixed by the spec (interpolation weights,
evaluation order of ``r_t``), so the operator and the robot decode the same
bytes to the same float64 numbers. The encoder's choice of knots (a relative
tolerance, :class:`KnotsEncoding`) is not part of the wire: any knot set is
valid. A preset is named ``NAME`` or ``NAME:TOL`` (``knots16z:0.03``).

:class:`PolicySelector` is what the operator uses: for ``auto`` it encodes
the new policy with a ladder of presets and picks the smallest whose decoded
policy has ``J(k, x_check_k)`` within ``policy_tolerance`` (relative) of the
full policy's.
"""

from __future__ import annotations

import math
import zlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evtele.errors import ConfigError

__all__ = [
    "PolicyEncoding",
    "FullEncoding",
    "KnotsEncoding",
    "ENCODING_IDS",
    "DEFAULT_POLICY_ENCODING",
    "DEFAULT_POLICY_TOLERANCE",
    "AUTO_LADDER",
    "available_encodings",
    "make_encoding",
    "encoding_name",
    "decode_body",
    "knots_body_size",
    "wire_id_of",
    "clear_knot_cache",
    "check_encoding_name",
    "MAX_INFLATED",
    "BLOCK",
    "PolicySelector",
    "Selection",
]

#: What a task uses when it does not say (``[wire] policy_encoding``).
DEFAULT_POLICY_ENCODING = "auto"
#: ``auto`` accepts an encoding whose decoded J is within this fraction of the full policy's.
DEFAULT_POLICY_TOLERANCE = 1e-4

BLOCK = 16  # knots per block of integer offsets and steps
#: A zlib body may inflate to at most this many bytes (else ``oversized``).
MAX_INFLATED = 1 << 26
_ZLIB = 0x80
_LAYOUTS = {0x01: 32, 0x02: 16, 0x03: 8}  # layout id -> bits per knot value
#: wire id -> layout name (the decoder's table; PROTOCOL.md lists the same)
ENCODING_IDS: dict[int, str] = {
    0x00: "full",
    0x01: "knots32",
    0x02: "knots16",
    0x03: "knots8",
    0x81: "knots32z",
    0x82: "knots16z",
    0x83: "knots8z",
}
_IDS = {name: i for i, name in ENCODING_IDS.items()}
_DEFAULT_KNOT_TOL = 1e-2

#: ``auto`` tries these presets (smallest first after encoding) before falling back to ``full``.
AUTO_LADDER = (
    "knots16z:0.3",
    "knots8z:0.03",
    "knots16z:0.1",
    "knots16z:0.03",
    "knots16z:0.01",
    "knots16z:0.003",
    "knots32z:0.001",
)


def _wire_error(message: str, reason: str) -> Exception:
    from evtele.wire import WireFormatError  # wire imports this module lazily

    return WireFormatError(message, reason=reason)


# ------------------------------------------------------------------ encodings
class PolicyEncoding(ABC):
    """One way of writing a policy body. ``wire_id`` goes into header byte 7."""

    name: str
    wire_id: int

    @abstractmethod
    def encode_body(
        self, F: np.ndarray, r: np.ndarray, x_ref: np.ndarray | None, float_format: str
    ) -> bytes:
        """Body bytes (after the 16-byte policy header, before the CRC).

        ``F [M, nu, nx]``, ``r [M, nu]``; ``x_ref [M, nx]`` the nominal states
        the policy was designed around (``None``: zeros).
        """

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


class FullEncoding(PolicyEncoding):
    """``full``: protocol v1's body, every step in the codec's float format."""

    name = "full"
    wire_id = 0x00

    def encode_body(self, F, r, x_ref, float_format):  # noqa: ARG002 - x_ref unused
        """Every step: F_t row by row, then r_t, little-endian (PROTOCOL.md section 5).

        evtele.wire.Codec writes this layout itself (with its finiteness check);
        this is the same bytes, for code that works through the registry.
        """
        F = np.asarray(F, dtype=float)
        M, nu, nx = F.shape
        rows = np.concatenate([F.reshape(M, nu * nx), np.asarray(r, dtype=float)], axis=1)
        dtype = "<f8" if float_format == "float64" else "<f4"
        return rows.astype(dtype).tobytes()


@dataclass(frozen=True, repr=False)
class KnotsEncoding(PolicyEncoding):
    """Nominal form at knots; ``bits`` 32 (float32), 16 or 8; ``compress``: zlib on top.

    ``tol``: the encoder puts a knot wherever linear interpolation from the
    last knot would miss some series by more than ``tol`` times that series'
    largest magnitude over the segment (not part of the wire format).
    """

    bits: int = 16
    compress: bool = True
    tol: float = _DEFAULT_KNOT_TOL

    def __post_init__(self) -> None:
        if self.bits not in (32, 16, 8):
            raise ConfigError(f"knot bits={self.bits}: use 32, 16 or 8")
        if not (math.isfinite(self.tol) and self.tol >= 0):
            raise ConfigError(f"knot tolerance {self.tol!r} must be a finite number >= 0")

    @property
    def base_name(self) -> str:
        return f"knots{self.bits}" + ("z" if self.compress else "")

    @property
    def name(self) -> str:  # type: ignore[override]
        if self.tol == _DEFAULT_KNOT_TOL:
            return self.base_name
        return f"{self.base_name}:{self.tol:g}"

    @property
    def wire_id(self) -> int:  # type: ignore[override]
        return _IDS[self.base_name]

    def encode_body(self, F, r, x_ref, float_format):  # noqa: ARG002 - format fixed by the id
        series = _SERIES.get(F, r, x_ref)
        knots = _KNOTS.get(series, self.tol, F.shape[1], F.shape[2])
        raw = _pack_knots(series[knots], knots, self.bits)
        return zlib.compress(raw, 9) if self.compress else raw


def nominal_series(F: np.ndarray, r: np.ndarray, x_ref: np.ndarray | None) -> np.ndarray:
    """``[M, S]``: the S = nu nx + nu + nx series F_t[i][j], u_bar_t[i], x_bar_t[j], wire order."""
    M, nu, nx = F.shape
    xb = np.zeros((M, nx)) if x_ref is None else np.asarray(x_ref, dtype=float)[:M]
    ub = np.einsum("tij,tj->ti", F, xb) + r
    return np.concatenate([F.reshape(M, nu * nx), ub, xb], axis=1)


class _SeriesMemo:
    """The nominal series of the last policy: ``auto`` encodes the same arrays (a message's
    read-only ``F``, ``r``, ``x_ref``) with every preset of its ladder."""

    def __init__(self) -> None:
        self._last: tuple[object, object, object, np.ndarray] | None = None

    def get(self, F: np.ndarray, r: np.ndarray, x_ref: np.ndarray | None) -> np.ndarray:
        last = self._last
        if last is not None and last[0] is F and last[1] is r and last[2] is x_ref:
            return last[3]
        series = nominal_series(F, r, x_ref)
        # the same objects stand for the same numbers only if nobody can write them
        frozen = all(_frozen(a) for a in (F, r) + (() if x_ref is None else (x_ref,)))
        if frozen:
            series.setflags(write=False)
        self._last = (F, r, x_ref, series) if frozen else None
        return series


def _frozen(a: object) -> bool:
    """``a`` is an array that neither it nor any array it views can be written through."""
    while isinstance(a, np.ndarray):
        if a.flags.writeable:
            return False
        a = a.base
    return a is None


_SERIES = _SeriesMemo()


def choose_knots(series: np.ndarray, tol: float, nu: int, nx: int) -> np.ndarray:
    """Knot steps ``[N]`` (0 first, M-1 last, gaps 1..65535) for linear interpolation.

    Greedy: from each knot, the farthest next knot (found by doubling, then
    bisection) such that, over the segment, interpolation misses each gain
    and nominal input by at most ``tol`` times its largest magnitude there,
    and the nominal-state error, multiplied by the gains, moves the input by
    at most ``tol`` times the largest nominal input there.
    """
    return _choose_knots_floored(series, tol, nu, nx, _knot_floors(series, nu, nx))


def _knot_floors(series: np.ndarray, nu: int, nx: int) -> tuple[np.ndarray, float, bool]:
    """What :func:`choose_knots` needs of ``series`` at any tolerance: the floors of the
    magnitudes (``[nu nx + nu]``, and the nominal inputs'), and whether all is finite."""
    nF = nu * nx
    n_rel = nF + nu
    mag = np.abs(series).max(axis=0)
    floor = 1e-9 * mag[:n_rel] + 1e-300
    u_floor = 1e-6 * mag[nF:n_rel].max(initial=0.0) + 1e-12
    return floor, float(u_floor), bool(np.isfinite(mag).all())


def _choose_knots_floored(
    series: np.ndarray, tol: float, nu: int, nx: int, floors: tuple[np.ndarray, float, bool]
) -> np.ndarray:
    if series.shape[0] == 1:
        return np.zeros(1, dtype=np.int64)
    floor, u_floor, finite = floors
    from evtele._codec_kernels import choose_knots_fast

    # the same knots, compiled
    fast = choose_knots_fast(series, tol, nu, nx, floor, u_floor, finite=finite)
    if fast is not None:
        return fast
    return _choose_knots_reference(series, tol, nu, nx, floor, u_floor)


def _choose_knots_reference(
    series: np.ndarray, tol: float, nu: int, nx: int, floor: np.ndarray, u_floor: float
) -> np.ndarray:
    """:func:`choose_knots` in numpy (the definition the compiled kernel must match)."""
    M = series.shape[0]
    nF = nu * nx
    n_rel = nF + nu

    def fits(a: int, b: int) -> bool:
        seg = series[a : b + 1]
        w = (np.arange(b - a + 1) / (b - a))[:, None]
        err = seg[0] + (seg[-1] - seg[0]) * w - seg
        ref = np.maximum(np.abs(seg[:, :n_rel]).max(axis=0), floor)
        if not np.all(np.abs(err[:, :n_rel]) <= tol * ref):
            return False
        du = (seg[:, :nF].reshape(-1, nu, nx) * err[:, None, n_rel:]).sum(axis=2)
        u_ref = np.maximum(np.abs(seg[:, nF:n_rel]).max(axis=0), u_floor)
        return bool(np.all(np.abs(du) <= tol * u_ref))

    knots = [0]
    a = 0
    while a < M - 1:
        last = min(M - 1, a + 0xFFFF)
        good, step = a + 1, 1
        while good + step <= last and fits(a, good + step):
            good += step
            step *= 2
        hi = min(good + step, last)
        while good < hi:
            mid = (good + hi + 1) // 2
            if fits(a, mid):
                good = mid
            else:
                hi = mid - 1
        knots.append(good)
        a = good
    return np.asarray(knots, dtype=np.int64)


class _KnotMemo:
    """The knots of the last series, per tolerance: ``auto`` encodes one policy many times."""

    def __init__(self) -> None:
        self._series: np.ndarray | None = None
        self._knots: dict[float, np.ndarray] = {}
        self._floors: tuple[np.ndarray, float, bool] = (np.zeros(0), 0.0, False)

    def get(self, series: np.ndarray, tol: float, nu: int, nx: int) -> np.ndarray:
        # a comparison of the numbers costs a tenth of hashing them (a NaN: a miss)
        last = self._series
        if last is None or last.shape != series.shape or not np.array_equal(last, series):
            self._series, self._knots = series.copy(), {}
            self._floors = _knot_floors(series, nu, nx)
        if tol not in self._knots:
            self._knots[tol] = _choose_knots_floored(series, tol, nu, nx, self._floors)
        return self._knots[tol]


_KNOTS = _KnotMemo()


def clear_knot_cache() -> None:
    """Forget memoised knots (for benchmarks that time a cold encode)."""
    global _KNOTS
    _KNOTS = _KnotMemo()


def _pack_knots(values: np.ndarray, knots: np.ndarray, bits: int) -> bytes:
    """Uncompressed knots body of ``values [N, S]`` at ``knots [N]``: the integer layouts'
    numbers compiled (:func:`~evtele._codec_kernels.pack_blocks_kernel`, the same bytes
    as :func:`_pack_knots_reference`, which runs where the kernel cannot say)."""
    N, S = values.shape
    if bits == 32:
        return _pack_knots_reference(values, knots, bits)
    from evtele._codec_kernels import pack_blocks_kernel

    nb = -(-N // BLOCK)
    offsets = np.empty((S, nb), dtype=np.float32)
    steps = np.empty((S, nb), dtype=np.float32)
    delta = np.empty((S, N), dtype=np.int64)
    v = np.ascontiguousarray(values, dtype=np.float64)
    status = pack_blocks_kernel(v, bits, BLOCK, offsets, steps, delta)
    if status < 0:
        return _pack_knots_reference(values, knots, bits)
    if status == 0:
        raise _wire_error("a policy value is not finite in float32", "non_finite")
    out = [np.uint32(N).astype("<u4").tobytes(), np.diff(knots).astype("<u2").tobytes()]
    out.append(np.stack([offsets, steps], axis=2).astype("<f4").tobytes())
    out.append(delta.astype("<u2" if bits == 16 else "u1").tobytes())
    return b"".join(out)


def _pack_knots_reference(values: np.ndarray, knots: np.ndarray, bits: int) -> bytes:
    """:func:`_pack_knots` in numpy (the definition the compiled kernel must match)."""
    N, S = values.shape
    out = [np.uint32(N).astype("<u4").tobytes(), np.diff(knots).astype("<u2").tobytes()]
    if bits == 32:
        with np.errstate(over="ignore"):
            v32 = values.T.astype("<f4")
        if not np.isfinite(v32).all():
            raise _wire_error("a policy value is not finite in float32", "non_finite")
        out.append(v32.tobytes())
        return b"".join(out)
    levels = (1 << bits) - 1
    # every block of BLOCK knots at once: the same operations, element for element, as one
    # block at a time (min/max are exact; each value meets its own block's offset and step)
    starts = np.arange(0, N, BLOCK)
    with np.errstate(over="ignore", invalid="ignore"):
        lo = np.minimum.reduceat(values, starts, axis=0).T  # [S, nb]
        hi = np.maximum.reduceat(values, starts, axis=0).T
        o = lo.astype(np.float32)
        o = np.where(o.astype(float) > lo, np.nextafter(o, np.float32(-np.inf)), o)
        s = ((hi - o.astype(float)) / levels).astype(np.float32)
        s = np.where(s.astype(float) * levels + o < hi, np.nextafter(s, np.float32(np.inf)), s)
        offsets = np.ascontiguousarray(o, dtype="<f4")
        steps = np.ascontiguousarray(s, dtype="<f4")
        of = np.repeat(o.astype(float), BLOCK, axis=1)[:, :N]  # [S, N]: each knot's block
        sd = np.repeat(s.astype(float), BLOCK, axis=1)[:, :N]
        safe = np.where(sd > 0, sd, 1.0)
        qf = np.where(sd > 0, np.rint((values.T - of) / safe), 0)
        q = np.clip(qf, 0, levels).astype(np.int64)
    if not (np.isfinite(offsets).all() and np.isfinite(steps).all()):
        raise _wire_error("a policy value is not finite in float32", "non_finite")
    scales = np.stack([offsets, steps], axis=2)  # per series, per block: offset, step
    out.append(scales.astype("<f4").tobytes())
    delta = np.diff(q, axis=1, prepend=0) & levels
    out.append(delta.astype("<u2" if bits == 16 else "u1").tobytes())
    return b"".join(out)


def knots_body_size(N: int, nu: int, nx: int, bits: int) -> int:
    """Bytes of an uncompressed knots body with ``N`` knots."""
    S = nu * nx + nu + nx
    if bits == 32:
        return 4 + 2 * (N - 1) + 4 * S * N
    return 4 + 2 * (N - 1) + 8 * S * (-(-N // BLOCK)) + (bits // 8) * S * N


def decode_body(
    wire_id: int, body: bytes, M: int, nu: int, nx: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(F [M, nu, nx], r [M, nu])`` float64 from a compact body (wire id != 0).

    Raises :class:`~evtele.wire.WireFormatError`: ``encoding`` for an unknown
    id, ``body`` for a body that breaks its rules (bad zlib stream, knot gaps
    that do not end at M-1), ``truncated``/``oversized`` for a wrong length,
    ``non_finite`` for numbers that are not finite.
    """
    layout = wire_id & ~_ZLIB
    if wire_id not in ENCODING_IDS or layout not in _LAYOUTS:
        raise _wire_error(f"unknown policy encoding id {wire_id:#04x}", "encoding")
    bits = _LAYOUTS[layout]
    max_raw = min(knots_body_size(M, nu, nx, bits), MAX_INFLATED)
    if wire_id & _ZLIB:
        body = _inflate(body, max_raw)
    n = len(body)
    if n < 4:
        raise _wire_error(f"a knots body of {n} bytes has no knot count", "truncated")
    N = int(np.frombuffer(body, "<u4", 1)[0])
    if not 1 <= N <= M or (N == 1) != (M == 1):
        raise _wire_error(f"{N} knots for a horizon of {M} steps", "body")
    expected = knots_body_size(N, nu, nx, bits)
    if n != expected:
        reason = "oversized" if n > expected else "truncated"
        raise _wire_error(f"a knots body with {N} knots is {expected} bytes, got {n}", reason)
    gaps = np.frombuffer(body, "<u2", N - 1, 4).astype(np.int64)
    if np.any(gaps == 0) or int(gaps.sum()) != M - 1:
        raise _wire_error(f"knot gaps must be >= 1 and sum to M-1 = {M - 1}", "body")
    knots = np.concatenate([[0], np.cumsum(gaps)])
    S = nu * nx + nu + nx
    off = 4 + 2 * (N - 1)
    if bits == 32:
        values = np.frombuffer(body, "<f4", S * N, off).astype(np.float64).reshape(S, N)
        if not np.isfinite(values).all():
            raise _wire_error("a knot value is NaN or infinite", "non_finite")
    else:
        from evtele._codec_kernels import knot_values_kernel

        nb = -(-N // BLOCK)
        scales = np.frombuffer(body, "<f4", 2 * S * nb, off)
        delta = np.frombuffer(body, "<u2" if bits == 16 else "u1", S * N, off + 8 * S * nb)
        values = np.empty((S, N))
        if not knot_values_kernel(scales, delta, bits, BLOCK, values):
            raise _wire_error("a knot value is NaN or infinite", "non_finite")
    return _from_knots(values, knots, M, nu, nx)


def _knot_values_reference(body: bytes, off: int, S: int, N: int, bits: int) -> np.ndarray:
    """``values [S, N]`` of an integer layout's body from byte ``off`` (its scales) in numpy
    (the definition :func:`~evtele._codec_kernels.knot_values_kernel` must match)."""
    nb = -(-N // BLOCK)
    scales = np.frombuffer(body, "<f4", 2 * S * nb, off).astype(np.float64)
    scales = scales.reshape(S, nb, 2)
    off += 8 * S * nb
    delta = np.frombuffer(body, "<u2" if bits == 16 else "u1", S * N, off).astype(np.int64)
    q = np.cumsum(delta.reshape(S, N), axis=1) & ((1 << bits) - 1)
    block = np.arange(N) // BLOCK
    with np.errstate(over="ignore", invalid="ignore"):
        return scales[:, block, 0] + scales[:, block, 1] * q


def _inflate(body: bytes, max_raw: int) -> bytes:
    d = zlib.decompressobj()
    try:
        raw = d.decompress(body, max_raw + 1)
    except zlib.error as err:
        raise _wire_error(f"the zlib stream is invalid ({err})", "body") from None
    if len(raw) > max_raw:
        raise _wire_error(f"the zlib stream inflates beyond {max_raw} bytes", "oversized")
    if not d.eof or d.unused_data or d.unconsumed_tail:
        raise _wire_error("the zlib stream is incomplete or followed by other bytes", "body")
    return raw


def _from_knots(
    values: np.ndarray, knots: np.ndarray, M: int, nu: int, nx: int
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate ``values [S, N]`` to every step and form ``F`` and ``r`` (PROTOCOL.md);
    compiled (:func:`~evtele._codec_kernels.from_knots_kernel`, the same numbers as
    :func:`_from_knots_reference`)."""
    from evtele._codec_kernels import from_knots_kernel

    F = np.empty((M, nu, nx))
    r = np.empty((M, nu))
    v = np.ascontiguousarray(values, dtype=np.float64)
    k = np.ascontiguousarray(knots, dtype=np.int64)
    if not from_knots_kernel(v, k, nu, nx, F, r):
        raise _wire_error("the decoded policy is not finite", "non_finite")
    return F, r


def _from_knots_reference(
    values: np.ndarray, knots: np.ndarray, M: int, nu: int, nx: int
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_from_knots` in numpy (the definition the compiled kernel must match)."""
    t = np.arange(M)
    seg = np.searchsorted(knots, t, side="right") - 1  # a = knots[seg] <= t
    seg = np.minimum(seg, len(knots) - 1)
    a = knots[seg]
    nxt = np.minimum(seg + 1, len(knots) - 1)
    b = knots[nxt]
    w = np.where(b > a, (t - a) / np.where(b > a, b - a, 1), 0.0)  # exact ints, one division
    va, vb = values[:, seg], values[:, nxt]
    with np.errstate(over="ignore", invalid="ignore"):
        full = np.where(t == a, va, va + w * (vb - va)).T  # [M, S]; a knot keeps its value
        F = np.ascontiguousarray(full[:, : nu * nx].reshape(M, nu, nx))
        ub = full[:, nu * nx : nu * nx + nu]
        xb = full[:, nu * nx + nu :]
        r = ub.copy()
        for j in range(nx):  # r_t[i] = u_bar_t[i] - F_t[i][0] x_bar_t[0] - ... in this order
            r -= F[:, :, j] * xb[:, j, None]
    if not (np.isfinite(F).all() and np.isfinite(r).all()):
        raise _wire_error("the decoded policy is not finite", "non_finite")
    return F, r


# ------------------------------------------------------------------ registry
def _knots_factory(bits: int, z: bool) -> Callable[[float | None], PolicyEncoding]:
    def make(tol: float | None) -> PolicyEncoding:
        return KnotsEncoding(bits, z, _DEFAULT_KNOT_TOL if tol is None else tol)

    return make


def _full_factory(tol: float | None) -> PolicyEncoding:
    return FullEncoding()


_FACTORIES: dict[str, Callable[[float | None], PolicyEncoding]] = {
    "full": _full_factory,
    **{
        f"knots{bits}{'z' if z else ''}": _knots_factory(bits, z)
        for bits in (32, 16, 8)
        for z in (False, True)
    },
}


def available_encodings() -> list[str]:
    """Names accepted by :func:`make_encoding` (plus ``auto`` for the operator)."""
    return list(_FACTORIES)


def make_encoding(name: str) -> PolicyEncoding:
    """The encoding ``name`` or ``name:tol`` (a knot tolerance); an unknown name lists the rest."""
    base, _, tol_text = str(name).partition(":")
    if base not in _FACTORIES:
        names = ", ".join([*_FACTORIES, "auto"])
        raise ConfigError(f"policy encoding {name!r} is unknown; available: {names}")
    tol = None
    if tol_text:
        try:
            tol = float(tol_text)
        except ValueError:
            raise ConfigError(f"policy encoding {name!r}: {tol_text!r} is not a number") from None
        if base == "full":
            raise ConfigError("the full encoding takes no tolerance")
    return _FACTORIES[base](tol)


def wire_id_of(name: str) -> int:
    """Wire id of a layout name or preset (``"knots16z:0.03"`` -> ``0x82``)."""
    return make_encoding(name).wire_id


def encoding_name(wire_id: int) -> str:
    """Layout name of a wire id (``"full"``, ``"knots16z"``, ...)."""
    if wire_id not in ENCODING_IDS:
        raise _wire_error(f"unknown policy encoding id {wire_id:#04x}", "encoding")
    return ENCODING_IDS[wire_id]


def check_encoding_name(name: str) -> str:
    """``name`` if it is ``auto`` or a valid encoding, else a ConfigError naming the choices."""
    if name != "auto":
        make_encoding(name)
    return name


# ------------------------------------------------------------------ selection
@dataclass(frozen=True)
class Selection:
    """The message the operator will send and how it was chosen."""

    msg: object  # PolicyMsg as the robot will decode it
    encoding: str  # the preset that produced it
    J: float | None  # J of the decoded policy at (k, x_check_k), if evaluated
    candidates: int  # presets tried


class PolicySelector:
    """Turns the controller's new policy into the message to send (``encoding`` or ``auto``).

    ``cost(msg) -> float`` is J of a decoded policy message at the decision's
    ``(k, x_check_k)``; ``J_full`` the full policy's. For a fixed encoding the
    selector just encodes; for ``auto`` it goes through :data:`AUTO_LADDER`
    and ``full`` by size and takes the first that is ``full`` or has
    ``|J - J_full| <= tolerance |J_full|``: never a compact policy larger
    than the full one.
    """

    def __init__(
        self,
        encoding: str = DEFAULT_POLICY_ENCODING,
        tolerance: float = DEFAULT_POLICY_TOLERANCE,
        ladder: tuple[str, ...] = AUTO_LADDER,
    ) -> None:
        check_encoding_name(encoding)
        if not (math.isfinite(tolerance) and tolerance >= 0):
            raise ConfigError(f"policy_tolerance={tolerance!r} must be a finite number >= 0")
        self.encoding = encoding
        self.tolerance = float(tolerance)
        self.ladder = tuple(make_encoding(n) for n in ladder)

    @property
    def is_full(self) -> bool:
        return self.encoding == "full"

    def select(self, msg, codec, cost: Callable[[object], float], J_full: float) -> Selection:
        """``msg``: the full PolicyMsg (with ``x_ref``); ``codec``: the link's Codec."""
        if self.encoding != "auto":
            enc = make_encoding(self.encoding)
            decoded = codec.preview(msg, enc)
            return Selection(decoded, enc.name, None, 1)
        from evtele.wire import WireFormatError

        # Every preset is encoded for its size; with a codec that can (sized_preview),
        # only the candidates whose J is evaluated are decoded, in order of size.
        sized = getattr(codec, "sized_preview", None)
        if sized is None:

            def sized(m, e):
                decoded = codec.preview(m, e)
                return codec.encoded_size(decoded), lambda: decoded

        candidates = []
        for enc in self.ladder:
            try:
                size, decode = sized(msg, enc)
            except WireFormatError:  # e.g. a value beyond float32: this preset cannot carry it
                continue
            candidates.append((size, decode, enc))
        full = FullEncoding()
        candidates.append((*sized(msg, full), full))
        candidates.sort(key=lambda c: c[0])  # stable: equal sizes keep the ladder's order
        tried = 0
        for _, decode, enc in candidates:
            if enc is full:  # the reference itself: never send a larger compact policy
                return Selection(decode(), "full", None, tried + 1)
            try:
                decoded = decode()
            except WireFormatError:  # not finite once decoded: this preset cannot carry it
                continue
            tried += 1
            J = float(cost(decoded))
            if abs(J - J_full) <= self.tolerance * abs(J_full):
                return Selection(decoded, enc.name, J, tried)
        raise AssertionError("unreachable: full is among the candidates")
