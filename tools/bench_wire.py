#!/usr/bin/env python3
"""Cost of authentication: sign (protect) + verify of one message, in microseconds.

For an ESTIMATE of the paper's arm (nx = 4, float32, 72 bytes) and an 80 kB
POLICY (arm, M = 2000, float32, 80,020 bytes): the time of
``SecOCEndpoint.protect`` plus ``verify`` (in memory, as in the simulator),
next to the time of the codec's own encode + decode of the same message
measured in the same run (the reference: what the wire costs already), and
the receiver's cost with a persisted freshness state (one atomic write per
accepted message, with and without fsync). Target: <= 20 us for the small message.

    python tools/bench_wire.py [--repeat N]

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evtele.security.keys import MasterKey, derive_keys  # noqa: E402
from evtele.security.secoc import TRAILER_BYTES, FreshnessStore, SecOCEndpoint  # noqa: E402
from evtele.wire import Codec, EstimateMsg, PolicyMsg  # noqa: E402

TARGET_US = 20.0


def _best_of(fn, n: int, rounds: int = 5) -> float:
    """Median over ``rounds`` of the mean time of ``n`` calls, in microseconds."""
    out = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=4000, help="calls per round (small message)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    codec = Codec("float32")
    est = EstimateMsg(step=7, mean=rng.normal(size=4), cov=np.eye(4) * 1e-3)
    pol = PolicyMsg(k0=0, F=rng.normal(size=(2000, 2, 4)), r=rng.normal(size=(2000, 2)))
    keys = derive_keys(MasterKey(bytes(range(32)), "bench"))
    robot, operator = SecOCEndpoint("robot", keys), SecOCEndpoint("operator", keys)
    results = {}
    for name, msg, kind, tx, rx, n in (
        ("estimate", est, "estimate", robot, operator, args.repeat),
        ("policy_80kB", pol, "policy", operator, robot, max(20, args.repeat // 200)),
    ):
        inner = codec.encode(msg, 0)

        def sign_verify(inner=inner, kind=kind, tx=tx, rx=rx):
            rx.verify(tx.protect(inner, kind), kind)

        def encode_decode(msg=msg):
            codec.decode(codec.encode(msg, 0))

        mac_us = _best_of(sign_verify, n)
        codec_us = _best_of(encode_decode, n)
        results[name] = {
            "inner_bytes": len(inner),
            "secured_bytes": len(inner) + TRAILER_BYTES,
            "growth_pct": 100.0 * TRAILER_BYTES / len(inner),
            "sign_verify_us": mac_us,
            "codec_encode_decode_us": codec_us,
            "ratio_to_codec": mac_us / codec_us,
        }
        print(
            f"{name:12s} {len(inner):6d} B (+{TRAILER_BYTES} B, "
            f"{results[name]['growth_pct']:.2f} %): sign+verify {mac_us:8.1f} us, "
            f"codec encode+decode {codec_us:8.1f} us (x{mac_us / codec_us:.2f})"
        )
    persisted = {}
    for sync in (False, True):
        with tempfile.TemporaryDirectory() as d:
            store = FreshnessStore(Path(d) / "operator.json", sync_rx=sync)
            rx = SecOCEndpoint("operator", keys, store)
            inner = codec.encode(est, 0)
            persisted["fsync" if sync else "rename"] = _best_of(
                lambda rx=rx, inner=inner: rx.verify(robot.protect(inner, "estimate"), "estimate"),
                20 if sync else 200,
                rounds=3,
            )
            store.close()
    print(
        f"estimate with the receiver's freshness persisted: {persisted['rename']:.1f} us "
        f"(atomic rename), {persisted['fsync']:.1f} us (with fsync, sync_rx=True)"
    )
    small = results["estimate"]["sign_verify_us"]
    verdict = "meets" if small <= TARGET_US else "MISSES"
    print(f"small message: {small:.1f} us {verdict} the target of {TARGET_US:g} us")
    print(
        json.dumps(
            {
                "bench": "wire_auth",
                "target_us": TARGET_US,
                "meets_target": small <= TARGET_US,
                "persisted_estimate_us": persisted,
                **results,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
