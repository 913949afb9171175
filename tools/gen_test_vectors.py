#!/usr/bin/env python3
"""Write the golden test vectors in interfaces/test_vectors/ (deterministic; no randomness).

For each vector NAME:

- ``NAME.hex``: the encoded message, lowercase hex, 32 bytes per line;
- ``NAME.classic.frames`` / ``NAME.fd.frames``: every frame of the exchange on
  the bus in order (data frames, the receiver's flow control, its ack), one per
  line in candump syntax (``110#...`` classic, ``110##1...`` CAN FD with BRS);
- ``vectors.json``: the header fields and decoded values of every vector;
- ``policy_encodings.json``: the same for the compact policy encodings
  (PROTOCOL.md section 19), with their knots and knot values.

The float32 vectors use values that float32 holds exactly, so the JSON
numbers are the decoded values; the float64 vectors use arbitrary doubles
(JSON carries them exactly). Usage::

    python tools/gen_test_vectors.py            # (re)write interfaces/test_vectors/
    python tools/gen_test_vectors.py --check    # exit 1 if the files differ
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evtele import policy_codec  # noqa: E402
from evtele.transport import ids  # noqa: E402
from evtele.transport.segmentation import IsoTpProfile  # noqa: E402
from evtele.wire import (  # noqa: E402
    PROTOCOL_VERSION,
    AckMsg,
    Codec,
    EstimateMsg,
    Message,
    MsgType,
    PolicyMsg,
    ReceiptMsg,
    ReceiptStatus,
    crc32,
)

DEFAULT_OUT = ROOT / "interfaces" / "test_vectors"
_DATA_ID = {
    MsgType.ESTIMATE: ids.EST_DATA,
    MsgType.POLICY: ids.CTRL_DATA,
    MsgType.RECEIPT_ESTIMATE: ids.EST_RCPT,
    MsgType.RECEIPT_POLICY: ids.CTRL_RCPT,
}
_FC_ID = {
    MsgType.ESTIMATE: ids.EST_FC,
    MsgType.POLICY: ids.CTRL_FC,
    MsgType.RECEIPT_ESTIMATE: ids.EST_RCPT_FC,
    MsgType.RECEIPT_POLICY: ids.CTRL_RCPT_FC,
}
# the link-layer ack answers the sender's channel: the operator's receipts are acked like
# its policies, the robot's like its estimates
_ACK_OF = {
    MsgType.ESTIMATE: MsgType.ESTIMATE,
    MsgType.POLICY: MsgType.POLICY,
    MsgType.RECEIPT_ESTIMATE: MsgType.POLICY,
    MsgType.RECEIPT_POLICY: MsgType.ESTIMATE,
}
_ACK_ID = {MsgType.ESTIMATE: ids.EST_ACK, MsgType.POLICY: ids.CTRL_ACK}


def _vectors() -> list[tuple[str, Message, int, str]]:
    """(name, message, seq, float format), fixed forever once published."""
    est2 = EstimateMsg(7, [0.5, -1.25], [[0.25, 0.0625], [0.0625, 2.0]])
    cov4 = np.array(
        [
            [1.0, 0.5, 0.25, 0.125],
            [0.5, 2.0, -0.5, 0.0],
            [0.25, -0.5, 3.0, 0.75],
            [0.125, 0.0, 0.75, 4.0],
        ]
    )
    est4 = EstimateMsg(1234, [0.0, 3.140625, -2.5, 1024.0], cov4 / 16)
    cov4_64 = np.array(
        [
            [0.1, 1 / 3, 0.0, -2e-9],
            [1 / 3, 2.718281828459045, 1e-300, 0.0],
            [0.0, 1e-300, 6.02214076e23, -0.7],
            [-2e-9, 0.0, -0.7, 1.0000000000000002],
        ]
    )
    est4_64 = EstimateMsg(4294967295, [0.1, -1e-7, 3.141592653589793, 1e10], cov4_64)
    k, i, j = np.meshgrid(np.arange(3), np.arange(2), np.arange(4), indexing="ij")
    pol3 = PolicyMsg(100, k - i + 0.25 * j, -0.5 * np.arange(3)[:, None] + np.arange(2)[None, :])
    pol3_64 = PolicyMsg(100, 0.1 * (k - i) + j / 3, 0.1 * np.arange(6).reshape(3, 2))
    k, i, j = np.meshgrid(np.arange(103), np.arange(2), np.arange(4), indexing="ij")
    long_F = ((k * 8 + i * 4 + j) % 97 - 48) / 8.0
    long_r = (np.arange(206).reshape(103, 2) % 13 - 6) / 4.0
    pol103 = PolicyMsg(1900, long_F, long_r)
    segment = PolicyMsg(250, k[:2] - i[:2] + 0.5 * j[:2], long_r[:2], origin=200)
    return [
        ("estimate_nx2_f32", est2, 0, "float32"),
        ("estimate_nx4_f32", est4, 1, "float32"),
        ("estimate_nx4_f64", est4_64, 65535, "float64"),
        ("policy_nx4_nu2_m3_f32", pol3, 0, "float32"),
        ("policy_nx4_nu2_m3_f64", pol3_64, 513, "float64"),
        ("policy_nx4_nu2_m103_f32", pol103, 2, "float32"),
        ("policy_segment_nx4_nu2_m2_f32", segment, 3, "float32"),
        ("ack_estimate_seq1", AckMsg(MsgType.ESTIMATE, 1), 1, "float32"),
        ("ack_policy_seq65535", AckMsg(MsgType.POLICY, 65535), 65535, "float32"),
        (
            "receipt_estimate_seq7",
            ReceiptMsg(MsgType.ESTIMATE, 1234, 1236, ReceiptStatus.ADOPTED, 0xDEADBEEF),
            7,
            "float32",
        ),
        (
            "receipt_policy_cover40_seq9",
            ReceiptMsg(MsgType.POLICY, 260, 260, ReceiptStatus.ADOPTED, 200, cover=40),
            9,
            "float32",
        ),
        (
            "receipt_policy_late_seq65534",
            ReceiptMsg(MsgType.POLICY, 300, 305, ReceiptStatus.LATE, 0),
            65534,
            "float32",
        ),
    ]


def _hex_lines(data: bytes) -> str:
    return "".join(data[i : i + 32].hex() + "\n" for i in range(0, len(data), 32))


def _frame_line(can_id: int, data: bytes, fd: bool) -> str:
    return f"{can_id:03X}#" + ("#1" if fd else "") + data.hex().upper()


def _exchange(msg_type: MsgType, payload: bytes, seq: int, fd: bool) -> list[str]:
    """Every frame on the bus for one message: data, flow control, ack."""
    profile = IsoTpProfile(fd=fd)
    data_frames = profile.segment(payload)
    lines = [_frame_line(_DATA_ID[msg_type], data_frames[0], fd)]
    if len(data_frames) > 1:  # multi-frame: the receiver answers the first frame
        lines.append(_frame_line(_FC_ID[msg_type], profile.flow_control(), fd))
        lines += [_frame_line(_DATA_ID[msg_type], f, fd) for f in data_frames[1:]]
    acked = _ACK_OF[msg_type]
    ack = Codec().encode(AckMsg(acked, seq))
    lines.append(_frame_line(_ACK_ID[acked], ack, fd))
    return lines


def _fields(msg: Message) -> dict[str, object]:
    if isinstance(msg, EstimateMsg):
        iu = np.triu_indices(msg.nx)
        return {
            "step": msg.step,
            "nx": msg.nx,
            "mean": msg.mean.tolist(),
            "cov": msg.cov.tolist(),
            "cov_upper": msg.cov[iu].tolist(),
        }
    if isinstance(msg, PolicyMsg):
        return {
            "k0": msg.k0,
            "horizon": msg.horizon,
            "nx": msg.nx,
            "nu": msg.nu,
            "F": msg.F.tolist(),
            "r": msg.r.tolist(),
            "origin": msg.origin,
        }
    if isinstance(msg, ReceiptMsg):
        return {
            "acked_type": msg.acked.name,
            "step": msg.step,
            "at": msg.at,
            "status": msg.status.name,
            "ref": msg.ref,
            "cover": msg.cover,
        }
    return {"acked_type": msg.acked.name, "acked_seq": msg.seq}


def generate(out: Path) -> list[Path]:
    """Write every vector file into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    index = []
    for name, msg, seq, fmt in _vectors():
        codec = Codec(fmt)  # type: ignore[arg-type]
        data, decoded = codec.roundtrip(msg, seq)
        assert decoded == msg, f"{name}: values are not exact in {fmt}"
        (out / f"{name}.hex").write_text(_hex_lines(data))
        written.append(out / f"{name}.hex")
        entry: dict[str, object] = {
            "name": name,
            "file": f"{name}.hex",
            "msg_type": codec.unpack(data).msg_type.name,
            "msg_type_code": data[1],
            "version": PROTOCOL_VERSION,
            "seq": seq,
            "size": len(data),
            "crc32": f"{crc32(data[:-4]):08x}",
        }
        if isinstance(msg, AckMsg):
            frame = {
                "classic": [
                    _frame_line(
                        ids.EST_ACK if msg.acked == MsgType.ESTIMATE else ids.CTRL_ACK, data, False
                    )
                ],
                "fd": [
                    _frame_line(
                        ids.EST_ACK if msg.acked == MsgType.ESTIMATE else ids.CTRL_ACK, data, True
                    )
                ],
            }
        else:
            msg_type = codec.unpack(data).msg_type
            if not isinstance(msg, ReceiptMsg):
                entry["float_format"] = fmt
            frame = {
                "classic": _exchange(msg_type, data, seq, False),
                "fd": _exchange(msg_type, data, seq, True),
            }
        for bus, lines in frame.items():
            path = out / f"{name}.{bus}.frames"
            path.write_text("\n".join(lines) + "\n")
            written.append(path)
            entry[f"frames_{bus}"] = {"file": path.name, "count": len(lines)}
        entry["fields"] = _fields(msg)
        index.append(entry)
    index_path = out / "vectors.json"
    index_path.write_text(
        json.dumps({"protocol_version": PROTOCOL_VERSION, "vectors": index}, indent=1) + "\n"
    )
    written.append(index_path)
    written += _generate_compact(out)
    return written


def _compact_vectors() -> list[tuple[str, int, int, np.ndarray, np.ndarray, int, int, int]]:
    """(name, encoding id, k0, knots [N], knot values [N, S], nu, nx, seq), fixed forever."""
    # knots32: nx=2, nu=1 (S = 5), M=5, knots at 0, 2, 4; F, u_bar, x_bar per knot
    v32 = np.array(
        [
            [-1.5, 0.25, 0.5, 0.125, -0.75],
            [-2.0, 0.5, 0.375, 0.25, -0.5],
            [-8.0, 1.0, 0.0, 0.5, 0.0],
        ]
    )
    # knots16: nx=4, nu=2 (S = 14), M=41, 20 knots in two blocks, gaps 1..3
    gaps16 = [1, 2, 3, 2, 1, 3, 2, 2, 1, 3, 2, 2, 1, 3, 2, 2, 3, 2, 3]
    t16 = np.concatenate([[0], np.cumsum(gaps16)])
    n = np.arange(20)[:, None]
    s = np.arange(14)[None, :]
    v16 = np.sin(0.3 * n + 0.7 * s) * (1.0 + s) + 0.01 * n * n
    v16[:, 0] = np.where(n[:, 0] % 2, 65535.0, 0.0) / 100.0  # deltas wrap around 2^16
    # knots8z: nx=4, nu=2, M=200, 5 knots; the gains grow tenfold towards the end
    t8 = np.array([0, 80, 150, 190, 199])
    v8 = np.cos(0.5 * np.arange(5)[:, None] - 0.2 * s) * np.array([1, 2, 4, 10, 30.0])[:, None]
    return [
        ("policy_knots32_nx2_nu1_m5", 0x01, 1000, np.array([0, 2, 4]), v32, 1, 2, 5),
        ("policy_knots16_nx4_nu2_m41", 0x02, 1960, t16, v16, 2, 4, 6),
        ("policy_knots8z_nx4_nu2_m200", 0x83, 1800, t8, v8, 2, 4, 7),
    ]


def _generate_compact(out: Path) -> list[Path]:
    import struct
    import zlib

    written: list[Path] = []
    index = []
    for name, wire_id, k0, knots, values, nu, nx, seq in _compact_vectors():
        bits = {1: 32, 2: 16, 3: 8}[wire_id & 0x7F]
        body = policy_codec._pack_knots(values, knots, bits)
        if wire_id & 0x80:
            body = zlib.compress(body, 9)
        M = int(knots[-1]) + 1
        head = struct.pack(
            "<BBHBBBBII", PROTOCOL_VERSION, MsgType.POLICY, seq, 0, nx, nu, wire_id, k0, M
        )
        data = head + body
        data += struct.pack("<I", crc32(data))
        packet = Codec().unpack(data)
        msg = packet.msg
        assert isinstance(msg, PolicyMsg) and Codec().encode(msg, seq) == data
        (out / f"{name}.hex").write_text(_hex_lines(data))
        written.append(out / f"{name}.hex")
        raw = zlib.decompress(body) if wire_id & 0x80 else body
        decoded_values = _knot_values(raw, len(knots), nu * nx + nu + nx, bits)
        entry: dict[str, object] = {
            "name": name,
            "file": f"{name}.hex",
            "msg_type": "POLICY",
            "encoding": policy_codec.ENCODING_IDS[wire_id],
            "encoding_id": wire_id,
            "seq": seq,
            "size": len(data),
            "body_size_inflated": len(raw),
            "crc32": f"{crc32(data[:-4]):08x}",
        }
        for bus, fd in (("classic", False), ("fd", True)):
            lines = _exchange(MsgType.POLICY, data, seq, fd)
            path = out / f"{name}.{bus}.frames"
            path.write_text("\n".join(lines) + "\n")
            written.append(path)
            entry[f"frames_{bus}"] = {"file": path.name, "count": len(lines)}
        entry["fields"] = {
            "k0": k0,
            "horizon": M,
            "nx": nx,
            "nu": nu,
            "knots": knots.tolist(),
            "knot_values": decoded_values,
            "F": msg.F.tolist(),
            "r": msg.r.tolist(),
        }
        index.append(entry)
    path = out / "policy_encodings.json"
    path.write_text(
        json.dumps({"protocol_version": PROTOCOL_VERSION, "vectors": index}, indent=1) + "\n"
    )
    written.append(path)
    return written


def _knot_values(raw: bytes, N: int, S: int, bits: int) -> list[list[float]]:
    """v[s][n] of a knots body, per PROTOCOL.md 18.2 (as the JSON documents them)."""
    off = 4 + 2 * (N - 1)
    if bits == 32:
        v = np.frombuffer(raw, "<f4", S * N, off).astype(float).reshape(S, N)
        return v.tolist()
    nb = -(-N // 16)
    sc = np.frombuffer(raw, "<f4", 2 * S * nb, off).astype(float).reshape(S, nb, 2)
    d = np.frombuffer(raw, "<u2" if bits == 16 else "u1", S * N, off + 8 * S * nb)
    q = np.cumsum(d.astype(np.int64).reshape(S, N), axis=1) % (1 << bits)
    b = np.arange(N) // 16
    return (sc[:, b, 0] + sc[:, b, 1] * q).tolist()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    parser.add_argument(
        "--check", action="store_true", help="compare with --out instead of writing"
    )
    args = parser.parse_args(argv)
    if not args.check:
        for path in generate(args.out):
            print(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        fresh = generate(Path(tmp))
        stale = [
            p.name
            for p in fresh
            if not (args.out / p.name).is_file()
            or (args.out / p.name).read_bytes() != p.read_bytes()
        ]
    if stale:
        print("differ from the generator:", ", ".join(stale))
        return 1
    print(f"{len(fresh)} files match")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
