"""The golden vectors of the SecOC profile (interfaces/secoc_vectors/secoc.json)."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from evtele.security.keys import MasterKey, derive_keys
from evtele.security.secoc import FreshnessStore, SecOCEndpoint, reconstruct_fv

ROOT = Path(__file__).resolve().parents[1]
VEC = json.loads((ROOT / "interfaces" / "secoc_vectors" / "secoc.json").read_text())


def test_vectors_file_is_current() -> None:
    r = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "gen_secoc_vectors.py"), "--check"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_direction_keys_from_the_documented_kdf() -> None:
    master = bytes.fromhex(VEC["master_key"])
    for direction, context in VEC["kdf"]["contexts"].items():
        c = cmac.CMAC(algorithms.AES(master))
        fixed = VEC["kdf"]["label"].encode() + b"\x00" + context.encode()
        c.update(struct.pack(">I", 1) + fixed + struct.pack(">I", 128))
        assert c.finalize().hex() == VEC["direction_keys"][direction]


@pytest.mark.parametrize("case", VEC["cases"], ids=lambda c: c["name"])
def test_case_from_its_parts_and_through_the_endpoints(case: dict) -> None:
    key = bytes.fromhex(VEC["direction_keys"][case["direction"]])
    inner = bytes.fromhex(case["inner"])
    mac_input = struct.pack("<H", case["data_id"]) + inner + struct.pack("<Q", case["freshness"])
    assert mac_input.hex() == case["mac_input"]
    c = cmac.CMAC(algorithms.AES(key))
    c.update(mac_input)
    mac = c.finalize()[: VEC["mac_bytes"]]
    assert mac.hex() == case["mac"]
    secured = inner + struct.pack("<I", case["freshness_wire"]) + mac
    assert secured.hex() == case["secured"]
    # an evtele sender at that freshness emits these bytes; its receiver accepts them
    keys = derive_keys(MasterKey(bytes.fromhex(VEC["master_key"]), "golden"))
    sender = "robot" if case["direction"] == "robot->operator" else "operator"
    receiver = "operator" if sender == "robot" else "robot"
    tx_store, rx_store = FreshnessStore(), FreshnessStore()
    tx_store._tx_next[case["kind"]] = case["freshness"]
    rx_store._rx_last[case["kind"]] = case["receiver_last_accepted"]
    tx = SecOCEndpoint(sender, keys, tx_store)
    rx = SecOCEndpoint(receiver, keys, rx_store)
    assert tx.protect(inner, case["kind"]).hex() == case["secured"]
    assert rx.verify(secured, case["kind"]) == inner


@pytest.mark.parametrize("case", VEC["reconstruct"], ids=str)
def test_reconstruction_cases(case: dict) -> None:
    assert reconstruct_fv(case["freshness_wire"], case["last_accepted"]) == case["freshness"]
