"""Wire-format decisions that ``make mutation`` found unpinned (docs/MUTATION.md): which
fields make two policy messages the same message, and a compact policy of one step (a
constant gain, eq. 8) on the wire.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtele.wire import Codec, PolicyMsg


def _msg(k0=3, origin=None, M=4, scale=1.0):
    rng = np.random.default_rng(9)
    F, r = scale * rng.normal(size=(M, 2, 4)), rng.normal(size=(M, 2))
    return PolicyMsg(k0, F, r, origin=origin, x_ref=rng.normal(size=(M, 4)))


def test_two_segments_are_the_same_message_only_with_the_same_origin_and_start():
    """A segment is named by (origin, k0): the same numbers sent for two decisions are two
    messages (the robot answers each with its own receipt)."""
    a = _msg(origin=5)
    assert a == _msg(origin=5)
    assert a != _msg(origin=6)
    assert a != _msg(origin=None)  # a whole policy is not a segment
    assert _msg(origin=None) == _msg(origin=None)
    assert a != _msg(k0=4, origin=5)
    assert a != _msg(origin=5, scale=2.0)


@pytest.mark.parametrize("encoding", ["knots16", "knots8z", "knots32"])
@pytest.mark.parametrize("origin", [None, 2])
def test_a_compact_policy_of_one_step_goes_over_the_wire(encoding, origin):
    from evtele.policy_codec import make_encoding

    codec = Codec()
    one = codec.preview(_msg(M=1, origin=origin), make_encoding(encoding))
    data = codec.encode(one, 1)
    got = codec.unpack(data).msg
    assert (got.horizon, got.k0, got.origin, got.encoding) == (1, 3, origin, encoding)
    np.testing.assert_array_equal(got.F, one.F)
    np.testing.assert_array_equal(got.r, one.r)
    assert codec.encode(got, 1) == data
