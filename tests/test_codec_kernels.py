"""The compiled knot choice picks the numpy reference's knots, and says when it cannot."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

import evtele._codec_kernels as ck
import evtele.policy_codec as pc
from evtele.robot import SHIPPED_ROBOTS_DIR

TOLS = (0.3, 0.1, 0.03, 0.01, 0.003, 0.001)


def _floors(series: np.ndarray, nu: int, nx: int) -> tuple[np.ndarray, float]:
    nF = nu * nx
    mag = np.abs(series).max(axis=0)
    return 1e-9 * mag[: nF + nu] + 1e-300, 1e-6 * mag[nF : nF + nu].max(initial=0.0) + 1e-12


def _ilqg_like(M: int, nu: int = 2, nx: int = 4) -> np.ndarray:
    t = np.arange(M)[:, None, None]
    F = -(1.0 + 1e4 * np.exp(-(M - 1 - t) / 15.0)) * (1.0 + 0.1 * np.arange(nu * nx)).reshape(
        1, nu, nx
    )
    x_ref = np.stack([np.pi * (1 - np.exp(-np.arange(M) / 150.0 - j)) for j in range(nx)], 1)
    u_bar = 0.3 * np.sin(np.arange(M)[:, None] / 40.0 + np.arange(nu))
    r = u_bar - np.einsum("tij,tj->ti", F, x_ref)
    return pc.nominal_series(F, r, x_ref)


def _random_series(rng: np.random.Generator) -> tuple[np.ndarray, int, int]:
    M, nu, nx = int(rng.integers(2, 200)), int(rng.integers(1, 4)), int(rng.integers(1, 9))
    S = nu * nx + nu + nx
    s = np.cumsum(rng.normal(size=(M, S)) * rng.choice([0.0, 1e-3, 1.0], size=S), axis=0)
    s += np.sin(np.arange(M)[:, None] / rng.uniform(2, 50)) * rng.uniform(0, 10, size=S)
    return s, nu, nx


def test_compiled_knots_are_the_references() -> None:
    rng = np.random.default_rng(15)
    cases = [(_ilqg_like(M), 2, 4) for M in (2, 3, 17, 600)]
    cases += [_random_series(rng) for _ in range(60)]
    for series, nu, nx in cases:
        floor, u_floor = _floors(series, nu, nx)
        for tol in TOLS:
            fast = ck.choose_knots_fast(series, tol, nu, nx, floor, u_floor)
            ref = pc._choose_knots_reference(series, tol, nu, nx, floor, u_floor)
            assert fast is not None
            assert np.array_equal(fast, ref), (series.shape, tol)


def _decoded(fn, values, knots, M, nu, nx) -> bytes | str:
    try:
        F, r = fn(values, knots, M, nu, nx)
    except Exception as err:  # noqa: BLE001 - the error is part of what must agree
        return repr(err)
    return F.tobytes() + r.tobytes()


def test_compiled_interpolation_is_the_references_bit_for_bit() -> None:
    """_from_knots (compiled) gives _from_knots_reference's F and r, or its error."""
    rng = np.random.default_rng(16)
    for trial in range(300):
        nu, nx, M = int(rng.integers(1, 4)), int(rng.integers(1, 9)), int(rng.integers(1, 300))
        inner = rng.choice(np.arange(1, M - 1), size=min(max(M - 2, 0), 20), replace=False)
        knots = np.unique(np.concatenate([[0], inner, [M - 1]])).astype(np.int64)
        values = rng.standard_normal((nu * nx + nu + nx, knots.shape[0]))
        values *= 10.0 ** rng.integers(-6, 6)
        if trial % 10 == 0:
            values[rng.integers(values.shape[0]), -1] = 1e308  # overflows in r: the error
        fast = _decoded(pc._from_knots, values, knots, M, nu, nx)
        ref = _decoded(pc._from_knots_reference, values, knots, M, nu, nx)
        assert fast == ref, (trial, M, nu, nx)


def test_a_comparison_on_the_tolerance_goes_to_the_reference() -> None:
    # the middle point misses the line by exactly tol * its largest magnitude
    series = np.array([[0.0, 1.0], [1.0, 1.0], [0.0, 1.0]])
    floor, u_floor = _floors(series, 1, 1)
    assert ck.choose_knots_fast(series, 1.0, 1, 1, floor, u_floor) is None
    assert np.array_equal(
        pc.choose_knots(series, 1.0, 1, 1),
        pc._choose_knots_reference(series, 1.0, 1, 1, floor, u_floor),
    )
    bad = series.copy()
    bad[1, 1] = np.inf
    assert ck.choose_knots_fast(bad, 0.1, 1, 1, floor, u_floor) is None


def test_auto_episode_is_the_same_with_the_reference_knots(monkeypatch) -> None:
    from evtele.sim.episode import run_episode
    from evtele.sim.task import load_task

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    task = task.with_overrides(duration_s=3.0, policy_encoding="auto")
    a = run_episode(task, seed=2)
    monkeypatch.setattr(ck, "choose_knots_fast", lambda *args, **kwargs: None)
    b = run_episode(task, seed=2)
    assert set(a.arrays) == set(b.arrays)
    for key, x in a.arrays.items():
        x, y = np.asarray(x), np.asarray(b.arrays[key])
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), key


_CHILD = """
import json, sys
import numpy as np
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import load_task
task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
res = run_episode(task.with_overrides(duration_s=0.3), seed=1)
print(json.dumps({
    "refreshed": "numba.np.arraymath" in sys.modules,
    "arrays": json.dumps({k: np.asarray(v).tolist() for k, v in res.arrays.items()
                          if np.asarray(v).dtype.kind in "fiub"}),
}))
"""


def _child(fast: bool) -> dict:
    env = dict(os.environ, EVTELE_NUMBA_FAST_LOAD="1" if fast else "0")
    out = subprocess.run(
        [sys.executable, "-c", _CHILD], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_kernels_load_from_the_cache_without_numbas_refresh() -> None:
    _child(True)  # compiles what the cache lacks (that refreshes numba), then it is there
    fast = _child(True)
    slow = _child(False)
    assert not fast["refreshed"]  # numba's compiler set-up was skipped ...
    assert slow["refreshed"]
    assert fast["arrays"] == slow["arrays"]  # ... and the episode is the same


def _packed(fn, values, knots, bits) -> bytes | str:
    try:
        return fn(values, knots, bits)
    except Exception as err:  # noqa: BLE001 - the error is part of what must agree
        return repr(err)


def test_compiled_packing_is_the_references_byte_for_byte() -> None:
    """_pack_knots (compiled) writes _pack_knots_reference's bytes, or raises its error:
    random values over many scales, constant series and blocks, zeros of both signs,
    values beyond float32, a NaN, partial last blocks."""
    rng = np.random.default_rng(17)
    for trial in range(400):
        N, S = int(rng.integers(1, 70)), int(rng.integers(1, 30))
        values = rng.standard_normal((N, S)) * 10.0 ** rng.integers(-40, 39, size=S)
        kind = trial % 8
        if kind == 1:
            values[:, rng.integers(S)] = rng.standard_normal()  # a constant series
        elif kind == 2:
            values[rng.random((N, S)) < 0.3] = 0.0
        elif kind == 3:
            values[rng.random((N, S)) < 0.3] = -0.0
        elif kind == 4:
            values[rng.random((N, S)) < 0.2] = 0.0
            values[rng.random((N, S)) < 0.2] = -0.0
        elif kind == 5:
            values[rng.integers(N), rng.integers(S)] = 1e39  # beyond float32
        elif kind == 6:
            values[rng.integers(N), rng.integers(S)] = np.nan
        elif kind == 7:
            values = np.cumsum(values * 1e-3, axis=0)  # smooth, as the knots of a policy
        knots = np.cumsum(rng.integers(1, 5, size=N)) - 1
        knots[0] = 0
        for bits in (16, 8):
            fast = _packed(pc._pack_knots, values, knots, bits)
            ref = _packed(pc._pack_knots_reference, values, knots, bits)
            assert fast == ref, (trial, kind, bits)
    for series, nu, nx in [(_ilqg_like(600), 2, 4)]:  # an iLQG-like policy at its knots
        for tol in TOLS:
            knots = pc.choose_knots(series, tol, nu, nx)
            for bits in (16, 8):
                fast = pc._pack_knots(series[knots], knots, bits)
                assert fast == pc._pack_knots_reference(series[knots], knots, bits)


def test_compiled_knot_values_are_the_references_bit_for_bit() -> None:
    """decode_body's values of the integer layouts (compiled) are _knot_values_reference's:
    random scales and level differences, partial blocks, values that overflow."""
    rng = np.random.default_rng(18)
    for trial in range(300):
        S, N, bits = int(rng.integers(1, 30)), int(rng.integers(1, 70)), (16, 8)[trial % 2]
        nb = -(-N // pc.BLOCK)
        scales = (rng.standard_normal(2 * S * nb) * 10.0 ** rng.integers(-30, 30)).astype("<f4")
        if trial % 7 == 0:
            scales[rng.integers(scales.size)] = 3e38  # offset + step * q overflows
        delta = rng.integers(0, 1 << bits, size=S * N).astype("<u2" if bits == 16 else "u1")
        pad = int(rng.integers(0, 4))  # the scales start at any byte offset
        body = bytes(pad) + scales.tobytes() + delta.tobytes()
        ref = pc._knot_values_reference(body, pad, S, N, bits)
        got = np.empty((S, N))
        finite = ck.knot_values_kernel(
            np.frombuffer(body, "<f4", 2 * S * nb, pad),
            np.frombuffer(body, delta.dtype, S * N, pad + 8 * S * nb),
            bits,
            pc.BLOCK,
            got,
        )
        assert finite == bool(np.isfinite(ref).all())
        if finite:
            assert got.tobytes() == ref.tobytes(), trial
