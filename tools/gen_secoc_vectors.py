#!/usr/bin/env python3
"""Write the golden vectors of the SecOC profile: interfaces/secoc_vectors/secoc.json.

Deterministic (a fixed master key, fixed messages and freshness values). The
file holds the master key, the two derived direction keys, and for each case
the inner message, the full freshness value, the MAC input, the MAC and the
secured message, all in lowercase hex; and reconstruction cases (last
accepted value, low 32 bits on the wire, reconstructed value). The inner
messages are inline: they are any bytes to the profile (a protocol-v1
ESTIMATE, an ACK, a short POLICY body), so the vectors do not change when
the message layouts do. Usage::

    python tools/gen_secoc_vectors.py            # (re)write the file
    python tools/gen_secoc_vectors.py --check    # exit 1 if it differs
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evtele.security.keys import (  # noqa: E402
    DIRECTIONS,
    KDF_LABEL,
    MasterKey,
    derive_direction_key,
)
from evtele.security.secoc import (  # noqa: E402
    DATA_IDS,
    FV_WIRE_BYTES,
    MAC_BYTES,
    RESERVE_BLOCK,
    WINDOW,
    compute_mac,
    reconstruct_fv,
)

OUT = ROOT / "interfaces" / "secoc_vectors" / "secoc.json"
MASTER = bytes(range(32))

# name, kind, inner message (hex), full freshness value
CASES = [
    # protocol v1 ESTIMATE estimate_nx2_f32 (PROTOCOL.md section 4)
    (
        "estimate_fv1",
        "estimate",
        "0101000000020000070000000000003f0000a0bf0000803e0000803d000000407890180a",
        1,
    ),
    (
        "estimate_fv_wrap",
        "estimate",
        "0101000000020000070000000000003f0000a0bf0000803e0000803d000000407890180a",
        (1 << 32) + 2,
    ),
    ("ack_policy_fv7", "ack_policy", "0182ffff68656fc5", 7),
    ("ack_estimate_fv1", "ack_estimate", "01810100b4a7d6ec", 1),
    ("policy_fv_large", "policy", "0102000000040200000000000100000000000000", (1 << 60) + 12345),
]
# last accepted value, low 32 bits on the wire -> reconstructed value
RECONSTRUCT = [
    (0, 1),
    (41, 42),
    ((1 << 32) - 2, 1),
    ((1 << 32) + 5, 0xFFFFFFF0),
    (1000, 999),
    (5, 0x80000005),
]


def build() -> dict:
    master = MasterKey(MASTER, "golden")
    keys = {d: derive_direction_key(master, d) for d in DIRECTIONS}
    cases = []
    for name, kind, inner_hex, fv in CASES:
        mk = DATA_IDS[kind]
        inner = bytes.fromhex(inner_hex)
        mac_input = struct.pack("<H", mk.data_id) + inner + struct.pack("<Q", fv)
        mac = compute_mac(keys[mk.direction], mk.data_id, inner, fv)
        fv_low = fv & ((1 << (8 * FV_WIRE_BYTES)) - 1)
        secured = inner + struct.pack("<I", fv_low) + mac
        cases.append(
            {
                "name": name,
                "kind": kind,
                "data_id": mk.data_id,
                "direction": mk.direction,
                "inner": inner.hex(),
                "freshness": fv,
                "freshness_wire": fv_low,
                "mac_input": mac_input.hex(),
                "mac": mac.hex(),
                "secured": secured.hex(),
                "receiver_last_accepted": fv - 1,
            }
        )
    return {
        "profile": "evtele-secoc-1",
        "mac_bytes": MAC_BYTES,
        "freshness_wire_bytes": FV_WIRE_BYTES,
        "window": WINDOW,
        "reserve_block": RESERVE_BLOCK,
        "kdf": {
            "prf": "AES-CMAC (AES-256 key)",
            "mode": "NIST SP 800-108r1 counter mode, r = 32, L = 128, counter before fixed input",
            "label": KDF_LABEL.decode(),
            "contexts": {d: c.decode() for d, c in DIRECTIONS.items()},
        },
        "master_key": MASTER.hex(),
        "direction_keys": {d: k.hex() for d, k in keys.items()},
        "data_ids": {k: v.data_id for k, v in DATA_IDS.items()},
        "cases": cases,
        "reconstruct": [
            {"last_accepted": last, "freshness_wire": low, "freshness": reconstruct_fv(low, last)}
            for last, low in RECONSTRUCT
        ],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the file differs")
    args = ap.parse_args()
    text = json.dumps(build(), indent=1) + "\n"
    if args.check:
        same = OUT.is_file() and OUT.read_text() == text
        print("secoc vectors up to date" if same else f"{OUT} differs; regenerate it")
        return 0 if same else 1
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
