"""The CAN transport on python-can's virtual bus: bad input, the bus log, the frames themselves.

Garbage is put on the bus from a third bus object, as a faulty node or an
attacker would; each bad input must be rejected under its reason while valid
traffic around it still gets through. SocketCAN cannot be created on machines
without the vcan kernel module; its test skips and says why.
"""

from __future__ import annotations

import re
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from can_fixtures import wait_for

from evtele.errors import TransportError
from evtele.transport import create_transport, ids
from evtele.transport.can import CanEndpoint, CanTransport, read_can_log, read_can_log_entries
from evtele.transport.segmentation import FD_LENGTHS, IsoTpProfile
from evtele.wire import AckMsg, Codec, EstimateMsg, MsgType, PolicyMsg, crc32

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "interfaces" / "test_vectors"
_LOG_LINE = re.compile(r"^\(\d+\.\d+\) \S+ ([0-9A-F]{3}#(?:#\d)?[0-9A-F]*) [RT]$")


def _estimate(rng: np.random.Generator, nx: int = 4, step: int = 0) -> EstimateMsg:
    return EstimateMsg(step, rng.normal(size=nx), np.eye(nx) * rng.uniform(0.5, 2.0))


def _policy(rng: np.random.Generator, M: int, k0: int = 0) -> PolicyMsg:
    return PolicyMsg(k0, rng.normal(size=(M, 2, 4)), rng.normal(size=(M, 2)))


def _inject(link: CanTransport, frames: list[tuple[int, bytes]], *, fd: bool | None = None) -> None:
    """Put raw frames on the link's channel from a bus object of its own."""
    fd = link.link_model.timing.fd if fd is None else fd
    bus = can.Bus(interface="virtual", channel=link.channel, ignore_config=True)
    try:
        for can_id, data in frames:
            extended = can_id > 0x7FF
            bus.send(
                can.Message(
                    arbitration_id=can_id,
                    data=data,
                    is_extended_id=extended,
                    is_fd=fd or len(data) > 8,
                    bitrate_switch=fd,
                )
            )
    finally:
        bus.shutdown()


def _reseal(data: bytes) -> bytes:
    return data[:-4] + struct.pack("<I", crc32(data[:-4]))


def _exchange(link: CanTransport, rng: np.random.Generator) -> None:
    """One valid message each way; both must arrive exactly as sent."""
    robot, operator = link.endpoint("robot"), link.endpoint("operator")
    est = robot.send(_estimate(rng))
    pol = operator.send(_policy(rng, int(rng.integers(1, 60))))
    link.sync(timeout_s=10)
    assert operator.receive() == [est]
    assert robot.receive() == [pol]


def _threads_alive(link: CanTransport) -> bool:
    eps = [
        ep
        for ep in (link.endpoint("robot"), link.endpoint("operator"))
        if isinstance(ep, CanEndpoint)
    ]
    return all(
        ep._rx_thread.is_alive() and s.main_thread is not None and s.main_thread.is_alive()
        for ep in eps
        for s in (ep._tx_stack, ep._rx_stack)
    )


@pytest.fixture(params=[False, True], ids=["classic", "fd"])
def link(request: pytest.FixtureRequest) -> Iterator[CanTransport]:
    transport = create_transport("can", fd=request.param, isotp_timeout_s=0.3)
    assert isinstance(transport, CanTransport)
    yield transport
    transport.close()


# --------------------------------------------------------------- bad input
def test_bad_input_is_rejected_and_valid_traffic_still_gets_through(link: CanTransport) -> None:
    rng = np.random.default_rng(10)
    fd = link.link_model.timing.fd
    profile = IsoTpProfile(fd=fd)
    codec = Codec()
    good = codec.encode(_estimate(rng), 900)
    est_frames = profile.segment(good)
    flipped = bytearray(good)
    flipped[20] ^= 0x40
    wrong_version = bytearray(good)
    wrong_version[0] = 9

    def transfer(payload: bytes, can_id: int = ids.EST_DATA) -> list[tuple[int, bytes]]:
        return [(can_id, f) for f in profile.segment(payload)]

    cases: list[tuple[str, list[tuple[int, bytes]]]] = [
        ("unknown_id", [(0x7FF, bytes(8)), (0x1ABCDE, b"\x01\x02")]),
        ("isotp_bad_frame", [(ids.EST_DATA, b"\x07\x01\x02")]),  # single frame shorter than it says
        (
            "isotp_too_long",
            [(ids.EST_DATA, b"\x10\x00\x7f\xff\xff\xff" + bytes(2 if not fd else 58))],
        ),
        ("crc", transfer(bytes(flipped))),
        ("version", transfer(bytes(wrong_version))),
        ("truncated", transfer(_reseal(good[:-8] + good[-4:]))),
        ("oversized", transfer(_reseal(good[:-4] + bytes(8) + good[-4:]))),
        ("wrong_type", transfer(codec.encode(_policy(rng, 3), 5))),  # a policy on the estimate id
        (
            "isotp_sequence",
            [(ids.EST_DATA, est_frames[0]), (ids.EST_DATA, b"\x22" + est_frames[1][1:])],
        ),
        ("isotp_unexpected_cf", [(ids.EST_DATA, est_frames[-1])]),
        (
            "isotp_timeout",
            [(ids.EST_DATA, est_frames[0])],
        ),  # a transfer that stops after its first frame
        ("crc", [(ids.EST_ACK, b"\x02\x81\x00\x00\x00\x00\x00\x00")]),
        ("unexpected_ack", [(ids.EST_ACK, codec.encode(AckMsg(MsgType.ESTIMATE, 4321)))]),
        ("crc", transfer(bytes(flipped), ids.CTRL_DATA)),  # the other direction
    ]
    if fd:
        # a first frame must fill a valid CAN FD length; 10 bytes is none
        cases.append(("isotp_bad_frame", [(ids.EST_DATA, bytes([0x10, 0x40]) + bytes(8))]))
    _exchange(link, rng)
    for reason, frames in cases:
        before = link.rejections.by_reason().get(reason, 0)
        _inject(link, frames)
        assert wait_for(lambda r=reason, b=before: link.rejections.by_reason().get(r, 0) > b), (
            reason
        )
        assert link.wait_quiet(quiet_s=0.02)  # what the injection caused came within ms
        _exchange(link, rng)
    # a replay of the last accepted estimate is a duplicate: not delivered again, acked again
    sent_est = link.endpoint("robot").send(_estimate(rng))
    link.sync(timeout_s=5)
    assert link.endpoint("operator").receive() == [sent_est]
    replay = codec.encode(sent_est, link.endpoint("robot").last_sent.seq)  # type: ignore[union-attr]
    before = link.rejections.by_reason().get("duplicate", 0)
    _inject(link, transfer(replay))
    assert wait_for(lambda: link.rejections.by_reason().get("duplicate", 0) > before)
    assert link.wait_quiet(quiet_s=0.02)
    assert link.endpoint("operator").receive() == []
    stats = link.stats()
    assert stats["rejected"] == sum(stats["rejected_by_reason"].values()) >= len(cases)
    assert stats["frames_other"] >= 2  # the unknown-id frames are on the bus, outside both links
    assert _threads_alive(link)


def test_bus_fuzz_random_frames_between_valid_messages(link: CanTransport) -> None:
    """Random frames on the protocol's identifiers (and others) never crash an endpoint."""
    rng = np.random.default_rng(11)
    fd = link.link_model.timing.fd
    id_choices = [*sorted(ids.PROTOCOL_IDS), 0x000, 0x555, 0x7FF]
    lengths = list(FD_LENGTHS) if fd else list(range(9))
    n_frames = 0
    for _ in range(5):
        frames = []
        for _ in range(30):
            data = bytearray(
                rng.integers(0, 256, size=int(rng.choice(lengths)), dtype=np.uint8).tobytes()
            )
            if data and rng.random() < 0.7:
                data[0] = (int(rng.integers(0, 4)) << 4) | (data[0] & 0x0F)  # plausible PCI
            frames.append((int(rng.choice(id_choices)), bytes(data)))
        n_frames += len(frames)
        _inject(link, frames)
        assert link.wait_quiet(quiet_s=0.1)
        _exchange(link, rng)
    assert n_frames == 150
    assert link.rejections.total > 0 and _threads_alive(link)


# --------------------------------------------------------------- channels, sync
def test_parallel_transports_do_not_see_each_other() -> None:
    rng = np.random.default_rng(12)
    with create_transport("can") as a, create_transport("can") as b:
        assert isinstance(a, CanTransport) and isinstance(b, CanTransport)
        assert a.channel != b.channel
        sent = a.endpoint("robot").send(_estimate(rng))
        a.sync(timeout_s=5)
        assert a.endpoint("operator").receive() == [sent]
        assert b.endpoint("operator").receive() == []
        assert b.stats()["frames_est"] == 0 and b.stats()["frames_other"] == 0


def test_sync_counts_a_lost_message(monkeypatch: pytest.MonkeyPatch) -> None:
    with create_transport("can") as link:
        operator = link.endpoint("operator")
        monkeypatch.setattr(operator, "_on_payload", lambda data: None)  # the payload vanishes
        link.endpoint("robot").send(_estimate(np.random.default_rng(13)))
        t0 = time.monotonic()
        link.sync(timeout_s=10)
        assert time.monotonic() - t0 < 5
        assert link.stats()["rejected_by_reason"] == {"lost": 1}
    with create_transport("memory") as memory:
        monkeypatch.setattr(memory.endpoint("operator"), "_on_payload", lambda data: None)
        memory.endpoint("robot").send(_estimate(np.random.default_rng(13)))
        memory.sync()
        assert memory.stats()["rejected_by_reason"] == {"lost": 1}


def test_sync_waits_for_receivers_that_are_behind(monkeypatch: pytest.MonkeyPatch) -> None:
    """A sender that has put its last frame on the bus is not the end of a transfer: the
    receiver may still hold thousands of frames (a 187 kB UR5 policy on a loaded machine)."""
    rng = np.random.default_rng(15)
    with create_transport("can") as link:
        robot = link.endpoint("robot")
        assert isinstance(robot, CanEndpoint)
        stack = robot._rx_stack
        process = stack._process_rx

        def slow(msg: object) -> object:
            time.sleep(0.0005)  # a receiver 0.5 ms per frame behind: seconds for this policy
            return process(msg)

        monkeypatch.setattr(stack, "_process_rx", slow)
        pol = link.endpoint("operator").send(_policy(rng, 400))  # about 2,300 classic frames
        link.sync(timeout_s=60)
        assert link.rejections.by_reason() == {}
        assert robot.receive() == [pol]


def test_endpoints_started_under_traffic_keep_listening() -> None:
    """Frames on the bus while an endpoint starts (a busy bus, a hostile node) must not
    end its notifier thread: it would never hear anything again."""
    channel = f"busy-{uuid.uuid4().hex[:8]}"
    stop = threading.Event()

    def flood() -> None:
        bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        try:
            while not stop.is_set():
                for can_id in (ids.EST_ACK, ids.CTRL_ACK, 0x7FF):
                    bus.send(
                        can.Message(arbitration_id=can_id, data=b"\x00" * 8, is_extended_id=False)
                    )
                time.sleep(0.0002)
        finally:
            bus.shutdown()

    flooder = threading.Thread(target=flood, daemon=True)
    flooder.start()
    try:
        with create_transport("can", interface="virtual", channel=channel) as link:
            assert isinstance(link, CanTransport)
            stop.set()
            flooder.join(timeout=5)
            _exchange(link, np.random.default_rng(16))
    finally:
        stop.set()
        flooder.join(timeout=5)


def test_sync_gives_up_on_a_payload_that_waits_undecoded() -> None:
    """sync never aborts a run because of the bus: what it waited for in vain is counted."""
    with create_transport("can") as link:
        operator = link.endpoint("operator")
        assert isinstance(operator, CanEndpoint)
        operator._stop.set()  # its decode thread stops; the payload stays queued
        operator._rx_thread.join(timeout=2)
        link.endpoint("robot").send(_estimate(np.random.default_rng(14)))
        t0 = time.monotonic()
        link.sync(timeout_s=0.5)
        assert 0.5 <= time.monotonic() - t0 < 8.0  # it waited its timeout, then gave up
        assert link.rejections.by_reason().get("sync_timeout") == 1
        link.sync(timeout_s=0.5)  # nothing is pending any more
        assert link.rejections.by_reason().get("sync_timeout") == 1


def test_interface_errors_are_transport_errors() -> None:
    with pytest.raises(TransportError, match="unknown CAN interface 'pcan'"):
        CanTransport(interface="pcan")
    with pytest.raises(TransportError, match="needs a channel"):
        CanTransport(interface="socketcan")
    with pytest.raises(
        TransportError, match="cannot open CAN interface 'socketcan' channel 'evtelenone0'"
    ):
        CanTransport(channel="evtelenone0")  # a named channel means socketcan
    with pytest.raises(TransportError):
        CanTransport(stmin=200)


def test_socketcan_vcan0() -> None:
    try:
        link = CanTransport(interface="socketcan", channel="vcan0")
    except TransportError as err:
        pytest.skip(
            "SocketCAN vcan0 is not available on this machine (no vcan kernel module?): "
            f"{err.__cause__ or err}"
        )
    with link:
        rng = np.random.default_rng(15)
        _exchange(link, rng)


# --------------------------------------------------------------- the bus log
@pytest.fixture(scope="module", params=[False, True], ids=["classic", "fd"])
def episode(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, object]:
    """A short episode: 20 steps, an estimate at 16 of them, policies at 3 (one > 4095 bytes)."""
    out = tmp_path_factory.mktemp("episode")
    rng = np.random.default_rng(16)
    sent: list[EstimateMsg | PolicyMsg] = []
    with create_transport("can", fd=request.param, log_path=out / "can.log") as link:
        robot, operator = link.endpoint("robot"), link.endpoint("operator")
        for k in range(20):
            if k % 5 != 4:
                sent.append(robot.send(_estimate(rng, step=k)))
            if k in (0, 7, 15):
                sent.append(operator.send(_policy(rng, {0: 150, 7: 60, 15: 5}[k], k0=k)))
            link.sync(timeout_s=10)
            operator.receive(), robot.receive()
        records = link.records
        stats = link.stats(episode_duration_s=0.2)
    copied = out / "copy"
    with create_transport("can", fd=request.param) as link2:  # logs to a temporary file
        link2.endpoint("robot").send(_estimate(rng))
        link2.sync(timeout_s=5)
        written = link2.write_artifacts(copied)
    return {
        "sent": sent,
        "log": out / "can.log",
        "stats": stats,
        "records": records,
        "written": written,
        "fd": request.param,
    }


def test_log_reassembles_to_exactly_what_was_sent(episode: dict[str, object]) -> None:
    sent = episode["sent"]
    got = read_can_log(episode["log"])  # type: ignore[arg-type]
    # each link keeps its order; an estimate and a policy of the same step share the bus
    for kind, n in ((EstimateMsg, 16), (PolicyMsg, 3)):
        assert [m for m in got if isinstance(m, kind)] == [m for m in sent if isinstance(m, kind)]  # type: ignore[attr-defined]
        assert sum(isinstance(m, kind) for m in got) == n
    with_acks = read_can_log(episode["log"], include_acks=True)  # type: ignore[arg-type]
    assert sum(isinstance(m, AckMsg) for m in with_acks) == 19
    result = read_can_log_entries(episode["log"])  # type: ignore[arg-type]
    assert not result.rejected
    stats = episode["stats"]
    assert result.frames == stats["frames_est"] + stats["frames_ctrl"]  # type: ignore[index]
    records = episode["records"]
    assert stats["frames_ctrl"] == sum(r.frames for r in records if r.kind == "ctrl")  # type: ignore[attr-defined, index]
    assert stats["bus_load"] == pytest.approx(  # type: ignore[index]
        (stats["bus_time_est_s"] + stats["bus_time_ctrl_s"]) / 0.2  # type: ignore[index]
    )


def test_write_artifacts_puts_can_log_in_the_output_folder(episode: dict[str, object]) -> None:
    written = episode["written"]
    assert [p.name for p in written] == ["can.log"]  # type: ignore[attr-defined]
    assert len(read_can_log(written[0])) == 1  # type: ignore[index]
    with pytest.raises(TransportError, match="no CAN log"):
        read_can_log(Path(str(written[0]) + ".missing"))  # type: ignore[index]


def test_cantools_decodes_every_frame_of_the_log(episode: dict[str, object]) -> None:
    """``cantools decode`` with the shipped DBC reads every line (CAN FD: ``--no-strict``)."""
    if episode["fd"]:
        args = ["--no-strict"]  # CAN FD data frames are longer than the DBC's 8 bytes
    else:
        args = []  # strict: every classic frame is exactly what the DBC describes
    log = Path(episode["log"])  # type: ignore[arg-type]
    cmd = [
        sys.executable,
        "-m",
        "cantools",
        "decode",
        "--single-line",
        *args,
        str(ROOT / "interfaces" / "evtele.dbc"),
    ]
    with log.open() as stdin:
        out = subprocess.run(cmd, stdin=stdin, capture_output=True, text=True, check=True).stdout
    lines = out.splitlines()
    assert len(lines) == len(log.read_text().splitlines())
    assert all(" :: " in line for line in lines)
    assert not [
        line for line in lines if "Unknown" in line or "rror" in line or "ong data size" in line
    ]
    acks = [line for line in lines if "_ACK(" in line]
    assert len(acks) == 19 and all("AckedSeq" in line and "Crc32" in line for line in acks)
    assert sum("FfxMsgType: POLICY" in line or "FfMsgType: POLICY" in line for line in lines) == 3


def _log_frames(path: Path) -> list[str]:
    frames = []
    for line in path.read_text().splitlines():
        m = _LOG_LINE.match(line)
        assert m, line
        frames.append(m.group(1))
    return frames


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_live_frames_are_the_golden_vectors(fd: bool, tmp_path: Path) -> None:
    """can-isotp on the bus emits exactly the frames interfaces/test_vectors/ documents."""
    codec = Codec()
    vec = {
        n: codec.decode(bytes.fromhex("".join((VECTORS / f"{n}.hex").read_text().split())))
        for n in (
            "estimate_nx2_f32",
            "estimate_nx4_f32",
            "policy_nx4_nu2_m3_f32",
            "policy_nx4_nu2_m103_f32",
        )
    }
    bus = "fd" if fd else "classic"
    with create_transport("can", fd=fd, log_path=tmp_path / "can.log") as link:
        robot, operator = link.endpoint("robot"), link.endpoint("operator")
        for sender, names in (
            (robot, ["estimate_nx2_f32", "estimate_nx4_f32"]),
            (operator, ["policy_nx4_nu2_m3_f32", "filler", "policy_nx4_nu2_m103_f32"]),
        ):
            for name in names:  # seq 0, 1, 2 in this order, as in the vectors
                msg = vec.get(name, vec["policy_nx4_nu2_m3_f32"])
                assert sender.send(msg) == msg  # type: ignore[arg-type]
                link.sync(timeout_s=10)
    frames = _log_frames(tmp_path / "can.log")
    expected: list[str] = []
    for name in (
        "estimate_nx2_f32",
        "estimate_nx4_f32",
        "policy_nx4_nu2_m3_f32",
        None,
        "policy_nx4_nu2_m103_f32",
    ):
        if name is None:  # the filler policy: same frames as m3 but for seq 1
            n = len((VECTORS / f"policy_nx4_nu2_m3_f32.{bus}.frames").read_text().split())
            expected += frames[len(expected) : len(expected) + n]
            continue
        expected += (VECTORS / f"{name}.{bus}.frames").read_text().split()
    assert frames == expected
