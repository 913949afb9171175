#!/usr/bin/env python3
"""Policy encodings side by side: bytes, bus time, dJ/J, encode and decode time.

For each scenario (the paper's arm, the ur5 and panda default tasks) the
operator's first policy is designed from the start state, as in an episode
(k = 0, M = K steps), and written with every encoding of
:mod:`evtele.policy_codec` plus ``auto``. Per encoding the table gives the
message bytes, its modelled bus time on classic CAN (500 kbit/s for the arm,
1 Mbit/s for the 6- and 7-joint arms, acks included), dJ/J = (J_decoded -
J_full) / J_full at (0, x0) with J the closed-loop nominal cost the control
trigger uses, and the median encode and decode times in microseconds (in the
same run, so ratios to ``full`` hold on a noisy machine). For each knots
encoding it also times the encode with the NumPy knot search
(``_choose_knots_reference``, the code before the compiled search), reports
the ratio and checks that both give the same bytes. The last line is one
JSON object.

    python tools/bench_policy_codec.py                  # all three scenarios
    python tools/bench_policy_codec.py --scenario paper --repeats 3
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evtele.nodes.convert import policy_from_wire, policy_msg  # noqa: E402
from evtele.policy_codec import (  # noqa: E402
    AUTO_LADDER,
    PolicySelector,
    available_encodings,
    clear_knot_cache,
    make_encoding,
)
from evtele.robot import SHIPPED_ROBOTS_DIR  # noqa: E402
from evtele.sim.episode import build_setup  # noqa: E402
from evtele.sim.task import load_task  # noqa: E402
from evtele.transport.timing import CanBitTiming, LinkModel  # noqa: E402
from evtele.wire import Codec, PolicyMsg  # noqa: E402

SCENARIOS = {
    "paper": ("two_link_arm/reach.toml", 500_000),
    "ur5": ("ur5/reach.toml", 1_000_000),
    "panda": ("panda/reach.toml", 1_000_000),
}


def _median_us(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times))


def bench(scenario: str, repeats: int) -> list[dict]:
    path, bitrate = SCENARIOS[scenario]
    task = load_task(SHIPPED_ROBOTS_DIR / path)
    setup = build_setup(task, 0)
    op = setup.operator
    x0 = np.array(op.p_check.mean)
    policy = op.controller.design(0, x0)
    xs = np.asarray(op.controller.last_result.xs)[: policy.horizon]
    msg = policy_msg(policy, x_ref=xs)
    codec = Codec(task.float_format)  # type: ignore[arg-type]
    link = LinkModel(CanBitTiming(bitrate=bitrate))

    def J(m: PolicyMsg) -> float:
        return float(op.controller.cost_of(policy_from_wire(m, op.u_min, op.u_max), 0, x0))

    J_full = J(codec.preview(msg, make_encoding("full")))
    names = available_encodings() + [n for n in AUTO_LADDER if ":" in n] + ["auto"]
    rows = []
    for name in names:
        ref_us, same_bytes = None, None
        if name == "auto":
            sel = PolicySelector("auto", task.policy_tolerance)
            clear_knot_cache()
            t0 = time.perf_counter()
            chosen = sel.select(msg, codec, J, float(op.controller.cost_of(policy, 0, x0)))
            enc_us = 1e6 * (time.perf_counter() - t0)
            data = codec.encode(chosen.msg, 0)
            label = f"auto -> {chosen.encoding}"
        else:
            enc = make_encoding(name)
            fresh = PolicyMsg(msg.k0, msg.F, msg.r, encoding=enc.name, x_ref=xs)
            data = codec.encode(fresh, 0)

            def cold(fresh=fresh) -> None:
                clear_knot_cache()
                codec.encode(fresh, 0)

            enc_us = _median_us(cold, repeats)
            label = enc.name
            if name != "full":  # the NumPy knot search (before numba), in the same run
                ref_us, ref_data = _reference_encode(codec, fresh, repeats)
                same_bytes = ref_data == data
        dec_us = _median_us(lambda data=data: codec.decode(data), repeats)
        decoded = codec.decode(data)
        assert isinstance(decoded, PolicyMsg)
        cost = link.cost(len(data))
        rows.append(
            {
                "scenario": scenario,
                "encoding": label,
                "M": policy.horizon,
                "nx": msg.nx,
                "nu": msg.nu,
                "bytes": len(data),
                "bus_time_s": cost.bus_time_s,
                "bitrate": bitrate,
                "dJ_over_J": (J(decoded) - J_full) / abs(J_full),
                "encode_us": enc_us,
                "encode_ref_us": ref_us,
                "same_bytes_as_ref": same_bytes,
                "decode_us": dec_us,
            }
        )
    rows += _naive_rows(scenario, msg, J, J_full, link, bitrate)
    return rows


def _reference_encode(codec: Codec, msg: PolicyMsg, repeats: int) -> tuple[float, bytes]:
    """Cold encode time (us) and bytes with the NumPy reference as the knot search."""
    import evtele.policy_codec as pc

    fast = pc.choose_knots

    def reference(series, tol, nu, nx):
        nF, n_rel = nu * nx, nu * nx + nu
        mag = np.abs(series).max(axis=0)
        floor = 1e-9 * mag[:n_rel] + 1e-300
        u_floor = 1e-6 * mag[nF:n_rel].max(initial=0.0) + 1e-12
        return pc._choose_knots_reference(series, tol, nu, nx, floor, u_floor)

    pc.choose_knots = reference  # type: ignore[assignment]
    try:

        def cold() -> None:
            clear_knot_cache()
            codec.encode(msg, 0)

        us = _median_us(cold, max(1, min(repeats, 3)))
        clear_knot_cache()
        data = codec.encode(msg, 0)
    finally:
        pc.choose_knots = fast  # type: ignore[assignment]
        clear_knot_cache()
    return us, data


def _naive_rows(scenario, msg: PolicyMsg, J, J_full: float, link: LinkModel, bitrate: int):
    """Candidates that were measured and rejected: F and r rounded or decimated directly.

    Not wire encodings; ``bytes`` is what such a body would take (16-byte header,
    CRC). They show why the nominal form is needed: r_t nearly cancels F_t x_t.
    """
    M, nu, nx = msg.F.shape
    V = np.concatenate([msg.F.reshape(M, nu * nx), msg.r], axis=1)
    out = []

    def row(label: str, W: np.ndarray, nbytes: int) -> None:
        F = W[:, : nu * nx].reshape(M, nu, nx)
        dJ = (J(PolicyMsg(msg.k0, F, W[:, nu * nx :])) - J_full) / abs(J_full)
        cost = link.cost(20 + nbytes)
        out.append(
            {
                "scenario": scenario,
                "encoding": label,
                "M": M,
                "nx": nx,
                "nu": nu,
                "bytes": 20 + nbytes,
                "bus_time_s": cost.bus_time_s,
                "bitrate": bitrate,
                "dJ_over_J": dJ,
                "encode_us": None,
                "encode_ref_us": None,
                "same_bytes_as_ref": None,
                "decode_us": None,
            }
        )

    row("(rejected) F, r float16", V.astype(np.float16).astype(float), 2 * V.size)
    lo, hi = V.min(axis=0), V.max(axis=0)
    step = np.where(hi > lo, (hi - lo) / 65535, 1.0)
    row(
        "(rejected) F, r int16/series",
        lo + np.rint((V - lo) / step) * step,
        2 * V.size + 8 * V.shape[1],
    )
    for stride in (5, 10):
        idx = np.unique(np.r_[np.arange(0, M, stride), M - 1])
        W = np.stack([np.interp(np.arange(M), idx, V[idx, j]) for j in range(V.shape[1])], 1)
        row(f"(rejected) F, r every {stride}th step", W, 4 * idx.size * V.shape[1] + 2 * idx.size)
    return out


def _us(t: float | None) -> str:
    return "-" if t is None else f"{t:.0f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", choices=[*SCENARIOS, "all"], default="all")
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats (median)")
    args = ap.parse_args(argv)
    out = []
    for sc in SCENARIOS if args.scenario == "all" else [args.scenario]:
        rows = bench(sc, args.repeats)
        r0 = rows[0]
        bus = f"classic CAN {r0['bitrate'] // 1000} kbit/s"
        print(f"\n{sc}: nx={r0['nx']} nu={r0['nu']} M={r0['M']}, {bus}")
        head = ("encoding", "bytes", "bus ms", "dJ/J", "enc us", "ref us", "ref/enc", "dec us")
        print("  {:<34} {:>8} {:>9} {:>10} {:>9} {:>9} {:>7} {:>8}".format(*head))
        for r in rows:
            ratio = "-"
            if r["encode_ref_us"] is not None:
                ratio = f"{r['encode_ref_us'] / r['encode_us']:.0f}x"
                if not r["same_bytes_as_ref"]:
                    ratio += "!"  # the compiled search changed the bytes
            print(
                f"  {r['encoding']:<34} {r['bytes']:>8} {1e3 * r['bus_time_s']:>9.2f} "
                f"{r['dJ_over_J']:>10.2e} {_us(r['encode_us']):>9} "
                f"{_us(r['encode_ref_us']):>9} {ratio:>7} {_us(r['decode_us']):>8}"
            )
        same = [r["same_bytes_as_ref"] for r in rows if r["same_bytes_as_ref"] is not None]
        print(f"  bytes as the NumPy reference's: {sum(same)} of {len(same)} encodings")
        out += rows
    print(json.dumps({"rows": out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
