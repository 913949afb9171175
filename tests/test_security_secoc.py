"""The SecOC profile: protect/verify round trips, tampering, replay, window, restarts."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evtele.errors import ConfigError
from evtele.security import secoc
from evtele.security.keys import MasterKey, derive_keys
from evtele.security.secoc import (
    DATA_IDS,
    HISTORY,
    MAC_BYTES,
    RESERVE_BLOCK,
    TRAILER_BYTES,
    WINDOW,
    AuthError,
    FreshnessStore,
    SecOCEndpoint,
    compute_mac,
    reconstruct_fv,
)

KEYS = derive_keys(MasterKey(bytes(range(32)), "test"))
OTHER_KEYS = derive_keys(MasterKey(bytes(range(1, 33)), "other"))
ROBOT_SENDS = [k for k, v in DATA_IDS.items() if v.sender == "robot"]
OPERATOR_SENDS = [k for k, v in DATA_IDS.items() if v.sender == "operator"]


def _pair(store_r=None, store_o=None, keys=KEYS):
    return SecOCEndpoint("robot", keys, store_r), SecOCEndpoint("operator", keys, store_o)


def _reason(ep: SecOCEndpoint, data: bytes, kind: str) -> str:
    with pytest.raises(AuthError) as ei:
        ep.verify(data, kind)
    return ei.value.reason


@settings(max_examples=200, deadline=None)
@given(inner=st.binary(min_size=1, max_size=300), kind=st.sampled_from(sorted(DATA_IDS)))
def test_round_trip_any_message(inner: bytes, kind: str) -> None:
    robot, operator = _pair()
    tx, rx = (robot, operator) if kind in ROBOT_SENDS else (operator, robot)
    for _ in range(3):
        data = tx.protect(inner, kind)
        assert len(data) == len(inner) + TRAILER_BYTES
        assert data[: len(inner)] == inner  # the inner message travels as it is
        assert rx.verify(data, kind) == inner


@settings(max_examples=60, deadline=None)
@given(inner=st.binary(min_size=1, max_size=80), data=st.data())
def test_any_flipped_bit_is_auth_failed_and_changes_nothing(inner: bytes, data) -> None:
    robot, operator = _pair()
    first = robot.protect(inner, "estimate")
    assert operator.verify(first, "estimate") == inner
    msg = robot.protect(inner, "estimate")
    bit = data.draw(st.integers(0, 8 * len(msg) - 1))
    bad = bytearray(msg)
    bad[bit // 8] ^= 1 << (bit % 8)
    assert _reason(operator, bytes(bad), "estimate") == "auth_failed"
    assert operator.store.last_rx("estimate") == 1  # the rejection changed nothing
    assert operator.verify(msg, "estimate") == inner  # the genuine one still passes


def test_every_bit_of_a_small_message_is_covered() -> None:
    """Exhaustive over the bits of an ESTIMATE-sized message: inner, freshness and MAC."""
    robot, operator = _pair()
    msg = robot.protect(bytes(range(72)), "estimate")
    for bit in range(8 * len(msg)):
        bad = bytearray(msg)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert _reason(operator, bytes(bad), "estimate") == "auth_failed", bit
    assert operator.verify(msg, "estimate") == bytes(range(72))


def test_wrong_key_wrong_kind_missing_mac_truncated() -> None:
    robot, operator = _pair()
    evil = SecOCEndpoint("robot", OTHER_KEYS)
    inner = b"\x01\x02" * 20
    assert _reason(operator, evil.protect(inner, "estimate"), "estimate") == "auth_failed"
    # a genuine robot message of another kind cannot pass as this kind (data id)
    assert _reason(operator, robot.protect(inner, "ack_policy"), "estimate") == "auth_failed"
    # the direction key: a policy made with the robot's direction key fails at the robot
    fake = SecOCEndpoint(
        "robot", KEYS, kinds={"policy": secoc.MessageKind("policy", 0x120, "robot")}
    )
    assert _reason(robot, fake.protect(inner, "policy"), "policy") == "auth_failed"
    # no MAC at all: the inner message alone, or with a zero trailer
    assert _reason(operator, inner, "estimate") == "auth_failed"
    assert _reason(operator, inner + bytes(TRAILER_BYTES), "estimate") == "auth_failed"
    for n in range(TRAILER_BYTES + 1):
        assert _reason(operator, bytes(n), "estimate") == "malformed"
    assert operator.store.last_rx("estimate") == 0
    good = robot.protect(inner, "estimate")
    assert operator.verify(good, "estimate") == inner


def test_replay_and_superseded_messages() -> None:
    robot, operator = _pair()
    msgs = [robot.protect(bytes([i]) * 30, "estimate") for i in range(5)]
    assert operator.verify(msgs[0], "estimate")
    assert _reason(operator, msgs[0], "estimate") == "replayed"
    # msgs[1..2] never arrive (a cut transfer); msgs[3] does
    assert operator.verify(msgs[3], "estimate") == bytes([3]) * 30
    assert _reason(operator, msgs[1], "estimate") == "stale"
    assert _reason(operator, msgs[3], "estimate") == "replayed"
    assert _reason(operator, msgs[0], "estimate") == "replayed"
    assert operator.verify(msgs[4], "estimate")
    # retransmissions are protected anew: the same inner bytes pass again
    again = robot.protect(bytes([4]) * 30, "estimate")
    assert again != msgs[4] and operator.verify(again, "estimate") == bytes([4]) * 30


def test_history_bounds_replayed_versus_stale() -> None:
    robot, operator = _pair()
    msgs = [robot.protect(b"m", "estimate") for _ in range(HISTORY + 10)]
    for m in msgs:
        operator.verify(m, "estimate")
    assert _reason(operator, msgs[-HISTORY], "estimate") == "replayed"
    assert _reason(operator, msgs[0], "estimate") == "stale"  # remembered no longer
    assert _reason(operator, msgs[-1], "estimate") == "replayed"


def _forge(kind: str, inner: bytes, fv: int, keys=KEYS) -> bytes:
    """A message with freshness ``fv`` made with the right key (as a sender would)."""
    mk = DATA_IDS[kind]
    mac = compute_mac(keys.key(mk.direction), mk.data_id, inner, fv)
    return inner + struct.pack("<I", fv & 0xFFFFFFFF) + mac


def test_acceptance_window_and_reconstruction_across_the_32_bit_wrap() -> None:
    _, operator = _pair()
    inner = b"x" * 10
    assert _reason(operator, _forge("estimate", inner, WINDOW + 1), "estimate") == "out_of_window"
    assert operator.verify(_forge("estimate", inner, WINDOW), "estimate") == inner
    # across the wrap of the 32 bits on the wire
    base = (1 << 32) - 3
    store = FreshnessStore()
    store._rx_last["estimate"] = base
    op = SecOCEndpoint("operator", KEYS, store)
    for fv in range(base + 1, base + 8):
        assert op.verify(_forge("estimate", inner, fv), "estimate") == inner
    assert store.last_rx("estimate") == base + 7
    # the same low 32 bits one epoch earlier: reconstructed as the old value, replayed/stale
    assert _reason(op, _forge("estimate", inner, base + 2), "estimate") == "replayed"
    assert _reason(op, _forge("estimate", inner, base - 100), "estimate") == "stale"


@given(last=st.integers(0, (1 << 62)), delta=st.integers(-(1 << 31) + 1, 1 << 31))
def test_reconstruction_is_exact_within_half_the_wire_range(last: int, delta: int) -> None:
    fv = last + delta
    if fv < 0:
        return
    assert reconstruct_fv(fv & 0xFFFFFFFF, last) == fv


def test_freshness_survives_a_sender_restart(tmp_path: Path) -> None:
    path_r = tmp_path / "robot.json"
    robot = SecOCEndpoint("robot", KEYS, FreshnessStore(path_r))
    operator = SecOCEndpoint("operator", KEYS)
    captured = [robot.protect(b"a" * 20, "estimate") for _ in range(3)]
    for m in captured:
        operator.verify(m, "estimate")
    assert json.loads(path_r.read_text())["tx_reserved"]["estimate"] == 1 + RESERVE_BLOCK
    robot.store.close()
    robot2 = SecOCEndpoint("robot", KEYS, FreshnessStore(path_r))  # the robot restarts
    m = robot2.protect(b"b" * 20, "estimate")
    assert operator.verify(m, "estimate") == b"b" * 20
    assert operator.store.last_rx("estimate") == 1 + RESERVE_BLOCK  # jumped past every used value
    for old in captured:
        assert _reason(operator, old, "estimate") in ("replayed", "stale")


def test_freshness_survives_a_receiver_restart(tmp_path: Path) -> None:
    path_o = tmp_path / "operator.json"
    robot = SecOCEndpoint("robot", KEYS)
    operator = SecOCEndpoint("operator", KEYS, FreshnessStore(path_o))
    msgs = [robot.protect(bytes([i]) * 20, "estimate") for i in range(4)]
    for m in msgs[:3]:
        operator.verify(m, "estimate")
    operator.store.close()
    operator2 = SecOCEndpoint("operator", KEYS, FreshnessStore(path_o))  # the operator restarts
    for m in msgs[:3]:
        assert _reason(operator2, m, "estimate") in ("replayed", "stale")
    assert _reason(operator2, msgs[2], "estimate") == "replayed"  # L itself is remembered
    assert operator2.verify(msgs[3], "estimate") == bytes([3]) * 20


def test_a_run_with_the_same_state_rejects_the_previous_runs_messages(tmp_path: Path) -> None:
    """Two 'episodes' with the same key and state files: the second rejects the first's."""
    run1 = []
    for run in range(2):
        robot = SecOCEndpoint("robot", KEYS, FreshnessStore(tmp_path / "r.json"))
        operator = SecOCEndpoint("operator", KEYS, FreshnessStore(tmp_path / "o.json"))
        msgs = [robot.protect(bytes([i]) * 20, "estimate") for i in range(5)]
        pols = [operator.protect(bytes([i]) * 40, "policy") for i in range(2)]
        if run == 1:
            for m in run1:
                kind = "estimate" if len(m) == 20 + TRAILER_BYTES else "policy"
                rx = operator if kind == "estimate" else robot
                assert _reason(rx, m, kind) in ("replayed", "stale")
        for m in msgs:
            operator.verify(m, "estimate")
        for p in pols:
            robot.verify(p, "policy")
        run1 = msgs + pols
        robot.store.close()
        operator.store.close()


def test_state_file_is_locked_and_checked(tmp_path: Path) -> None:
    p = tmp_path / "s.json"
    s1 = FreshnessStore(p)
    with pytest.raises(ConfigError, match="in use by another process"):
        FreshnessStore(p)
    s1.close()
    p.write_text("{not json")
    with pytest.raises(ConfigError, match="unreadable"):
        FreshnessStore(p)


def test_only_the_sender_protects_a_kind() -> None:
    robot, operator = _pair()
    with pytest.raises(ConfigError, match="does not send"):
        robot.protect(b"x", "policy")
    with pytest.raises(ConfigError, match="does not receive"):
        robot.verify(b"x" * 40, "estimate")
    with pytest.raises(ConfigError, match="unknown"):
        robot.protect(b"x", "telemetry")


def test_mac_is_8_bytes_of_aes_cmac_over_data_id_inner_and_full_freshness() -> None:
    robot, _ = _pair()
    inner = b"\x01\x01\x00\x00\x00\x02\x00\x00"
    msg = robot.protect(inner, "estimate")
    assert msg[len(inner) : len(inner) + 4] == struct.pack("<I", 1)
    k = KEYS.key("robot->operator")
    assert msg[-MAC_BYTES:] == compute_mac(k, 0x0110, inner, 1)
    from cryptography.hazmat.primitives import cmac
    from cryptography.hazmat.primitives.ciphers import algorithms

    c = cmac.CMAC(algorithms.AES(k))
    c.update(b"\x10\x01" + inner + struct.pack("<Q", 1))
    assert msg[-MAC_BYTES:] == c.finalize()[:8]


def test_the_kind_comes_from_the_type_byte_and_the_mac_binds_it() -> None:
    from evtele.security.secoc import KIND_OF_TYPE, kind_of

    robot, operator = _pair()
    for code, kind in KIND_OF_TYPE.items():
        inner = bytes([2, code]) + bytes(10)
        tx, rx = (robot, operator) if DATA_IDS[kind].sender == "robot" else (operator, robot)
        msg = tx.protect(inner, kind)
        assert kind_of(msg) == kind and rx.verify(msg, kind) == inner
    # a robot message whose type byte is changed to claim another robot kind: auth_failed
    msg = bytearray(robot.protect(bytes([2, 0x01]) + bytes(10), "estimate"))
    msg[1] = 0x04
    assert kind_of(bytes(msg)) == "receipt_policy"
    assert _reason(operator, bytes(msg), "receipt_policy") == "auth_failed"
    assert kind_of(b"\x02\x55" + bytes(20)) is None and kind_of(bytes(5)) is None
