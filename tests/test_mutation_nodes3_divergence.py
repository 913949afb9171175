"""The divergences on arrays of other real dtypes and byte orders than native float64.

``kl_gaussian`` takes raw arrays: a user may hand it big-endian float64 (``np.load`` of
a file written on another machine, ``np.frombuffer(data, ">f8")``), integers or float32;
the value must be the one of the same numbers as native float64, bit for bit. Every
divergence class takes :class:`~evtele.estimation.belief.Gaussian` beliefs, which store
native float64 whatever they were built from, so through ``d(p1, p2)`` the same holds.

Written against the survivors of ``make mutation`` in ``evtele/divergence.py``
(docs/MUTATION.md, "NODES, final round"). Direct calls.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.divergence import DIVERGENCES, kl_gaussian, make_divergence
from evtele.estimation.belief import Gaussian

MU1 = np.array([0.25, -1.5, 2.0])
S1 = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.25], [0.0, 0.25, 3.0]])
MU2 = np.array([0.0, 0.5, 1.0])
S2 = np.array([[1.0, 0.0, 0.5], [0.0, 1.5, 0.0], [0.5, 0.0, 2.0]])


@pytest.mark.parametrize("which", range(4))
def test_kl_gaussian_takes_a_big_endian_array_as_its_numbers(which):
    args = [MU1, S1, MU2, S2]
    other = list(args)
    other[which] = args[which].astype(">f8")  # the same numbers, the other byte order
    assert kl_gaussian(*other) == kl_gaussian(*args) > 0.0


@pytest.mark.parametrize("dtype", [">f8", np.float32, np.int64])
def test_kl_gaussian_of_other_real_dtypes_is_that_of_their_float64_numbers(dtype):
    args = [MU1, S1, MU2, S2]
    if np.dtype(dtype).kind == "i":
        args = [np.round(a * 4) for a in args]  # integers, still positive definite
    given = [a.astype(dtype) for a in args]
    assert kl_gaussian(*given) == kl_gaussian(*(a.astype(np.float64) for a in given))
    assert kl_gaussian(*(a.tolist() for a in given)) == kl_gaussian(*given)


@pytest.mark.parametrize("name", sorted(DIVERGENCES))
def test_every_divergence_of_beliefs_built_from_other_dtypes(name):
    d = make_divergence(name)
    want = d(Gaussian(MU1, S1), Gaussian(MU2, S2))
    for dtype in (">f8", np.float32):
        p1 = Gaussian(MU1.astype(dtype), S1.astype(dtype))
        p2 = Gaussian(MU2.astype(dtype), S2.astype(dtype))
        f1 = Gaussian(MU1.astype(dtype).astype(float), S1.astype(dtype).astype(float))
        f2 = Gaussian(MU2.astype(dtype).astype(float), S2.astype(dtype).astype(float))
        assert d(p1, p2) == d(f1, f2)
    ints = [np.round(a * 4).astype(np.int64) for a in (MU1, S1, MU2, S2)]
    got = d(Gaussian(ints[0], ints[1]), Gaussian(ints[2], ints[3]))
    assert got == d(
        Gaussian(*(a.astype(float) for a in ints[:2])),
        Gaussian(*(a.astype(float) for a in ints[2:])),
    )
    assert want >= 0.0
