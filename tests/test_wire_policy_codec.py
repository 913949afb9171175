"""Compact policy encodings (PROTOCOL.md section 19): golden vectors, a decoder from the spec
alone, the receiver's rules, and how the operator chooses and adopts an encoding."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evtele.errors import ConfigError
from evtele.policy_codec import (
    AUTO_LADDER,
    PolicySelector,
    available_encodings,
    make_encoding,
)
from evtele.wire import REJECT_REASONS, Codec, PolicyMsg, WireFormatError, crc32

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "interfaces" / "test_vectors"
INDEX = json.loads((VECTORS / "policy_encodings.json").read_text())["vectors"]


def _hex(name: str) -> bytes:
    return bytes.fromhex("".join((VECTORS / name).read_text().split()))


# ------------------------------------------------ a decoder written from PROTOCOL.md 18 only
def spec_decode(data: bytes) -> tuple[int, list, list]:
    """(k0, F [M][nu][nx], r [M][nu]) in plain Python floats, following section 19 step by step."""
    assert struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])
    version, mtype, _seq, flags, nx, nu, e, k0, M = struct.unpack_from("<BBHBBBBII", data)
    assert (version, mtype, flags) == (2, 2, 0) and e in (1, 2, 3, 0x81, 0x82, 0x83)
    body = data[16:-4]
    if e & 0x80:
        body = zlib.decompress(body)
    wv = {1: 4, 2: 2, 3: 1}[e & 0x7F]
    S = nu * nx + nu + nx
    (N,) = struct.unpack_from("<I", body, 0)
    gaps = struct.unpack_from(f"<{N - 1}H", body, 4)
    t = [0]
    for g in gaps:
        t.append(t[-1] + g)
    assert t[-1] == M - 1
    off = 4 + 2 * (N - 1)
    if wv == 4:
        flat = struct.unpack_from(f"<{S * N}f", body, off)
        v = [list(flat[s * N : (s + 1) * N]) for s in range(S)]
        assert len(body) == off + 4 * S * N
    else:
        nb = (N + 15) // 16
        sc = struct.unpack_from(f"<{2 * S * nb}f", body, off)
        off += 8 * S * nb
        d = struct.unpack_from(f"<{S * N}{'H' if wv == 2 else 'B'}", body, off)
        assert len(body) == off + wv * S * N
        v = []
        for s in range(S):
            q, row = 0, []
            for n in range(N):
                q = (q + d[s * N + n]) % (1 << (8 * wv))
                o, h = sc[2 * (s * nb + n // 16)], sc[2 * (s * nb + n // 16) + 1]
                row.append(o + h * q)
            v.append(row)
    F, r = [], []
    n = 0
    for step in range(M):
        while n + 1 < N and t[n + 1] <= step:
            n += 1
        if step == t[n]:
            V = [v[s][n] for s in range(S)]
        else:
            w = (step - t[n]) / (t[n + 1] - t[n])
            V = [v[s][n] + w * (v[s][n + 1] - v[s][n]) for s in range(S)]
        Ft = [[V[i * nx + j] for j in range(nx)] for i in range(nu)]
        ub, xb = V[nu * nx : nu * nx + nu], V[nu * nx + nu :]
        rt = []
        for i in range(nu):
            acc = ub[i]
            for j in range(nx):
                acc = acc - Ft[i][j] * xb[j]
            rt.append(acc)
        F.append(Ft)
        r.append(rt)
    return k0, F, r


@pytest.mark.parametrize("entry", INDEX, ids=[e["name"] for e in INDEX])
def test_compact_vector_decodes_by_the_spec_and_by_the_codec(entry) -> None:
    data = _hex(entry["file"])
    f = entry["fields"]
    assert len(data) == entry["size"] and f"{crc32(data[:-4]):08x}" == entry["crc32"]
    k0, F, r = spec_decode(data)
    assert (k0, F, r) == (f["k0"], f["F"], f["r"])  # bit for bit, binary64
    packet = Codec().unpack(data)
    msg = packet.msg
    assert isinstance(msg, PolicyMsg) and msg.encoding == entry["encoding"]
    assert msg.F.tolist() == f["F"] and msg.r.tolist() == f["r"]
    assert packet.seq == entry["seq"] and data[7] == entry["encoding_id"]
    assert Codec("float64").encode(msg, entry["seq"]) == data  # the kept body re-encodes exactly


def test_full_vectors_still_carry_encoding_id_zero() -> None:
    for name in ("policy_nx4_nu2_m3_f32", "policy_nx4_nu2_m103_f32", "policy_nx4_nu2_m3_f64"):
        data = _hex(f"{name}.hex")
        assert data[7] == 0 and Codec().decode(data).encoding == "full"  # type: ignore[union-attr]


# ------------------------------------------------ receiver rules
def _seal(head_and_body: bytes) -> bytes:
    return head_and_body + struct.pack("<I", crc32(head_and_body))


def _knots16_vector() -> bytes:
    return _hex("policy_knots16_nx4_nu2_m41.hex")


def _with(data: bytes, offset: int, value: bytes) -> bytes:
    raw = bytearray(data[:-4])
    raw[offset : offset + len(value)] = value
    return _seal(bytes(raw))


def _reason(data: bytes) -> str:
    with pytest.raises(WireFormatError) as info:
        Codec().unpack(data)
    assert info.value.reason in REJECT_REASONS
    return info.value.reason


def test_receiver_rules_of_section_16() -> None:
    good = _knots16_vector()
    assert _reason(_with(good, 7, b"\x04")) == "encoding"
    assert _reason(_with(good, 7, b"\x80")) == "encoding"  # zlib over full is not defined
    assert _reason(_with(good, 4, b"\x01")) == "reserved"  # flags must be 0
    assert _reason(_with(good, 12, struct.pack("<I", (1 << 20) + 1))) == "dims"
    assert _reason(_with(good, 12, struct.pack("<I", 42))) == "body"  # gaps sum to 40, not 41
    assert _reason(_with(good, 16, struct.pack("<I", 21))) == "truncated"  # 21 knots need more
    assert _reason(_with(good, 16, struct.pack("<I", 0))) == "body"
    assert _reason(_with(good, 20, b"\x00\x00")) == "body"  # a gap of 0
    assert _reason(_seal(good[:-4] + b"\x00")) == "oversized"
    assert _reason(_seal(good[:-5])) == "truncated"
    nan_offset = _with(good, 16 + 4 + 2 * 19, struct.pack("<f", float("nan")))
    assert _reason(nan_offset) == "non_finite"
    z = _hex("policy_knots8z_nx4_nu2_m200.hex")
    assert _reason(_seal(z[:-5])) == "body"  # stream cut short
    assert _reason(_seal(z[:-4] + b"\x00")) == "body"  # bytes after the stream
    assert _reason(_seal(z[:16] + b"\x78\x9c" + b"\xff" * 8)) == "body"
    bomb = zlib.compress(b"\x00" * 100_000)
    assert _reason(_seal(z[:16] + bomb)) == "oversized"


@settings(
    max_examples=400, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    which=st.sampled_from([e["file"] for e in INDEX]),
    flips=st.lists(st.integers(0, 8 * 900), max_size=4),
    cut=st.integers(0, 40),
)
def test_mutated_compact_policies_are_rejected_for_a_reason_or_exact(which, flips, cut) -> None:
    data = bytearray(_hex(which)[:-4])
    for bit in flips:
        if 8 <= bit // 8 < len(data):
            data[bit // 8] ^= 1 << (bit % 8)
    sealed = _seal(bytes(data[: max(16, len(data) - cut)]))
    try:
        packet = Codec().unpack(sealed)
    except WireFormatError as err:
        assert err.reason in REJECT_REASONS
        return
    assert Codec().encode(packet.msg, packet.seq) == sealed  # type: ignore[arg-type]


# ------------------------------------------------ encoder
def _ilqg_like(M: int = 600, nu: int = 2, nx: int = 4):
    """Gains that grow 10^4-fold towards the end and r that nearly cancels F x_bar."""
    t = np.arange(M)[:, None, None]
    F = -(1.0 + 1e4 * np.exp(-(M - 1 - t) / 15.0)) * (1.0 + 0.1 * np.arange(nu * nx)).reshape(
        1, nu, nx
    )
    x_ref = np.stack([np.pi * (1 - np.exp(-np.arange(M) / 150.0 - j)) for j in range(nx)], 1)
    u_bar = 0.3 * np.sin(np.arange(M)[:, None] / 40.0 + np.arange(nu))
    r = u_bar - np.einsum("tij,tj->ti", F, x_ref)
    return F, r, x_ref, u_bar


@pytest.mark.parametrize("name", ["knots32", "knots16z", "knots16:0.03"])
def test_nominal_form_keeps_the_input_on_the_nominal_trajectory(name: str) -> None:
    F, r, x_ref, u_bar = _ilqg_like()
    msg = PolicyMsg(0, F, r, encoding=name, x_ref=x_ref)
    codec = Codec()
    data = codec.encode(msg, 1)
    assert len(data) < (0.5 if name == "knots32" else 0.2) * codec.encoded_size(PolicyMsg(0, F, r))
    dec = codec.decode(data)
    u = np.einsum("tij,tj->ti", dec.F, x_ref) + dec.r  # type: ignore[union-attr]
    bound = {"knots32": 0.025, "knots16z": 0.03, "knots16:0.03": 0.08}[name]
    assert np.abs(u - u_bar).max() <= bound * np.abs(u_bar).max()
    # the same arrays quantised as F and r separately (no nominal form) would not be close
    naive = PolicyMsg(0, F, r, encoding=name, x_ref=None)
    dn = codec.decode(codec.encode(naive, 1))
    un = np.einsum("tij,tj->ti", dn.F, x_ref) + dn.r  # type: ignore[union-attr]
    assert name == "knots32" or np.abs(un - u_bar).max() > 10 * np.abs(u - u_bar).max()


def test_preview_is_what_the_peer_decodes() -> None:
    F, r, x_ref, _ = _ilqg_like(200)
    codec = Codec()
    for name in available_encodings():
        msg = PolicyMsg(3, F, r, x_ref=x_ref)
        pv = codec.preview(msg, make_encoding(name))
        data = codec.encode(pv, 9)
        peer = codec.decode(data)
        assert np.array_equal(peer.F, pv.F) and np.array_equal(peer.r, pv.r)  # type: ignore[union-attr]
        assert codec.encoded_size(pv) == len(data)


def test_unknown_encoding_names_list_the_choices() -> None:
    with pytest.raises(ConfigError, match="knots16z"):
        make_encoding("knots12")
    with pytest.raises(ConfigError, match="not a number"):
        make_encoding("knots16z:fine")
    with pytest.raises(ConfigError, match="tolerance"):
        PolicySelector("auto", -1.0)


# ------------------------------------------------ auto
class _Codec:
    """Sizes and costs by preset name, to check what ``auto`` decides."""

    def __init__(self, sizes: dict[str, int]) -> None:
        self.sizes = sizes

    def preview(self, msg, enc):
        return enc.name

    def encoded_size(self, name) -> int:
        return self.sizes.get(name, 10**6)


def test_auto_picks_the_smallest_encoding_within_the_tolerance() -> None:
    names = [make_encoding(n).name for n in AUTO_LADDER]
    sizes = {name: 1000 - 100 * i for i, name in enumerate(names)}  # the last is the smallest
    J = {name: 100.0 * (1 + 0.01 * i) for i, name in enumerate(names)}  # the smallest: worst
    sel = PolicySelector("auto", 0.025)
    picked = sel.select(None, _Codec(sizes), lambda name: J[name], 100.0)
    ok = [n for n in names if abs(J[n] - 100.0) <= 0.025 * 100.0]
    assert picked.encoding == min(ok, key=sizes.get) == names[2]
    assert picked.candidates == len(AUTO_LADDER) - 2
    none_ok = PolicySelector("auto", 0.0).select(None, _Codec(sizes), lambda n: J[n] + 1, 100.0)
    assert none_ok.encoding == "full"
    # a compact policy larger than the full one is never sent, however good its J
    big = dict(sizes, full=450)
    picked = PolicySelector("auto", 0.025).select(None, _Codec(big), lambda name: J[name], 100.0)
    assert picked.encoding == "full"


def test_the_full_encoding_through_the_registry_is_the_codecs_own_body() -> None:
    import numpy as np

    from evtele.policy_codec import make_encoding
    from evtele.wire import Codec, PolicyMsg

    rng = np.random.default_rng(5)
    F, r = rng.normal(size=(7, 2, 4)), rng.normal(size=(7, 2))
    for fmt in ("float32", "float64"):
        body = make_encoding("full").encode_body(F, r, None, fmt)
        data = Codec(fmt).encode(PolicyMsg(3, F, r), 1)
        assert body == data[16:-4]


# ------------------------------------------------ encoder bytes
# sha256 (first 16 hex digits) and size of codec.encode(..., seq=1) for _pinned_policy(M, nu, nx),
# written by the NumPy knot search before any compiled one: the bytes must not move.
PINNED_BYTES = {
    "600x2x4:knots32": (27456, "0e6e465f5baf488b"),
    "600x2x4:knots32z": (20885, "9a228cf363f2996c"),
    "600x2x4:knots16": (17572, "01f4620389fa642e"),
    "600x2x4:knots16z": (14288, "f4bb3f2488588dc8"),
    "600x2x4:knots8": (10950, "939f67a76ceaace1"),
    "600x2x4:knots8z": (7633, "866de60ef258660f"),
    "600x2x4:knots16z:0.3": (328, "8d1598a1d1fea1c5"),
    "600x2x4:knots8z:0.03": (4290, "9d75de71bd07dda4"),
    "600x2x4:knots16z:0.1": (1959, "faa3f3cbcf0f208a"),
    "600x2x4:knots16z:0.03": (8187, "cf996b0578085210"),
    "600x2x4:knots16z:0.01": (14288, "f4bb3f2488588dc8"),
    "600x2x4:knots16z:0.003": (16381, "ae2f7e81cb5e6427"),
    "600x2x4:knots32z:0.001": (24254, "594be8d91b8fe688"),
    "300x6x12:knots32": (79662, "746afdfe0af2a886"),
    "300x6x12:knots32z": (68083, "369741ed2772bda0"),
    "300x6x12:knots16": (50142, "9eb965ab8e20102d"),
    "300x6x12:knots16z": (31266, "1ef93e73f107eab1"),
    "300x6x12:knots8": (30342, "e5001bebb55ff28a"),
    "300x6x12:knots8z": (15024, "fa90b1497fa864fb"),
    "300x6x12:knots16z:0.3": (4569, "a052c661a9c21500"),
    "300x6x12:knots8z:0.03": (9806, "2e387a55bfeb3106"),
    "300x6x12:knots16z:0.1": (12427, "11f4a7a60c715a23"),
    "300x6x12:knots16z:0.03": (19564, "8c41d15f2c37476f"),
    "300x6x12:knots16z:0.01": (31266, "1ef93e73f107eab1"),
    "300x6x12:knots16z:0.003": (41300, "5f1a98899be84e57"),
    "300x6x12:knots32z:0.001": (88196, "538c7a8713934d73"),
    "200x7x14:knots32": (91320, "a0326087e8b6e049"),
    "200x7x14:knots32z": (77375, "d1633c20ae206d6c"),
    "200x7x14:knots16": (57286, "b4be38573b059ac7"),
    "200x7x14:knots16z": (15776, "59f83091feb8dbb2"),
    "200x7x14:knots8": (34557, "9e7bab65f0d21fc0"),
    "200x7x14:knots8z": (12133, "581f3e183907e581"),
    "200x7x14:knots16z:0.3": (9519, "b4fdaf8258f32efa"),
    "200x7x14:knots8z:0.03": (10416, "2c93e47be005aed8"),
    "200x7x14:knots16z:0.1": (11279, "c6f275deed5d66e8"),
    "200x7x14:knots16z:0.03": (13837, "b1c68729cb6f670e"),
    "200x7x14:knots16z:0.01": (15776, "59f83091feb8dbb2"),
    "200x7x14:knots16z:0.003": (16258, "09eceeca84ce876e"),
    "200x7x14:knots32z:0.001": (79933, "5a0ea3a95ca2b8ed"),
}


def _pinned_policy(M: int, nu: int, nx: int, noise: float):
    F, r, x_ref, _ = _ilqg_like(M, nu, nx)
    rng = np.random.default_rng(M)
    F = F * (1 + noise * rng.standard_normal(F.shape).cumsum(axis=0) / np.sqrt(M))
    r = r + 0.1 * noise * rng.standard_normal(r.shape).cumsum(axis=0) / np.sqrt(M)
    return F, r, x_ref


@pytest.mark.parametrize("shape", [(600, 2, 4, 0.01), (300, 6, 12, 1e-4), (200, 7, 14, 0.0)])
def test_encoded_bytes_are_pinned(shape) -> None:
    import hashlib

    M, nu, nx, noise = shape
    F, r, x_ref = _pinned_policy(M, nu, nx, noise)
    names = [n for n in available_encodings() if n != "full"] + list(AUTO_LADDER)
    got, want = {}, {}
    for n in names:
        data = Codec().encode(PolicyMsg(0, F, r, encoding=n, x_ref=x_ref), 1)
        key = f"{M}x{nu}x{nx}:{n}"
        got[key] = (len(data), hashlib.sha256(data).hexdigest()[:16])
        want[key] = PINNED_BYTES[key]
    assert got == want


def test_knot_fit_limits_are_inclusive() -> None:
    from evtele.policy_codec import _choose_knots_reference, choose_knots

    # nu = nx = 1, series (F, u_bar, x_bar): a miss of exactly tol x the magnitude still fits
    gain_peak = np.array([[0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    state_peak = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    for series in (gain_peak, state_peak):
        assert choose_knots(series, 1.0, 1, 1).tolist() == [0, 2]
        assert choose_knots(series, 0.999, 1, 1).tolist() == [0, 1, 2]
        floor = 1e-9 * np.abs(series[:, :2]).max(axis=0) + 1e-300
        u_floor = 1e-6 * np.abs(series[:, 1]).max() + 1e-12
        assert _choose_knots_reference(series, 1.0, 1, 1, floor, u_floor).tolist() == [0, 2]


def test_the_series_memo_serves_only_arrays_nobody_can_write() -> None:
    """auto encodes one message's read-only arrays with every preset: their series is kept;
    a writable F that changes in place between two encodings gets its new series."""
    from evtele import policy_codec as pc
    from evtele.wire import PolicyMsg

    rng = np.random.default_rng(5)
    F, r, x = rng.normal(size=(50, 2, 4)), rng.normal(size=(50, 2)), rng.normal(size=(50, 4))
    msg = PolicyMsg(0, F, r, x_ref=x)
    memo = pc._SeriesMemo()
    first = memo.get(msg.F, msg.r, msg.x_ref)
    assert memo.get(msg.F, msg.r, msg.x_ref) is first
    assert np.array_equal(first, pc.nominal_series(F, r, x))
    a = memo.get(F, r, x)  # writable: computed, not kept
    F[3] += 1.0
    b = memo.get(F, r, x)
    assert np.array_equal(b, pc.nominal_series(F, r, x)) and not np.array_equal(a, b)
