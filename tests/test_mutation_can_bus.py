"""The CAN transport's settings as they show on the bus (docs/MUTATION.md, "can, second pass").

Each test opens one transport on python-can's virtual bus, sends one short message or
injects a few frames from a bus object of its own, and reads what the bus carried: the
candump log, the transport's frame totals and its rejections. Short timeouts; no episode.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable

import can
import numpy as np
import pytest
from can_fixtures import wait_for

from evtele.errors import TransportError
from evtele.transport import create_transport, ids
from evtele.transport.can import CanTransport, read_can_log
from evtele.transport.segmentation import PAD_BYTE, IsoTpProfile
from evtele.transport.timing import CanBitTiming
from evtele.wire import Codec, EstimateMsg, MsgType, ReceiptMsg, ReceiptStatus

_LINE = re.compile(r"^\(\d+\.\d+\) (\S+) ([0-9A-F]{3,8})#(#[0-9A-F])?([0-9A-F]*) [RT]$")


def _estimate(nx: int = 6, step: int = 0) -> EstimateMsg:
    return EstimateMsg(step, np.arange(float(nx)), np.eye(nx))


def _open(**kwargs: object) -> CanTransport:
    link = create_transport("can", **kwargs)
    assert isinstance(link, CanTransport)
    return link


def _frames(link: CanTransport, tmp_path) -> list[tuple[int, str | None, bytes]]:
    """(identifier, FD flags or None, data) of every frame in the link's log so far."""
    (path,) = link.write_artifacts(tmp_path)
    out = []
    for line in path.read_text().splitlines():
        m = _LINE.match(line)
        assert m is not None, line
        assert m.group(1) == link.channel
        out.append((int(m.group(2), 16), m.group(3), bytes.fromhex(m.group(4))))
    return out


def _inject(
    link: CanTransport,
    frames: list[tuple[int, bytes]],
    extended: bool = False,
    fd: bool = False,
    brs: bool = False,
) -> None:
    bus = can.Bus(interface="virtual", channel=link.channel, ignore_config=True)
    try:
        for can_id, data in frames:
            msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=extended)
            msg.is_fd, msg.bitrate_switch = fd, brs
            bus.send(msg)
    finally:
        bus.shutdown()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"stmin": -1}, "stmin must be 0..127"),
        ({"stmin": 128}, "stmin must be 0..127"),
        ({"isotp_timeout_s": 0.0}, "isotp_timeout_s must be positive"),
        ({"isotp_timeout_s": -0.5}, "isotp_timeout_s must be positive"),
        ({"interface": "pcan"}, "unknown CAN interface 'pcan'"),
        ({"interface": "socketcan"}, "needs a channel"),
        # a channel alone means socketcan; this one does not exist
        ({"channel": "evtele-nonexist"}, "cannot open CAN interface 'socketcan'"),
    ],
)
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(TransportError, match=match):
        create_transport("can", **kwargs)


def test_the_edge_settings_open_and_each_transport_has_its_own_channel():
    with _open(stmin=0, isotp_timeout_s=0.001) as a, _open(stmin=127) as b:
        assert a.interface == b.interface == "virtual"
        for link in (a, b):
            # a Linux interface name (at most 15 characters), so can-utils can replay the log
            assert re.fullmatch(r"evtele-[0-9a-f]{8}", link.channel)
        assert a.channel != b.channel


def test_classic_frames_are_padded_and_flow_control_carries_blocksize_and_stmin(tmp_path):
    with _open(stmin=1, blocksize=2) as link:
        sent = link.endpoint("robot").send(_estimate())
        link.sync(timeout_s=10)
        assert link.endpoint("operator").receive() == [sent]
        frames = _frames(link, tmp_path)
        stats = link.stats()
    est = [f for f in frames if f[0] in (ids.EST_DATA, ids.EST_FC)]
    assert all(flags is None and len(data) == 8 for _, flags, data in frames)
    data = [d for i, _, d in est if i == ids.EST_DATA]
    fcs = [d for i, _, d in est if i == ids.EST_FC]
    payload = Codec().encode(sent, link.endpoint("robot").last_sent.seq)  # type: ignore[union-attr]
    assert data == IsoTpProfile(fd=False).segment(payload)  # the last frame padded with 0xCC
    assert data[-1].endswith(bytes([PAD_BYTE]))
    # one flow control per block of 2 consecutive frames: "continue, BS 2, STmin 1 ms"
    assert fcs == [bytes([0x30, 2, 1]) + bytes([PAD_BYTE]) * 5] * -(-(len(data) - 1) // 2)
    # the monitor's totals: every frame of the link, each 8 bytes long
    timing = link.link_model.timing
    n_est = sum(1 for i, _, _ in frames if ids.link_of_id(i) == "est")
    assert stats["frames_est"] == n_est
    assert stats["rejected_by_reason"] == {}  # the ack included
    assert stats["bus_time_est_s"] == pytest.approx(n_est * timing.frame_time_s(8), rel=1e-12)


@pytest.mark.parametrize("brs", [True, False])
def test_fd_frames_are_64_bytes_long_and_switch_bit_rate_as_set(brs, tmp_path):
    with _open(fd=True, brs=brs) as link:
        sent = link.endpoint("robot").send(_estimate(8))
        link.sync(timeout_s=10)
        assert link.endpoint("operator").receive() == [sent]
        frames = _frames(link, tmp_path)
        stats = link.stats()
    flag = "#1" if brs else "#0"
    assert {flags for _, flags, _ in frames} == {flag}  # data, flow control and the ack
    data = [d for i, _, d in frames if i == ids.EST_DATA]
    assert len(data[0]) == 64 and len(data) >= 2
    assert any(i == ids.EST_ACK for i, _, _ in frames)
    timing = link.link_model.timing
    want = sum(
        timing.frame_time_s(len(d), fd=True, brs=brs)
        for i, _, d in frames
        if ids.link_of_id(i) == "est"
    )
    assert stats["bus_time_est_s"] == pytest.approx(want, rel=1e-12)
    assert stats["rejected_by_reason"] == {}  # the ack included


def test_frames_outside_both_links_are_counted_apart_and_rejected():
    with _open() as link:
        _inject(link, [(0x7FF, bytes(3)), (0x200, bytes(8))])
        # protocol ids, extended: neither a transfer nor an ack to the robot
        _inject(link, [(ids.EST_DATA, bytes(8)), (ids.EST_ACK, bytes(8))], extended=True)
        assert wait_for(lambda: link.rejections.by_reason().get("unknown_id", 0) == 4)
        stats = link.stats()
        timing = link.link_model.timing
    assert stats["frames_other"] == 4
    assert stats["frames_est"] == stats["frames_ctrl"] == 0
    want = timing.frame_time_s(3, fd=False, brs=False) + 3 * timing.frame_time_s(8, fd=False)
    assert stats["bus_time_other_s"] == pytest.approx(want, rel=1e-12)
    assert stats["rejected_by_reason"] == {"unknown_id": 4}


def test_a_transfer_that_stops_is_abandoned_after_the_isotp_timeout():
    first = IsoTpProfile().segment(Codec().encode(_estimate(), 1))[0]
    with _open(isotp_timeout_s=0.05) as link:
        _inject(link, [(ids.EST_DATA, first)])
        assert wait_for(lambda: link.rejections.by_reason().get("isotp_timeout", 0) == 1)
        assert link.endpoint("operator").receive() == []


def test_a_transfer_that_pauses_within_the_default_timeout_completes():
    msg = _estimate()
    frames = IsoTpProfile().segment(Codec().encode(msg, 1))
    with _open() as link:  # the default N_Cr is 1 s
        _inject(link, [(ids.EST_DATA, frames[0])])
        time.sleep(0.05)
        _inject(link, [(ids.EST_DATA, f) for f in frames[1:]])
        got: list[object] = []
        assert wait_for(lambda: bool(got.extend(link.endpoint("operator").receive()) or got))
        assert got == [msg]
        # the real robot never sent it: its stack and ledger refuse the flow control and the ack
        assert "isotp_timeout" not in link.rejections.by_reason()


def test_wait_quiet_waits_for_a_quiet_bus_and_gives_up_at_its_timeout():
    with _open() as link:
        link.endpoint("robot").send(_estimate(2))
        link.sync(timeout_s=10)
        assert link.wait_quiet(quiet_s=0.01, timeout_s=10.0)
        _inject(link, [(0x7FF, bytes(8))])
        # the frame just seen is not 60 s old: it gives up after 0.05 s
        assert link.wait_quiet(quiet_s=60.0, timeout_s=0.05) is False


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_receipts_go_both_ways_on_their_own_identifiers(fd, tmp_path):
    with _open(fd=fd) as link:
        robot, operator = link.endpoint("robot"), link.endpoint("operator")
        est_rcpt = operator.send(ReceiptMsg(MsgType.ESTIMATE, 4, 5, ref=0x1234))
        pol_rcpt = robot.send(ReceiptMsg(MsgType.POLICY, 10, 12, ReceiptStatus.LATE, ref=3))
        link.sync(timeout_s=10)
        # each side's receive thread takes receipts while nothing else arrives for it
        assert robot.receive() == [est_rcpt]
        assert operator.receive() == [pol_rcpt]
        frames = _frames(link, tmp_path)
        assert link.stats()["messages_receipt"] == 2
    on = {i for i, _, _ in frames}
    assert {ids.EST_RCPT, ids.CTRL_RCPT} <= on
    assert not on & {ids.EST_DATA, ids.CTRL_DATA}


def test_send_returns_before_a_long_transfer_is_through():
    # 17 consecutive frames 127 ms apart (the receiver's STmin): over 2 s on the bus
    with _open(stmin=127) as link:
        link.endpoint("robot").send(_estimate())
        # the frames the bus has carried so far: far from the 18 of its data
        assert link.stats()["frames_est"] < 18
        assert link.endpoint("operator").receive() == []


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_the_can_transports_defaults_are_the_memory_transports(fd):
    # the same bus model, codec, acks and size limit whichever transport an episode picks
    memory = create_transport("memory", fd=fd)
    with _open(fd=fd) as link:
        assert link.link_model.timing == memory.link_model.timing
        assert link.link_model.blocksize == memory.link_model.blocksize == 0
        assert link.max_message_bytes == memory.max_message_bytes
        keys = ("float_format", "fd", "bitrate", "data_bitrate", "acks")
        assert {k: link.stats()[k] for k in keys} == {k: memory.stats()[k] for k in keys}
    memory.close()


def test_each_frame_on_an_fd_bus_costs_the_time_of_its_own_format():
    # the same length as a classic frame, as an FD frame, and as one that switches bit rate
    with _open(fd=True) as link:
        _inject(link, [(0x7FF, bytes(8))])
        _inject(link, [(0x7FF, bytes(8)), (0x7FF, bytes(12))], fd=True)
        _inject(link, [(0x7FF, bytes(8)), (0x7FF, bytes(12))], fd=True, brs=True)
        assert wait_for(lambda: link.rejections.by_reason().get("unknown_id", 0) == 5)
        stats = link.stats()
        t = link.link_model.timing
    want = t.frame_time_s(8, fd=False) + sum(
        t.frame_time_s(n, fd=True, brs=brs) for n in (8, 12) for brs in (False, True)
    )
    assert stats["frames_other"] == 5
    assert stats["bus_time_other_s"] == pytest.approx(want, rel=1e-12)


def test_wait_quiet_is_false_while_a_transfer_pauses_between_its_frames():
    # 53 consecutive frames 127 ms apart: each gap is longer than quiet_s, but a stack sends
    with _open(stmin=127) as link:
        link.endpoint("robot").send(_estimate(12))
        assert link.wait_quiet(quiet_s=0.03, timeout_s=0.2) is False


@pytest.mark.parametrize(
    ("fd", "n", "longest"), [(False, 12, 8), (True, 72, 64)], ids=["classic", "fd"]
)
def test_an_overlong_frame_costs_the_time_of_the_longest_one(fd, n, longest):
    # a faulty node's frame with more data than its format holds (the virtual bus carries it)
    with _open(fd=fd) as link:
        _inject(link, [(0x7FF, bytes(n))], fd=fd)
        assert wait_for(lambda: link.rejections.by_reason().get("unknown_id", 0) == 1)
        stats = link.stats()
        want = link.link_model.timing.frame_time_s(longest, fd=fd, brs=False)
    assert stats["frames_other"] == 1
    assert stats["bus_time_other_s"] == pytest.approx(want, rel=1e-12)


def test_the_log_can_still_be_written_out_after_the_transport_is_closed(tmp_path):
    with _open() as link:
        sent = link.endpoint("robot").send(_estimate(2))
        link.sync(timeout_s=10)
    (path,) = link.write_artifacts(tmp_path)
    assert read_can_log(path) == [sent]


def test_a_live_log_is_written_under_folders_that_do_not_exist_yet(tmp_path):
    live = tmp_path / "a" / "b" / "can.log"
    with _open(log_path=live) as link:
        sent = link.endpoint("robot").send(_estimate(2))
        link.sync(timeout_s=10)
        assert link.write_artifacts(live.parent) == [live]
    assert read_can_log(live) == [sent]


# ------------------------------------------------- close, failures inside the threads, sync
def test_close_stops_every_thread_the_transport_started(monkeypatch):
    died: list[object] = []  # threads that ended on an exception (a read on a closed bus)
    monkeypatch.setattr(threading, "excepthook", died.append)
    before = set(threading.enumerate())
    with _open(fd=True) as link:
        sent = link.endpoint("robot").send(_estimate(8))
        link.sync(timeout_s=10)
        assert link.endpoint("operator").receive() == [sent]
        assert [t for t in threading.enumerate() if t not in before]  # it runs threads
    ours = [t for t in threading.enumerate() if t not in before]
    assert [t.name for t in ours if t.is_alive()] == []
    wait_for(lambda: not any(t.is_alive() for t in threading.enumerate() if t not in before))
    assert died == []


def _fail_once(real: Callable[[bytes], None]) -> Callable[[bytes], None]:
    calls = []

    def handler(data: bytes) -> None:
        calls.append(data)
        if len(calls) == 1:
            raise RuntimeError("a bug in the handler")
        real(data)

    return handler


def test_a_payload_that_breaks_its_decoder_is_counted_and_the_next_one_arrives(monkeypatch, caplog):
    with _open() as link:
        operator = link.endpoint("operator")
        monkeypatch.setattr(operator, "_on_payload", _fail_once(operator._on_payload))
        link.endpoint("robot").send(_estimate(2, step=0))
        link.sync(timeout_s=10)  # never acknowledged: lost
        second = link.endpoint("robot").send(_estimate(2, step=1))
        link.sync(timeout_s=10)
        assert operator.receive() == [second]  # the receive thread lived on
        assert link.rejections.by_reason() == {"internal_error": 1, "lost": 1}
    (record,) = [r for r in caplog.records if r.name == "evtele.transport.can"]
    assert record.exc_info is not None and record.exc_info[0] is RuntimeError
    assert "operator" in record.getMessage() and "payload" in record.getMessage()


def test_an_ack_that_breaks_its_handler_is_counted_and_the_next_one_is_taken(monkeypatch, caplog):
    with _open() as link:
        robot = link.endpoint("robot")
        monkeypatch.setattr(robot, "_on_ack_bytes", _fail_once(robot._on_ack_bytes))
        robot.send(_estimate(2, step=0))
        link.sync(timeout_s=10)  # delivered, its ack not taken
        robot.send(_estimate(2, step=1))
        link.sync(timeout_s=10)  # the notifier thread lived on: this ack is taken
        assert len(link.endpoint("operator").receive()) == 2
        assert link.rejections.by_reason() == {"ack_lost": 1, "internal_error": 1}
    (record,) = [r for r in caplog.records if r.name == "evtele.transport.can"]
    assert record.exc_info is not None and record.exc_info[0] is RuntimeError
    assert "robot" in record.getMessage() and "ack" in record.getMessage()


def test_sync_waits_while_a_sender_waits_for_flow_control():
    with _open(isotp_timeout_s=0.1) as link:
        link.endpoint("operator")._rx_stack.stop()  # type: ignore[attr-defined]  # never answers
        link.endpoint("robot").send(_estimate(2))  # a first frame, then a wait for its FC
        link.sync(timeout_s=10)
        # the sender gave up at its flow-control timeout before sync called the message lost
        assert link.rejections.by_reason() == {"isotp_fc_timeout": 1, "lost": 1}


def test_sync_waits_for_a_payload_that_is_being_decoded(monkeypatch):
    with _open() as link:
        operator = link.endpoint("operator")
        real = operator._on_payload

        def slow(data: bytes) -> None:
            time.sleep(0.1)  # longer than sync's settling time; the receive thread holds it
            real(data)

        monkeypatch.setattr(operator, "_on_payload", slow)
        sent = link.endpoint("robot").send(_estimate(2))
        link.sync(timeout_s=10)
        assert link.rejections.by_reason() == {}
        assert operator.receive() == [sent]


def test_sync_gives_up_at_its_timeout_on_payloads_nothing_takes_and_counts_them_once():
    with _open() as link:
        operator = link.endpoint("operator")
        operator._stop.set()  # its receive thread ends; the completed payload waits in its stack
        operator._rx_thread.join(timeout=5)
        link.endpoint("robot").send(_estimate(2))
        link.endpoint("robot").send(_estimate(2, step=1))
        link.sync(timeout_s=0.1)
        assert link.rejections.by_reason() == {"sync_timeout": 2}  # not lost: they are there
        link.sync(timeout_s=0.05)
        assert link.rejections.by_reason() == {"sync_timeout": 2}


def test_sync_with_a_timeout_under_a_second_still_waits_for_a_message_on_its_way():
    with _open() as link:
        sent = link.endpoint("robot").send(_estimate(2))
        link.sync(timeout_s=0.9)  # the exchange takes milliseconds
        assert link.rejections.by_reason() == {}
        assert link.endpoint("operator").receive() == [sent]


def test_the_bus_settings_reach_the_link_model_and_the_codec():
    settings = {
        "bitrate": 250_000,
        "data_bitrate": 4_000_000,
        "brs": False,
        "stuffing": "none",
        "ifs_bits": 11,
    }
    with _open(fd=True, float_format="float64", max_message_bytes=4096, **settings) as link:
        assert link.link_model.timing == CanBitTiming(fd=True, **settings)  # type: ignore[arg-type]
        assert link.float_format == "float64" and link.max_message_bytes == 4096
        sent = link.endpoint("robot").send(_estimate(2))
        assert sent.mean.dtype == np.float64
        with pytest.raises(TransportError, match="max_message_bytes=4096"):
            link.endpoint("robot").send(_estimate(40))


@pytest.mark.parametrize("kind", ["remote", "error"])
def test_a_remote_or_error_frame_on_a_link_id_leaves_no_stack_behind(monkeypatch, kind):
    # can-isotp ignores both; a stack that counted one as given would look behind for good
    # and sync would wait its whole timeout for a message that is lost
    with _open() as link:
        monkeypatch.setattr(link.endpoint("operator"), "_on_payload", lambda data: None)
        bus = can.Bus(interface="virtual", channel=link.channel, ignore_config=True)
        try:
            frame = can.Message(arbitration_id=ids.EST_DATA, is_extended_id=False, dlc=8)
            frame.is_remote_frame, frame.is_error_frame = kind == "remote", kind == "error"
            bus.send(frame)
        finally:
            bus.shutdown()
        link.endpoint("robot").send(_estimate(2))
        link.sync(timeout_s=2)
        assert link.rejections.by_reason().get("lost") == 1
        assert "sync_timeout" not in link.rejections.by_reason()


def test_stats_counts_every_frame_already_put_on_the_bus():
    # a burst from another node: stats() right after it waits until the monitor has
    # counted (and logged) all of it
    with _open() as link:
        _inject(link, [(0x7FF, bytes([k % 256]) * 8) for k in range(300)])
        stats = link.stats()
        assert stats["frames_other"] == 300
        assert stats["rejected_by_reason"] == {"unknown_id": 300}
