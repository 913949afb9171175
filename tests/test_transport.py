"""Transport plumbing without a bus: registry, CLI options, bit-timing model, ISO-TP profile."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evtele.errors import ConfigError, TransportError
from evtele.transport import (
    TransportOptions,
    add_transport_arguments,
    available_transports,
    create_transport,
    parse_bitrate,
    register_transport,
    transport_class,
)
from evtele.transport.memory import MemoryTransport
from evtele.transport.segmentation import IsoTpProfile, Reassembler
from evtele.transport.timing import (
    CanBitTiming,
    LinkModel,
    bus_load,
    classic_frame_bits,
    fd_frame_bits,
)


# ----------------------------------------------------------------- registry
def test_registry_names_and_unknown_name_lists_them() -> None:
    assert available_transports() == ["can", "memory"]
    with pytest.raises(TransportError, match=r"unknown transport 'udp'; available: can, memory"):
        create_transport("udp")


def test_unknown_option_lists_the_options() -> None:
    with pytest.raises(TransportError, match=r"no option colour.*float_format"):
        create_transport("memory", colour="red")


def test_registry_imports_lazily() -> None:
    code = "import evtele.transport, sys; print('can' in sys.modules, 'isotp' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_register_transport(monkeypatch: pytest.MonkeyPatch) -> None:
    import evtele.transport as transport

    monkeypatch.setattr(transport, "_REGISTRY", dict(transport._REGISTRY))
    register_transport("loopback", "evtele.transport.memory", "MemoryTransport")
    assert "loopback" in available_transports()
    assert transport_class("loopback") is MemoryTransport
    register_transport("broken", "evtele.transport.no_such_module", "X")
    with pytest.raises(TransportError, match="cannot be loaded"):
        create_transport("broken")
    register_transport("notatransport", "evtele.wire", "Codec")
    with pytest.raises(TransportError, match="is not a Transport"):
        create_transport("notatransport")


def test_bad_common_options() -> None:
    with pytest.raises(TransportError):
        create_transport("memory", float_format="float16")
    with pytest.raises(TransportError):
        create_transport("memory", blocksize=300)
    with pytest.raises(TransportError):
        create_transport("memory", bitrate=0)


# ---------------------------------------------------------------- CLI options
def _parse(*argv: str) -> TransportOptions:
    parser = argparse.ArgumentParser()
    add_transport_arguments(parser)
    return TransportOptions.from_args(parser.parse_args(list(argv)))


def test_cli_options_map_to_create_transport_arguments(tmp_path) -> None:  # noqa: ANN001
    opts = _parse("--transport", "can", "--can-fd", "--bitrate", "1M", "--data-bitrate", "4M")
    assert opts.kwargs(tmp_path) == {
        "fd": True,
        "bitrate": 1_000_000,
        "data_bitrate": 4_000_000,
        "float_format": "float32",
        "interface": None,
        "channel": None,
        "log_path": tmp_path / "can.log",
    }
    sock = _parse("--transport", "can", "--can-interface", "socketcan", "--can-channel", "vcan0")
    assert (sock.kwargs()["interface"], sock.kwargs()["channel"], sock.kwargs()["log_path"]) == (
        "socketcan",
        "vcan0",
        None,
    )
    memory = _parse("--float-format", "float64")
    assert memory.kwargs() == {
        "fd": False,
        "bitrate": 500_000,
        "data_bitrate": 2_000_000,
        "float_format": "float64",
    }
    with create_transport(memory.name, **memory.kwargs()) as link:
        assert link.float_format == "float64"


def test_cli_option_errors() -> None:
    with pytest.raises(ConfigError, match="need --transport can"):
        _parse("--can-channel", "vcan0")
    with pytest.raises(ConfigError, match="needs --can-channel"):
        _parse("--transport", "can", "--can-interface", "socketcan")
    with pytest.raises(SystemExit):
        _parse("--bitrate", "fast")


@pytest.mark.parametrize(
    ("text", "value"),
    [("500000", 500_000), ("500k", 500_000), ("1M", 1_000_000), ("2.5m", 2_500_000)],
)
def test_parse_bitrate(text: str, value: int) -> None:
    assert parse_bitrate(text) == value


@pytest.mark.parametrize("text", ["", "k", "-1", "0", "1.5", "abc"])
def test_parse_bitrate_rejects(text: str) -> None:
    with pytest.raises(ConfigError):
        parse_bitrate(text)


# ------------------------------------------------------------- bit timing
def test_classic_frame_bits_known_values() -> None:
    assert classic_frame_bits(8) == 135  # the textbook worst case, 11-bit ID
    assert classic_frame_bits(8, extended_id=True) == 160
    assert classic_frame_bits(0) == 55
    assert classic_frame_bits(8, stuffing="none") == 111
    with pytest.raises(ValueError):
        classic_frame_bits(9)


def test_fd_frame_bits_follow_protocol_md() -> None:
    assert fd_frame_bits(64) == (34, 678)
    assert fd_frame_bits(8) == (34, 113)
    assert fd_frame_bits(13) == fd_frame_bits(16)  # padded to the next FD length
    nominal, data = fd_frame_bits(20)  # CRC-21 from 20 bytes on
    assert data == 5 + 160 + (21 + 160) // 4 - 4 + 4 + 21 + 7
    assert fd_frame_bits(64, stuffing="none") == (30, 5 + 512 + 4 + 21 + 7)


def test_frame_time() -> None:
    classic = CanBitTiming(bitrate=500_000)
    assert classic.frame_time_s(8) == pytest.approx(270e-6)
    fd = CanBitTiming(bitrate=500_000, data_bitrate=2_000_000, fd=True)
    assert fd.frame_time_s(64) == pytest.approx(34 / 500e3 + 678 / 2e6)
    assert fd.frame_time_s(64, brs=False) == pytest.approx(712 / 500e3)
    assert fd.frame_time_s(8, fd=False) == classic.frame_time_s(8)
    longer_gap = CanBitTiming(bitrate=500_000, ifs_bits=10)
    assert longer_gap.frame_time_s(8) == pytest.approx((135 + 7) / 500e3)
    with create_transport("memory", ifs_bits=10) as link:
        assert link.link_model.timing.ifs_bits == 10
    with pytest.raises(ValueError):
        CanBitTiming(stuffing="some")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("n", "fd", "data_frames"),
    [
        (7, False, 1),
        (8, False, 2),
        (72, False, 1 + 10),  # 1 + ceil((72 - 6)/7)
        (4095, False, 1 + 585),
        (4096, False, 1 + 585),  # escape: 1 + ceil((4096 - 2)/7)
        (80_020, False, 1 + 11_432),
        (62, True, 1),
        (63, True, 2),
        (72, True, 2),
        (4095, True, 1 + 65),
        (4096, True, 1 + 65),  # 1 + ceil((4096 - 58)/63)
        (80_020, True, 1 + 1_270),
    ],
)
def test_frame_counts_follow_protocol_md(n: int, fd: bool, data_frames: int) -> None:
    profile = IsoTpProfile(fd=fd)
    groups, fc = profile.frame_lengths(n)
    assert sum(c for _, c in groups) == data_frames
    assert fc == (0 if data_frames == 1 else 1)
    cost = LinkModel(CanBitTiming(fd=fd)).cost(n)
    assert cost.frames == data_frames + fc + 1  # + the ack
    assert LinkModel(CanBitTiming(fd=fd), acks=False).cost(n).frames == data_frames + fc


def test_blocksize_adds_flow_control() -> None:
    # 20 consecutive frames in blocks of 8: FC after the FF, after CF 8 and after CF 16
    n = 6 + 20 * 7
    assert IsoTpProfile(blocksize=8).frame_lengths(n)[1] == 3
    assert IsoTpProfile(blocksize=20).frame_lengths(n)[1] == 1


def test_paper_orientation_policy_needs_over_a_second_at_1mbit() -> None:
    cost = LinkModel(CanBitTiming(bitrate=1_000_000)).cost(80_020)  # arm, M = 2000, float32
    assert cost.bus_time_s > 1.0
    assert bus_load(cost.bus_time_s, 20.0) == pytest.approx(cost.bus_time_s / 20.0)
    with pytest.raises(ValueError):
        bus_load(1.0, 0.0)


# ------------------------------------------------------------- segmentation
@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 9000), fd=st.booleans(), blocksize=st.integers(0, 3))
def test_segment_matches_frame_lengths_and_reassembles(n: int, fd: bool, blocksize: int) -> None:
    profile = IsoTpProfile(fd=fd, blocksize=blocksize)
    payload = bytes((i * 7) & 0xFF for i in range(n))
    frames = profile.segment(payload)
    groups, _ = profile.frame_lengths(n)
    assert sorted(len(f) for f in frames) == sorted(
        length for length, c in groups for _ in range(c)
    )
    assembler = Reassembler()
    out = [assembler.feed(f) for f in frames]
    assert out[-1] == payload and not assembler.errors
    if n > 4095:
        assert frames[0][:2] == b"\x10\x00" and int.from_bytes(frames[0][2:6], "big") == n


def test_reassembler_reasons() -> None:
    profile = IsoTpProfile()
    frames = profile.segment(bytes(100))
    cases = {
        "isotp_unexpected_cf": [frames[1]],
        "isotp_sequence": [frames[0], frames[2]],
        "isotp_interrupted": [frames[0], frames[1], frames[0]],
        "isotp_bad_frame": [b"\x07\x01\x02", b"", b"\x45\x00", b"\x00", b"\x10\x02" + bytes(6)],
        "isotp_unexpected_fc": [profile.flow_control()],
        "isotp_too_long": [b"\x10\x00\x7f\xff\xff\xff\x00\x00"],
    }
    for reason, sequence in cases.items():
        assembler = Reassembler()
        for frame in sequence:
            assert assembler.feed(frame) is None
        assert reason in assembler.errors, reason


# ------------------------------------------------------------- bench_bus.py
def _load_bench():  # noqa: ANN202
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "bench_bus.py"
    spec = importlib.util.spec_from_file_location("bench_bus", path)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_traffic_cost_skips_zero_sizes_and_sums_the_model() -> None:
    from evtele.transport.timing import traffic_cost

    model = LinkModel(CanBitTiming(bitrate=1_000_000))
    cost = traffic_cost(model, [72, 0, 72, 0], [0, 80_020], duration_s=20.0)
    assert (cost.messages_est, cost.messages_ctrl) == (2, 1)
    assert cost.frames_est == 2 * model.cost(72).frames
    assert cost.bus_time_ctrl_s == model.cost(80_020).bus_time_s == cost.longest_message_s
    assert cost.bus_load == pytest.approx((cost.bus_time_est_s + cost.bus_time_ctrl_s) / 20.0)


def test_bench_bus_prints_a_table_and_json_last(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    bench = _load_bench()
    fixed_mix = ["--simulate", "0", "--estimates", "250", "--policies", "8", "--horizon", "900"]
    assert bench.main(fixed_mix) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    report = json.loads(lines[-1])
    assert report["scenario"]["estimates"] == 250 and report["scenario"]["policy_bytes"] == 36_020
    rows = {(r["bus"], r["mix"]): r for r in report["results"]}
    assert set(rows) == {
        (b, m) for b in ("classic-500k", "classic-1M", "fd-500k/2M") for m in ("event", "periodic")
    }
    for bus in ("classic-500k", "classic-1M", "fd-500k/2M"):
        event, periodic = rows[(bus, "event")], rows[(bus, "periodic")]
        assert event["messages_est"] == 250 and periodic["messages_est"] == 2000
        assert periodic["messages_ctrl"] == 20 and event["bus_load"] < periodic["bus_load"]
    # the orientation figure of the issue: 2000 steps of the arm policy, classic 1 Mbit/s, > 1 s
    assert rows[("classic-1M", "periodic")]["longest_message_s"] > 1.0
    assert any("periodic" in line for line in lines[:-1])


def test_bench_bus_takes_the_mix_from_simulated_episodes(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import json

    bench = _load_bench()
    assert bench.main(["--simulate", "1"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = {(r["bus"], r["mix"]): r for r in report["results"]}
    periodic = rows[("classic-1M", "periodic")]
    event = rows[("classic-1M", "event")]
    # periodic: an estimate every step and a policy every decision of the paper's task
    assert periodic["messages_est"] == 2000 and periodic["messages_ctrl"] == 20
    assert 0 < event["messages_est"] < 2000 and 1 <= event["messages_ctrl"] < 20
    assert event["bus_load"] < periodic["bus_load"]


# ------------------------------------------------------------- memory inject
def test_memory_inject_rejects_garbage_and_delivers_valid_bytes() -> None:
    import numpy as np

    from evtele.wire import AckMsg, Codec, EstimateMsg, MsgType

    with create_transport("memory") as link:
        assert isinstance(link, MemoryTransport)
        codec = Codec()
        est = EstimateMsg(4, [1.0, 2.0], np.eye(2))
        link.inject("operator", b"\x02\x02garbage")
        link.inject("operator", codec.encode(est, 50)[:-1])
        link.inject("robot", codec.encode(est, 50))  # an estimate sent to the robot
        link.inject("robot", codec.encode(AckMsg(MsgType.ESTIMATE, 9)), ack=True)
        link.inject("robot", b"\x00" * 8, ack=True)
        reasons = {"crc": 2, "unexpected_ack": 1, "version": 1, "wrong_type": 1}
        assert link.stats()["rejected_by_reason"] == reasons
        link.inject("operator", codec.encode(est, 50))
        link.inject("operator", codec.encode(est, 50))  # the same seq again: not delivered twice
        assert link.endpoint("operator").receive() == [est]
        # both were acknowledged, and the robot never sent seq 50: two unexpected acks
        reasons.update(duplicate=1, unexpected_ack=3)
        assert link.stats()["rejected_by_reason"] == reasons and link.stats()["rejected"] == 8
        with pytest.raises(TransportError):
            link.inject("plant", b"")  # type: ignore[arg-type]
