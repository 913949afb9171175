"""The link's random draws, the ISO-TP receive path, the CAN log reader's counts, the
modelled bus of the memory transport and the link flags: direct calls, no episode.

Written against the survivors of ``make mutation`` in ``evtele/transport/`` (link.py,
segmentation.py, canlog.py, memory.py, config.py; docs/MUTATION.md, "LINK, final round").
"""

from __future__ import annotations

import argparse
import math

import can
import numpy as np
import pytest

from evtele.transport import create_transport, ids
from evtele.transport.base import bus_timing
from evtele.transport.canlog import read_can_log_entries
from evtele.transport.config import add_link_arguments, add_transport_arguments, link_from_args
from evtele.transport.link import IdealLink, LinkSettings, TimedLink
from evtele.transport.memory import MemoryTransport
from evtele.transport.segmentation import IsoTpProfile, Reassembler
from evtele.transport.timing import CanBitTiming, LinkModel, classic_frame_bits, fd_frame_bits
from evtele.wire import Codec, EstimateMsg, MsgType, PolicyMsg, ReceiptMsg

TS = 0.01


def _timed(transport: dict | None = None, **kw) -> TimedLink:
    return TimedLink(
        create_transport("memory", **(transport or {})), TS, LinkSettings("timed", **kw)
    )


# ------------------------------------------------------------------- link draws
def _jitters(msg, seed: int) -> np.ndarray:
    """Each message alone on a lossless bus: what it took beyond its frames and latency."""
    lat = 0.001
    link = _timed(latency_s=lat, jitter_s=0.002, seed=seed)
    side = "operator" if isinstance(msg, PolicyMsg) else "robot"
    for i in range(30):
        link.submit(side, [msg], 0.1 * i)
        link.collect("robot", 0.1 * i + 0.05)
        link.collect("operator", 0.1 * i + 0.05)
    busy = link.message_time_s(link.transport.wire_size(msg))
    return np.array(link.log.delivered_s) - np.array(link.log.sent_s) - busy - lat


def test_on_a_lossless_link_the_jitter_of_a_seed_does_not_depend_on_the_frames():
    """Only the jitter draws from the link's generator when nothing can be lost: a one-frame
    receipt and a many-frame policy get the same jitters, message by message."""
    small, big = (
        ReceiptMsg(MsgType.POLICY, 3, 3),
        PolicyMsg(0, np.zeros((5, 2, 4)), np.zeros((5, 2))),
    )
    assert _timed().frames_per_message(_timed().transport.wire_size(big)) > 5
    a, b = _jitters(small, 5), _jitters(big, 5)
    assert np.all(a >= -1e-12) and np.all(a <= 0.002 + 1e-12) and a.std() > 0.0002
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_without_jitter_frame_k_is_lost_when_the_seeds_draw_k_is_below_the_loss():
    """The i.i.d. loss model draws once per frame from the link's generator (``seed``) and
    nothing else draws when there is no jitter: receipts in one CAN FD frame, no acks."""
    loss, seed, n = 0.3, 4, 200
    link = _timed({"acks": False, "fd": True}, loss=loss, seed=seed)
    for i in range(n):
        link.submit("robot", [ReceiptMsg(MsgType.POLICY, i, i)], 0.01 * i)
        link.collect("operator", 0.01 * i + 0.005)
    assert link.frames_sent == n
    lost = [math.isnan(d) for d in link.log.delivered_s]
    want = np.random.default_rng(seed).random(n) < loss
    assert 30 < sum(lost) < 90
    assert lost == want.tolist()


def test_messages_the_link_delivered_and_the_receiver_refused_are_counted_as_destroyed():
    """A forged estimate injected with a sequence number the robot is about to use makes
    the genuine one a duplicate: the model delivered it, the transport did not."""
    tr = create_transport("memory")
    link = IdealLink(tr, TS)
    est = [EstimateMsg(k, np.full(4, float(k)), np.eye(4)) for k in range(5)]
    link.submit("robot", [est[0]], 0.0)
    assert [m.step for m in link.collect("operator", 0.0)] == [0]  # sequence number 0
    for forged_seq, (a, b) in ((2, (1, 2)), (4, (3, 4))):
        tr.inject("operator", tr.codec.encode(EstimateMsg(99, np.zeros(4), np.eye(4)), forged_seq))
        assert [m.step for m in link.collect("operator", 0.1 * a)] == [99]
        link.submit("robot", [est[a], est[b]], 0.1 * a)
        assert [m.step for m in link.collect("operator", 0.1 * a)] == [a]  # b: a duplicate
    s = link.stats(1.0)
    assert s["messages_destroyed"] == link.physical_losses == 2
    assert s["messages_lost"] == 2  # none lost by the (ideal) model
    assert tr.rejections.by_reason()["duplicate"] == 2


# -------------------------------------------------------------- ISO-TP receive
def test_a_frame_of_no_iso_tp_kind_is_a_bad_frame():
    r = Reassembler()
    for first in (0x40, 0x7F, 0xF0):
        assert r.feed(bytes([first, 1, 2, 3, 4, 5, 6, 7])) is None
    assert r.errors == {"isotp_bad_frame": 3}


def test_after_a_sequence_error_the_reassembler_is_idle_again():
    prof = IsoTpProfile(fd=False)
    frames = prof.segment(bytes(range(20)))
    r = Reassembler()
    r.feed(frames[0])
    assert r.busy
    assert r.feed(bytes([0x25]) + frames[1][1:]) is None  # sequence number 5, not 1
    assert r.errors == {"isotp_sequence": 1} and not r.busy
    assert r.feed(prof.segment(b"abc")[0]) == b"abc"  # nothing was left to interrupt
    assert r.errors == {"isotp_sequence": 1}


def test_a_short_consecutive_frame_that_does_not_finish_the_message_is_bad():
    prof = IsoTpProfile(fd=False)
    frames = prof.segment(bytes(range(12)))  # FF carries 6 bytes, 6 remain
    r = Reassembler()
    r.feed(frames[0])
    assert r.feed(frames[1][:6]) is None  # 5 of the 6 bytes, in a frame shorter than 8
    assert r.errors == {"isotp_bad_frame": 1} and not r.busy
    r.feed(frames[0])
    assert r.feed(frames[1][:7]) == bytes(range(12))  # a short last frame with all of them


def test_a_can_fd_single_frame_over_seven_bytes_carries_its_length_in_byte_one():
    fd = IsoTpProfile(fd=True)
    assert fd.segment(bytes(7))[0][:1] == b"\x07"
    for n in (8, 9, 20):
        frame = fd.segment(bytes(n))[0]
        assert frame[:2] == bytes([0x00, n])
        assert Reassembler().feed(frame) == bytes(n)


@pytest.mark.parametrize("fd", [False, True])
@pytest.mark.parametrize("blocksize", [0, 3])
def test_the_frame_lengths_of_a_message_are_those_of_its_frames(fd, blocksize):
    prof = IsoTpProfile(fd=fd, blocksize=blocksize)
    for n in (*range(1, 140), 4094, 4095, 4096, 4097, 5000):
        groups, fc = prof.frame_lengths(n)
        frames = prof.segment(bytes(n))
        assert [length for length, count in groups for _ in range(count)] == [
            len(f) for f in frames
        ], n
        blocks = math.ceil((len(frames) - 1) / blocksize) if blocksize else 1
        assert fc == (0 if len(frames) == 1 else blocks), n


# ---------------------------------------------------------------- bit timing
@pytest.mark.parametrize("fd", [False, True])
def test_the_frame_time_is_that_of_the_bits_of_the_bus_given(fd):
    kw = {"extended_id": True, "stuffing": "none", "ifs_bits": 7}
    bus = CanBitTiming(bitrate=250_000, data_bitrate=4_000_000, fd=fd, **kw)
    for n in (0, 1, 8) if not fd else (0, 8, 12, 64):
        if fd:
            nominal, data = fd_frame_bits(n, **kw)
            assert bus.frame_time_s(n) == nominal / 250_000 + data / 4_000_000
            assert bus.frame_time_s(n, brs=False) == (nominal + data) / 250_000
        else:
            assert bus.frame_time_s(n) == classic_frame_bits(n, **kw) / 250_000


@pytest.mark.parametrize(
    ("kw", "refused"),
    [
        ({"bitrate": 0}, True),
        ({"data_bitrate": 0}, True),
        ({"bitrate": -1}, True),
        ({"stuffing": "some"}, True),
        ({"ifs_bits": -1}, True),
        ({"bitrate": 1, "data_bitrate": 1, "ifs_bits": 0, "stuffing": "none"}, False),
    ],
)
def test_a_bus_timing_refuses_what_has_no_bus_time(kw, refused):
    if refused:
        with pytest.raises(ValueError):
            CanBitTiming(**kw)
    else:
        assert CanBitTiming(**kw).frame_time_s(0) == classic_frame_bits(
            0, stuffing="none", ifs_bits=0
        )


def test_a_29_bit_identifier_adds_its_bits_and_their_worst_case_stuffing():
    for n in (0, 8):  # classic: 20 more bits in the stuffed region, 5 stuff bits
        assert classic_frame_bits(n, extended_id=True) - classic_frame_bits(n) == 20 + 5
    for n in (0, 8, 64):  # CAN FD: 19 more arbitration bits (SRR, IDE, 18-bit id), 4 stuff bits
        assert fd_frame_bits(n, extended_id=True)[0] - fd_frame_bits(n)[0] == 19 + 4
    assert classic_frame_bits(8, stuffing="none", ifs_bits=0) == 34 + 64 + 10


# ---------------------------------------------------------------- CAN log
def test_a_can_log_counts_remote_frames_reassembly_errors_and_every_truncated_message(tmp_path):
    codec = Codec()
    prof = IsoTpProfile(fd=False)
    est = prof.segment(codec.encode(EstimateMsg(3, np.arange(4.0), np.eye(4)), 1))
    pol = prof.segment(codec.encode(PolicyMsg(0, np.zeros((3, 2, 4)), np.zeros((3, 2))), 2))
    frames = [
        can.Message(
            timestamp=1.0,
            arbitration_id=ids.EST_DATA,
            is_extended_id=False,
            is_remote_frame=True,
            dlc=8,
        ),
        can.Message(
            timestamp=1.1, arbitration_id=ids.CTRL_DATA, is_extended_id=False, data=pol[1]
        ),  # no FF before
        can.Message(timestamp=1.2, arbitration_id=ids.EST_DATA, is_extended_id=False, data=est[0]),
        can.Message(
            timestamp=1.3, arbitration_id=ids.CTRL_DATA, is_extended_id=False, data=pol[0]
        ),  # both unfinished
    ]
    path = tmp_path / "can.log"
    with can.io.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        for f in frames:
            writer.on_message_received(f)
    got = read_can_log_entries(path)
    assert got.frames == 4 and got.entries == []
    assert dict(got.rejected) == {
        "unknown_id": 1,
        "isotp_unexpected_cf": 1,
        "isotp_truncated_at_end": 2,
    }


# ------------------------------------------------------- memory transport's bus
def test_the_memory_transport_models_the_bus_it_is_given():
    kw = {"fd": True, "bitrate": 250_000, "data_bitrate": 5_000_000, "brs": False}
    kw |= {"stuffing": "none", "ifs_bits": 7}
    t = MemoryTransport(**kw)
    assert t.link_model.timing == bus_timing(**kw)
    assert t.link_model.timing != MemoryTransport(fd=True).link_model.timing
    fd = MemoryTransport(fd=True, data_bitrate=8_000_000).link_model.cost(200).bus_time_s
    assert fd < MemoryTransport(fd=True).link_model.cost(200).bus_time_s


def test_a_message_cost_is_of_the_size_asked_for():
    for model in (LinkModel(), LinkModel(CanBitTiming(fd=True), acks=False)):
        for n in (1, 7, 8, 63, 4096):
            cost = model.cost(n)
            assert (cost.payload_bytes, cost.frames) == (
                n,
                model.profile.frame_count(n) + model.acks,
            )


# ------------------------------------------------------------------ flags
def test_the_help_lists_the_flags_under_their_groups():
    p = argparse.ArgumentParser(prog="x")
    add_transport_arguments(p)
    add_link_arguments(p)
    lines = p.format_help().splitlines()
    heads = [i for i, line in enumerate(lines) if line and not line.startswith(" ")]
    transport = next(i for i in heads if lines[i] == "transport:")
    link = next(i for i in heads if lines[i].startswith("link ") and lines[i].endswith(":"))
    assert link > transport
    section = "\n".join(lines[transport:link])
    assert "--can-fd" in section and "--latency" not in section
    assert "--latency" in "\n".join(lines[link:]) and "--can-fd" not in "\n".join(lines[link:])


def test_link_flags_from_a_parser_that_added_only_some_of_them():
    ns = argparse.Namespace(latency=0.02)  # no --link, --loss, ... at all
    assert link_from_args(ns, None, "memory") == LinkSettings("timed", latency_s=0.02)
    assert link_from_args(argparse.Namespace(), None, "memory") is None
