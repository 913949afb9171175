"""The options every transport takes, checked by the base class (``Transport.__init__``):
the ISO-TP block size's range at both ends and the float format's refusal naming what was
given. Written against survivors of the final mutation run (docs/MUTATION.md)."""

from __future__ import annotations

import pytest

from evtele.transport.base import TransportError
from evtele.transport.memory import MemoryTransport


@pytest.mark.parametrize("blocksize", [0, 1, 255])
def test_every_block_size_of_one_byte_is_taken(blocksize: int) -> None:
    tr = MemoryTransport(blocksize=blocksize)
    assert tr.link_model.blocksize == blocksize
    tr.close()


@pytest.mark.parametrize("blocksize", [-1, 256])
def test_a_block_size_past_one_byte_is_refused_naming_it(blocksize: int) -> None:
    with pytest.raises(TransportError, match=f"blocksize.*{blocksize}"):
        MemoryTransport(blocksize=blocksize)


def test_an_unknown_float_format_is_refused_naming_it() -> None:
    with pytest.raises(TransportError, match="float16"):
        MemoryTransport(float_format="float16")  # type: ignore[arg-type]


def test_an_endpoint_has_no_send_record_before_its_first_send() -> None:
    tr = MemoryTransport()
    robot = tr.endpoint("robot")
    assert robot.last_sent is None
    tr.close()
