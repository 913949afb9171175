"""Conversions of ``evtele.nodes.convert`` at their boundaries: the nominal states a
segment carries for compact encodings (kept when they cover its steps, dropped
otherwise, never an error), and ``affine_arrays`` of a constant-gain policy given as
``F [nu, nx]`` without an offset (one step, ``r = 0``, float64).

Written against the survivors of ``make mutation`` in ``evtele/nodes/convert.py``
(docs/MUTATION.md, "nodes2, second pass"). Direct calls, no node.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from evtele.control.policies import AffinePolicy
from evtele.nodes.convert import affine_arrays, policy_msg

M, NU, NX = 4, 2, 3


def _policy() -> AffinePolicy:
    rng = np.random.default_rng(5)
    return AffinePolicy(7, rng.normal(size=(M, NU, NX)), rng.normal(size=(M, NU)))


@pytest.mark.parametrize("rows", [M, M + 3])
def test_nominal_states_covering_the_steps_are_kept(rows):
    xs = np.arange(rows * NX, dtype=float).reshape(rows, NX)
    msg = policy_msg(_policy(), origin=3, x_ref=xs)
    assert msg.x_ref is not None
    np.testing.assert_array_equal(msg.x_ref, xs[:M])
    assert (msg.k0, msg.origin) == (7, 3)


@pytest.mark.parametrize(
    "x_ref",
    [
        np.zeros((M - 1, NX)),  # one step short
        np.zeros(M * NX),  # flat, long enough
        np.zeros((M + 1, NX, 1)),  # three dimensions
    ],
)
def test_nominal_states_that_do_not_fit_are_dropped_not_an_error(x_ref):
    msg = policy_msg(_policy(), x_ref=x_ref)
    assert msg.x_ref is None
    np.testing.assert_array_equal(msg.F, _policy().F)


def test_a_constant_gain_without_offset_is_one_step_with_zero_offset():
    F2 = np.arange(NU * NX).reshape(NU, NX)  # integer gains, as a user might give them
    F, r = affine_arrays(SimpleNamespace(F=F2))
    assert F.shape == (1, NU, NX) and F.dtype == np.float64
    np.testing.assert_array_equal(F[0], F2)
    assert r.shape == (1, NU) and r.dtype == np.float64
    assert not r.any()
    F, r = affine_arrays(SimpleNamespace(F=F2, r=np.array([1, -2])))
    assert r.shape == (1, NU) and r.dtype == np.float64
    np.testing.assert_array_equal(r[0], [1.0, -2.0])
