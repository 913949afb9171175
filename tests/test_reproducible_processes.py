"""An episode is reproduced from its seed in any process: nothing depends on where memory lies.

ProxSuite's wheels run AVX2/AVX-512 code whose reductions begin where its own
buffers happen to be aligned, so its point for one box QP differs in its last
bits from one QP object to another (two results, about half each, on this
kind of machine). The box step must not pass those bits on: what it returns
is the exact solve of the clamped set (:func:`evtele.control._kernels.box_settle`).
Large robots (nu = 19) hit such knots at their first decision; the paper's
arm never calls ProxSuite.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele import policy_codec as pc
from evtele.control import BoxQP
from evtele.control import _kernels as kern


def _qp_112(n: int = 19) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A box QP whose ProxSuite point differs between QP objects (found by search)."""
    rng = np.random.default_rng(112)
    A = rng.standard_normal((n, n))
    s = 10 ** rng.uniform(-2, 2, n)
    H = (A @ A.T + n * np.eye(n)) * np.outer(s, s) ** 0.5
    g = rng.standard_normal(n) * 10 ** rng.uniform(0, 3)
    lo = -rng.uniform(0.01, 2, n)
    hi = rng.uniform(0.01, 2, n)
    return H, g, lo, hi


def _chain(n: int, count: int, seed: int) -> list[tuple[np.ndarray, ...]]:
    """``count`` box QPs of a backward pass: one QP drifting a little, warm starts between."""
    H0, g0, lo0, hi0 = _qp_112(n)
    rng = np.random.default_rng(seed)
    out = [(H0, g0, lo0, hi0)]
    for _ in range(count - 1):
        E = 0.02 * rng.standard_normal((n, n))
        H = H0 + (E @ E.T) * np.sqrt(np.outer(np.diag(H0), np.diag(H0)))
        out.append((H, g0 * (1 + 0.05 * rng.standard_normal(n)), lo0, hi0))
    return out


def test_a_box_qp_gives_the_same_bits_from_every_proxsuite_object() -> None:
    n = 19
    qps = _chain(n, 4, seed=1)
    keep: list[object] = []
    results = set()
    raw = set()
    for i in range(16):
        keep.append(np.empty(1 + 97 * i))  # a different heap under each QP object
        qp = BoxQP(n)
        keep.append(qp)
        K = np.zeros((n, 3))
        bits = b""
        for H, g, lo, hi in qps:
            qp._solve_inplace(H, g, lo, hi)
            qp.free_gain(H, np.ones((n, 3)), qp._clamped_buf, K)
            bits += qp._x.tobytes() + qp._clamped_buf.tobytes() + K.tobytes()
            raw.add(np.asarray(qp._qp.results.x).tobytes())
        results.add(bits)
    assert len(results) == 1, f"{len(results)} different box steps from 16 QP objects"
    # what the test is about: ProxSuite's own points did differ here (or the machine has
    # no alignment-dependent SIMD, and then the assertion above holds trivially)
    assert len(raw) >= 4


def test_the_settled_point_depends_on_the_clamped_set_not_on_the_last_bits() -> None:
    """ProxSuite's points moved by a few ulps (as from another QP object) settle to the
    same bits, at every QP of a warm-started chain."""
    n = 19
    qp = BoxQP(n)
    rng = np.random.default_rng(0)
    Hf, Lf = np.zeros((n, n)), np.zeros((n, n))
    yp, col, rhs = np.zeros(n), np.zeros(n), np.zeros(n)
    for H, g, lo, hi in _chain(n, 4, seed=1):
        qp._solve_inplace(H, g, lo, hi)  # its scaled QP and ProxSuite's point
        Hs, gs, lo_s, hi_s = qp._Hs, qp._gs, qp._lo_s, qp._hi_s
        y_raw = np.asarray(qp._qp.results.x).copy()
        outs = set()
        for _ in range(32):
            y = y_raw.copy()
            for _ in range(rng.integers(0, 4)):
                y = np.nextafter(y, np.where(rng.random(n) < 0.5, -np.inf, np.inf))
            y = np.clip(y, lo_s, hi_s)
            clamped = np.zeros(n, dtype=np.bool_)
            kkt, _ = kern.box_settle(Hs, gs, lo_s, hi_s, y, clamped, yp, Hf, Lf, col, rhs, 1e-9)
            assert kkt <= 1e-9
            outs.add(y.tobytes() + clamped.tobytes())
        assert len(outs) == 1


def _placed(a: np.ndarray, offset: int, pad: int) -> np.ndarray:
    """A copy of ``a`` at ``offset`` bytes past a 64-byte boundary, its last axis padded
    by ``pad`` (a strided view when ``pad`` > 0)."""
    shape = (*a.shape[:-1], a.shape[-1] + pad)
    size = int(np.prod(shape)) * 8
    buf = np.empty(size + 128, dtype=np.uint8)
    start = (-buf.ctypes.data) % 64 + offset
    big = buf[start : start + size].view(np.float64).reshape(shape)
    view = big[..., : a.shape[-1]]
    view[...] = a
    return view


@pytest.fixture(scope="module")
def large_policy() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth policy of a large robot's size: M = 300, nu = 19, nx = 38."""
    M, nu, nx = 300, 19, 38
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, 1.0, M)[:, None]
    F = sum(rng.standard_normal((1, nu * nx)) * t**p for p in range(4)).reshape(M, nu, nx)
    F *= 10 ** rng.uniform(-1, 3, (1, nu, nx))
    x = np.sin(3 * t + rng.uniform(0, 6, (1, nx))) * rng.uniform(0.1, 2, (1, nx))
    r = np.cos(2 * t + rng.uniform(0, 6, (1, nu))) * 50 - np.einsum("tij,tj->ti", F, x)
    return F, r, x


def test_the_policy_codec_gives_the_same_bytes_at_any_address_and_stride(large_policy) -> None:
    """The encoder's steps (nominal series, knots, packing, zlib) and the decoder, on copies
    of one policy at eight alignments and three strides: byte-equal results."""
    F, r, x = large_policy
    M, nu, nx = F.shape
    ref = None
    for offset in range(0, 64, 8):
        for pad in (0, 1, 3):
            Fp, rp, xp = _placed(F, offset, pad), _placed(r, offset, pad), _placed(x, offset, pad)
            series = pc.nominal_series(Fp, rp, xp)
            knots = pc.choose_knots(_placed(series, (offset + 24) % 64, pad), 0.03, nu, nx)
            packed = pc._pack_knots(_placed(series[knots], offset, pad), knots, 16)
            body = pc.KnotsEncoding(16, True, 0.03).encode_body(Fp, rp, xp, "float64")
            F2, r2 = pc.decode_body(0x82, body, M, nu, nx)
            got = (series.tobytes(), knots.tobytes(), packed, body, F2.tobytes() + r2.tobytes())
            if ref is None:
                ref = got
            assert got == ref, f"offset {offset}, pad {pad}"
