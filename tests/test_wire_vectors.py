"""Golden vectors and the DBC: what a robot-side implementation is checked against.

Each vector decodes to its documented values, the codec reproduces it byte for
byte, the generator reproduces every file, its frames reassemble to it, and
the shipped DBC decodes its frames.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import re
from pathlib import Path
from types import ModuleType
from typing import Any

import cantools
import numpy as np
import pytest

from evtele.transport import ids
from evtele.transport.segmentation import Reassembler
from evtele.wire import (
    AckMsg,
    Codec,
    EstimateMsg,
    MsgType,
    PolicyMsg,
    ReceiptMsg,
    ReceiptStatus,
    crc32,
)

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "interfaces" / "test_vectors"
INDEX = json.loads((VECTORS / "vectors.json").read_text())["vectors"]
_FRAME = re.compile(r"^([0-9A-F]{3})#(#1)?([0-9A-F]*)$")


def _hex(name: str) -> bytes:
    return bytes.fromhex("".join((VECTORS / name).read_text().split()))


def _frames(name: str) -> list[tuple[int, bool, bytes]]:
    out = []
    for line in (VECTORS / name).read_text().splitlines():
        m = _FRAME.match(line)
        assert m, line
        out.append((int(m.group(1), 16), m.group(2) is not None, bytes.fromhex(m.group(3))))
    return out


def _expected(entry: dict[str, Any]) -> EstimateMsg | PolicyMsg | AckMsg | ReceiptMsg:
    f = entry["fields"]
    if entry["msg_type"] == "ESTIMATE":
        return EstimateMsg(f["step"], f["mean"], f["cov"])
    if entry["msg_type"] == "POLICY":
        return PolicyMsg(f["k0"], f["F"], f["r"], f.get("origin"))
    if entry["msg_type"].startswith("RECEIPT"):
        status = ReceiptStatus[f["status"]]
        acked = MsgType[f["acked_type"]]
        return ReceiptMsg(acked, f["step"], f["at"], status, f["ref"], f.get("cover", 0))
    return AckMsg(MsgType[f["acked_type"]], f["acked_seq"])


# ISO-TP data identifiers, and the link-layer ack each message is answered with
_DATA_IDS = (ids.EST_DATA, ids.CTRL_DATA, ids.EST_RCPT, ids.CTRL_RCPT)
_FC_IDS = (ids.EST_FC, ids.CTRL_FC, ids.EST_RCPT_FC, ids.CTRL_RCPT_FC)
_ACKED_AS = {
    "ESTIMATE": MsgType.ESTIMATE,
    "POLICY": MsgType.POLICY,
    "RECEIPT_ESTIMATE": MsgType.POLICY,  # sent by the operator, acked on its channel
    "RECEIPT_POLICY": MsgType.ESTIMATE,
}


@functools.cache
def _load_dbc() -> cantools.database.Database:
    # cached in the module: loading takes about a second, and mutmut's workers each run
    # pytest again in a process forked from one that has loaded it
    return cantools.database.load_file(ROOT / "interfaces" / "evtele.dbc")  # strict


@pytest.fixture(scope="module")
def dbc() -> cantools.database.Database:
    return _load_dbc()


def _load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "gen_test_vectors", ROOT / "tools" / "gen_test_vectors.py"
    )
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_message_type_has_vectors() -> None:
    types = {e["msg_type"] for e in INDEX}
    assert types == {
        "ESTIMATE",
        "POLICY",
        "ACK_ESTIMATE",
        "ACK_POLICY",
        "RECEIPT_ESTIMATE",
        "RECEIPT_POLICY",
    }
    assert {e.get("float_format") for e in INDEX} >= {"float32", "float64"}
    assert any(e["size"] > 4095 for e in INDEX)  # exercises the ISO-TP escape


@pytest.mark.parametrize("entry", INDEX, ids=[e["name"] for e in INDEX])
def test_vector_decodes_to_documented_values_and_reencodes(entry: dict[str, Any]) -> None:
    data = _hex(entry["file"])
    assert len(data) == entry["size"]
    assert f"{crc32(data[:-4]):08x}" == entry["crc32"]
    packet = Codec().unpack(data)
    assert packet.seq == entry["seq"] and packet.msg_type.name == entry["msg_type"]
    assert packet.float_format == entry.get("float_format")
    expected = _expected(entry)
    assert packet.msg == expected
    if isinstance(expected, EstimateMsg):
        iu = np.triu_indices(expected.nx)
        assert packet.msg.cov[iu].tolist() == entry["fields"]["cov_upper"]  # type: ignore[union-attr]
    codec = Codec(entry.get("float_format", "float32"))
    assert codec.encode(expected, entry["seq"]) == data


@pytest.mark.parametrize("entry", INDEX, ids=[e["name"] for e in INDEX])
@pytest.mark.parametrize("bus", ["classic", "fd"])
def test_vector_frames_reassemble_and_decode_with_the_dbc(
    entry: dict[str, Any], bus: str, dbc: cantools.database.Database
) -> None:
    frames = _frames(entry[f"frames_{bus}"]["file"])
    assert len(frames) == entry[f"frames_{bus}"]["count"]
    assert all(fd == (bus == "fd") for _, fd, _ in frames)
    assert all(len(d) == 8 for _, _, d in frames) or bus == "fd"
    data = _hex(entry["file"])
    assembler = Reassembler()
    payloads = [assembler.feed(d) for can_id, _, d in frames if can_id in _DATA_IDS]
    if entry["msg_type"] in _ACKED_AS:
        assert [p for p in payloads if p is not None] == [data]
        assert not assembler.errors
        ack = frames[-1]
        assert Codec().decode(ack[2]) == AckMsg(_ACKED_AS[entry["msg_type"]], entry["seq"])
    else:
        assert frames[0][2] == data
    for can_id, _, d in frames:
        signals = dbc.get_message_by_frame_id(can_id).decode(d, allow_excess=bus == "fd")
        if can_id in (ids.EST_ACK, ids.CTRL_ACK):
            assert signals["AckedSeq"] == Codec().unpack(d).seq and signals["Version"] == 2
        elif can_id in _FC_IDS:
            assert str(signals["FlowStatus"]) == "ContinueToSend" and signals["BlockSize"] == 0
    first = dbc.get_message_by_frame_id(frames[0][0]).decode(frames[0][2], allow_excess=True)
    if entry["msg_type"].startswith("RECEIPT"):
        kind = str(first["PciType"])
        if kind == "SingleFrame":
            assert first["SfDlFd"] == entry["size"] and first["SfSeq"] == entry["seq"]
        else:
            assert first["FfDl"] == entry["size"] and str(first["FfMsgType"]) == entry["msg_type"]
    if entry["msg_type"] in ("ESTIMATE", "POLICY"):
        kind = str(first["PciType"])
        if kind == "SingleFrame":
            assert first["SfDlFd"] == entry["size"] and first["SfSeq"] == entry["seq"]
        elif entry["size"] > 4095:
            assert (
                first["FfDlEscape"] == entry["size"]
                and str(first["FfxMsgType"]) == entry["msg_type"]
            )
        else:
            assert first["FfDl"] == entry["size"] and first["FfSeq"] == entry["seq"]
            assert (
                str(first["FfMsgType"]) == entry["msg_type"]
                and first["FfNx"] == entry["fields"]["nx"]
            )


def test_generator_reproduces_the_committed_files(tmp_path: Path) -> None:
    written = _load_generator().generate(tmp_path)
    committed = sorted(p.name for p in VECTORS.iterdir())
    assert sorted(p.name for p in written) == committed
    for path in written:
        assert path.read_bytes() == (VECTORS / path.name).read_bytes(), path.name


def test_dbc_identifiers_and_senders_match_the_code(dbc: cantools.database.Database) -> None:
    by_id = {m.frame_id: m for m in dbc.messages}
    expected = {
        ids.EST_DATA: ("EST_DATA", "ROBOT"),
        ids.EST_FC: ("EST_FC", "OPERATOR"),
        ids.EST_ACK: ("EST_ACK", "OPERATOR"),
        ids.CTRL_DATA: ("CTRL_DATA", "OPERATOR"),
        ids.CTRL_FC: ("CTRL_FC", "ROBOT"),
        ids.CTRL_ACK: ("CTRL_ACK", "ROBOT"),
        ids.EST_RCPT: ("EST_RCPT", "OPERATOR"),
        ids.EST_RCPT_FC: ("EST_RCPT_FC", "ROBOT"),
        ids.CTRL_RCPT: ("CTRL_RCPT", "ROBOT"),
        ids.CTRL_RCPT_FC: ("CTRL_RCPT_FC", "OPERATOR"),
    }
    assert set(by_id) == set(expected) == set(ids.PROTOCOL_IDS)
    for frame_id, (name, sender) in expected.items():
        assert (by_id[frame_id].name, by_id[frame_id].senders, by_id[frame_id].length) == (
            name,
            [sender],
            8,
        )


def test_protocol_md_annotated_example_is_the_vector() -> None:
    """The byte-by-byte example of PROTOCOL.md section 4 is estimate_nx2_f32.hex."""
    text = (ROOT / "interfaces" / "PROTOCOL.md").read_text()
    block = text.split("Annotated (vector `estimate_nx2_f32`")[1].split("```")[1]
    hex_bytes = "".join(
        re.match(r"((?:[0-9a-f]{2} )+)", line.strip() + " ").group(1)  # type: ignore[union-attr]
        for line in block.strip().splitlines()
    )
    assert bytes.fromhex(hex_bytes) == _hex("estimate_nx2_f32.hex")
    frames_block = text.split("Frames of the exchange for `estimate_nx2_f32` on classic CAN")[
        1
    ].split("```")[1]
    lines = [line.split()[0] for line in frames_block.strip().splitlines()]
    assert lines == (VECTORS / "estimate_nx2_f32.classic.frames").read_text().split()
