"""Decisions of the nodes, triggers, divergences, wire and transports, asserted directly.

Written against the mutants that `make mutation` found surviving (docs/MUTATION.md):
each test pins what the code decides, not a property that holds by construction.
"""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from evtele.divergence import MahalanobisDivergence, ReversedKLDivergence, kl_gaussian
from evtele.errors import ConfigError, EvteleError
from evtele.estimation.belief import Gaussian
from evtele.transport.config import _bitrate_arg, guarantees_held, parse_bitrate
from evtele.transport.segmentation import Reassembler
from evtele.transport.timing import LinkModel, traffic_cost


# ------------------------------------------------------------ divergences
def test_a_non_pd_covariance_is_named_in_the_error():
    """Which covariance broke the divergence: the prediction's for KL and Mahalanobis,
    the estimate's for the reversed KL (its kernel takes them swapped)."""
    good, bad = np.eye(2), -np.eye(2)
    mu = np.zeros(2)
    with pytest.raises(EvteleError, match=r"^covariance S2 \(the prediction\) is not"):
        kl_gaussian(mu, good, mu, bad)
    with pytest.raises(EvteleError, match=r"^covariance S2 \(the prediction\) is not"):
        MahalanobisDivergence()(Gaussian(mu, good, 0), Gaussian(mu, bad, 0))
    with pytest.raises(EvteleError, match=r"^covariance S1 \(the estimate\) is not"):
        ReversedKLDivergence()(Gaussian(mu, bad, 0), Gaussian(mu, good, 0))


def test_mahalanobis_is_the_distance_under_the_prediction_covariance():
    d = MahalanobisDivergence()(
        Gaussian(np.array([3.0, 4.0]), 9.0 * np.eye(2), 0),  # S1 plays no part
        Gaussian(np.zeros(2), np.diag([1.0, 4.0]), 0),
    )
    assert d == pytest.approx(np.sqrt(3.0**2 / 1.0 + 4.0**2 / 4.0))


# ------------------------------------------------------------ transport config
@pytest.mark.parametrize(
    "text,bits",
    [
        ("500000", 500_000),
        ("500k", 500_000),
        (" 500K ", 500_000),
        ("2M", 2_000_000),
        ("1.5M", 1_500_000),
        ("125kbit/s", 125_000),
        ("250kbps", 250_000),
        ("1000bps", 1000),
    ],
)
def test_bit_rates_parse_with_their_suffixes(text, bits):
    assert parse_bitrate(text) == bits
    assert type(parse_bitrate(text)) is int


@pytest.mark.parametrize(
    "text,problem",
    [
        ("fast", "is not a number"),
        ("", "is not a number"),
        ("k", "is not a number"),
        ("0", "positive whole number"),
        ("-1k", "positive whole number"),
        ("0.5", "positive whole number"),
        ("1.0005k", "positive whole number"),
    ],
)
def test_bad_bit_rates_are_refused_with_the_reason(text, problem):
    with pytest.raises(ConfigError, match=problem) as err:
        parse_bitrate(text)
    assert repr(text) in str(err.value)
    with pytest.raises(argparse.ArgumentTypeError, match=problem):
        _bitrate_arg(text)


def test_the_bitrate_argument_is_the_parsed_number():
    assert _bitrate_arg("1M") == 1_000_000


_OK = {"fact1_ok": True, "fact2_ok": True}


@pytest.mark.parametrize(
    "summary,held",
    [
        (_OK, True),
        ({**_OK, "fact1_ok": False}, False),
        ({**_OK, "fact2_ok": False}, False),
        ({**_OK, "predictors_agree": False}, False),
        ({**_OK, "predictors_agree": True}, True),
        # Fact 1 at the settled steps, where reported, replaces Fact 1 at every step
        ({**_OK, "fact1_ok": False, "fact1_settled_ok": True}, True),
        ({**_OK, "fact1_settled_ok": False}, False),
        ({"fact1_ok": 1, "fact2_ok": 1}, True),
    ],
)
def test_guarantees_held_needs_both_facts_and_agreeing_predictors(summary, held):
    assert guarantees_held(summary) is held


# ------------------------------------------------------------ segmentation, timing
def test_the_reassembler_counts_each_broken_frame_under_its_reason():
    r = Reassembler()
    assert r.feed(b"") is None
    assert r.feed(b"") is None
    assert r.errors == {"isotp_bad_frame": 2}
    assert not r.busy


def test_traffic_cost_counts_messages_bytes_frames_and_bus_time():
    m = LinkModel()
    c8, c100, c3 = m.cost(8), m.cost(100), m.cost(3)
    t = traffic_cost(m, [0, 8, 8, 100, -1], [3], 2.0)  # sizes <= 0: nothing sent
    assert (t.messages_est, t.messages_ctrl) == (3, 1)
    assert (t.payload_bytes_est, t.payload_bytes_ctrl) == (116, 3)
    assert (t.frames_est, t.frames_ctrl) == (2 * c8.frames + c100.frames, c3.frames)
    assert t.bus_time_est_s == pytest.approx(2 * c8.bus_time_s + c100.bus_time_s)
    assert t.bus_time_ctrl_s == pytest.approx(c3.bus_time_s)
    assert t.bus_load == pytest.approx((t.bus_time_est_s + t.bus_time_ctrl_s) / 2.0)
    assert t.longest_message_s == c100.bus_time_s
    empty = traffic_cost(m, [], [0], 1.0)
    assert (empty.messages_est, empty.frames_ctrl, empty.longest_message_s) == (0, 0, 0.0)


# ------------------------------------------------------------ the operator's compact policies
def test_the_operator_sends_adopts_and_costs_the_compact_policy_it_chose():
    """With a compact encoding (the default, auto) the operator sends the message its
    selector chose, adopts that message's decoded policy, and J_new is the cost of the
    decoded policy, not of the one it designed (eq. 17 compares what the robot runs)."""
    from evtele.nodes.convert import policy_from_wire, policy_msg
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import build_setup
    from evtele.sim.task import load_task
    from evtele.wire import Codec, PolicyMsg

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    assert task.policy_encoding == "auto"
    op = build_setup(task.with_overrides(duration_s=1.0), 0).operator
    x0 = np.array(op.p_check.mean)
    st = op.step(0, (), decide=True)
    dec = st.decision
    assert dec is not None and dec.gamma and dec.bytes_sent > 0
    assert dec.encoding not in ("", "full")
    (msg,) = [m for m in st.outbox if isinstance(m, PolicyMsg)]
    assert op.encoded_size is not None and dec.bytes_sent == op.encoded_size(msg)
    full = policy_msg(op.controller.last_result.policy)
    assert len(Codec().encode(msg, 0)) < len(Codec().encode(full, 0))  # compact is smaller
    held = op.timeline.segment_at(0).policy
    sent = policy_from_wire(msg, op.u_min, op.u_max)
    np.testing.assert_array_equal(held.F, sent.F)
    np.testing.assert_array_equal(held.r, sent.r)
    J_sent = float(op.controller.cost_of(sent, 0, x0))
    assert dec.J_new == pytest.approx(J_sent, rel=1e-12)
    assert dec.J_exec == pytest.approx(J_sent, rel=1e-12)
    designed = op.controller.cost_of(op.controller.last_result.policy, 0, x0)
    assert dec.J_new != designed  # the compact form is not the designed policy
    # a whole policy, not a segment; encoded around the nominal states it was designed on
    from evtele import policy_codec

    assert op.segment_steps == 0 and msg.origin is None and msg.k0 == 0
    xs = np.asarray(op.controller.last_result.xs)[: full.horizon]
    enc = policy_codec.make_encoding(dec.encoding)  # the preset, with its knot tolerance
    assert msg.body == enc.encode_body(full.F, full.r, xs, "float32")
    assert msg.body != enc.encode_body(full.F, full.r, None, "float32")


def test_the_reversed_kl_is_the_kl_with_the_beliefs_swapped():
    p1 = Gaussian(np.array([0.3, -0.1]), np.array([[2.0, 0.3], [0.3, 0.5]]), 0)
    p2 = Gaussian(np.array([-0.2, 0.4]), np.array([[1.0, -0.2], [-0.2, 0.8]]), 0)
    want = kl_gaussian(p2.mean, p2.cov, p1.mean, p1.cov)
    assert ReversedKLDivergence()(p1, p2) == pytest.approx(want, rel=1e-12)
    assert want != pytest.approx(kl_gaussian(p1.mean, p1.cov, p2.mean, p2.cov), rel=1e-3)
    # a closed form for one dimension: KL(N(a, s) || N(b, t))
    a, s, b, t = 0.5, 2.0, -1.0, 0.5
    closed = 0.5 * (s / t + (b - a) ** 2 / t - 1 - np.log(s / t))
    got = ReversedKLDivergence()(
        Gaussian(np.array([b]), np.array([[t]]), 0), Gaussian(np.array([a]), np.array([[s]]), 0)
    )
    assert got == pytest.approx(closed, rel=1e-12)


# ------------------------------------------------------------ the transport and link flags
def _flags(argv):
    from evtele.transport.config import add_link_arguments, add_transport_arguments

    parser = argparse.ArgumentParser()
    add_transport_arguments(parser)
    add_link_arguments(parser)
    for action in parser._actions:
        assert action.help and "XX" not in action.help  # every flag is explained
    return parser.parse_args(argv)


def test_transport_and_link_flags_default_to_the_task():
    ns = _flags([])
    assert (ns.transport, ns.can_fd, ns.bitrate, ns.data_bitrate) == (
        "memory",
        False,
        500_000,
        2_000_000,
    )
    assert (ns.can_interface, ns.can_channel, ns.float_format) == (None, None, "float32")
    for flag in ("link", "latency", "jitter", "loss", "burst_length", "link_seed", "segment_steps"):
        assert getattr(ns, flag) is None, flag


def test_transport_and_link_flags_parse_to_their_types():
    ns = _flags(
        "--transport can --can-fd --bitrate 1M --data-bitrate 5M --can-interface socketcan "
        "--can-channel vcan0 --float-format float64 --link timed --latency 0.002 --jitter 1e-3 "
        "--loss 0.1 --burst-length 3 --link-seed 7 --segment-steps 20".split()
    )
    assert (ns.transport, ns.can_fd, ns.bitrate, ns.data_bitrate) == ("can", True, 10**6, 5 * 10**6)
    assert (ns.can_interface, ns.can_channel, ns.float_format) == ("socketcan", "vcan0", "float64")
    assert (ns.link, ns.latency, ns.jitter, ns.loss) == ("timed", 0.002, 1e-3, 0.1)
    assert (ns.burst_length, ns.link_seed, ns.segment_steps) == (3.0, 7, 20)
    for bad in (["--link", "lossy"], ["--can-interface", "pcan"], ["--float-format", "f16"]):
        with pytest.raises(SystemExit):
            _flags(bad)


def test_link_flags_override_the_task_link_and_pick_the_model():
    from evtele.transport.config import link_from_args
    from evtele.transport.link import LinkSettings

    base = LinkSettings(kind="timed", latency_s=0.01, seed=3)
    assert link_from_args(_flags([]), base, "memory") is base
    assert link_from_args(_flags([]), None, "memory") is None
    got = link_from_args(_flags(["--loss", "0.2", "--link-seed", "5"]), base, "memory")
    assert got == LinkSettings(kind="timed", latency_s=0.01, loss=0.2, seed=5)
    # without a task link: a timing flag means the timed model, a seed alone does not
    assert link_from_args(_flags(["--latency", "0.001"]), None, "memory").kind == "timed"
    assert link_from_args(_flags(["--link-seed", "1"]), None, "memory").kind == "ideal"
    assert link_from_args(_flags(["--segment-steps", "4"]), None, "memory").kind == "ideal"
    assert link_from_args(_flags(["--link-seed", "1"]), None, "can").kind == "timed"
    with pytest.raises(ConfigError, match=r"^--loss: "):
        link_from_args(_flags(["--loss", "1.5"]), base, "memory")


# ------------------------------------------------------------ the robot's step 5-6
def test_the_robot_acts_with_the_policy_it_took_and_propagates_with_that_input():
    """act(k, inbox): takes the policy (and answers with a receipt), returns u_k of (19)
    and propagates its estimator with that u_k and its predictor with pi~(k, x_check)."""
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import build_setup
    from evtele.sim.task import load_task
    from evtele.wire import MsgType, PolicyMsg, ReceiptMsg, ReceiptStatus

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    rn = build_setup(task.with_overrides(duration_s=1.0), 0).robot
    k = rn.p_check.k
    F = np.zeros((3, 2, 4))
    F[:, 1, 2] = 2.0  # u_1 = 2 * qdot_1 + r_1
    r = np.tile([0.25, -0.5], (3, 1))
    x_check = np.array(rn.p_check.mean)
    hat0, check0 = rn.p_hat, rn.p_check
    u, out = rn.act(k, [PolicyMsg(k0=k, F=F, r=r)])
    want = np.array([0.25, -0.5 + 2.0 * x_check[2]])
    np.testing.assert_allclose(u, want)
    (rcpt,) = [m for m in out if isinstance(m, ReceiptMsg)]
    assert (rcpt.acked, rcpt.status, rcpt.at) == (MsgType.POLICY, ReceiptStatus.ADOPTED, k)
    assert rn.p_check.k == rn.p_hat.k == k + 1
    np.testing.assert_allclose(rn.p_hat.mean, rn.estimator.predict(hat0, want).mean)
    np.testing.assert_allclose(rn.p_check.mean, rn.predictor.predict(check0, want).mean)


# ------------------------------------------------------------ the triggers
def test_thresholds_are_floats_zero_included_and_the_bad_ones_are_named():
    from evtele.triggers import ControlTrigger, EstimationTrigger, check_threshold

    assert check_threshold(0, "d") == 0.0 and type(check_threshold(0, "d")) is float
    assert check_threshold(np.float32(0.25), "d") == 0.25
    assert check_threshold(np.inf, "d") == np.inf
    for bad in (-1e-12, -1.0, float("nan"), -np.inf):
        with pytest.raises(ConfigError, match=r"^my_delta=.* must be a number >= 0"):
            check_threshold(bad, "my_delta")
    for cls, name in ((EstimationTrigger, "delta_est"), (ControlTrigger, "delta_ctrl")):
        trigger = cls(np.int64(2))
        assert getattr(trigger, name) == 2.0 and type(getattr(trigger, name)) is float
        assert cls(0).decide  # zero is periodic, not refused
        with pytest.raises(ConfigError, match=rf"^{name}=-1 must be a number >= 0"):
            cls(-1)
        with pytest.raises(ConfigError, match=rf"^{name}=nan must be"):
            cls(float("nan"))


def test_the_estimation_trigger_sends_at_the_threshold_and_returns_the_divergence():
    from evtele.triggers import EstimationTrigger

    p_hat = Gaussian(np.array([0.5, 0.0]), np.eye(2), 0)
    p_pred = Gaussian(np.zeros(2), np.eye(2), 0)
    d = kl_gaussian(p_hat.mean, p_hat.cov, p_pred.mean, p_pred.cov)
    assert d == pytest.approx(0.125)
    assert EstimationTrigger(0.1).signal(p_hat, p_pred) == d
    assert EstimationTrigger(0.1).decide(p_hat, p_pred) == (True, d)
    assert EstimationTrigger(d).decide(p_hat, p_pred) == (True, d)  # eq. 12: >=
    assert EstimationTrigger(np.nextafter(d, 1.0)).decide(p_hat, p_pred) == (False, d)
    assert EstimationTrigger(0.0).decide(p_pred, p_pred) == (True, 0.0)  # periodic
    # the divergence is the trigger's own, in the paper's argument order
    rev = EstimationTrigger(0.0, divergence=ReversedKLDivergence())
    q = Gaussian(np.zeros(2), 2.0 * np.eye(2), 0)
    assert rev.signal(q, p_pred) == pytest.approx(
        kl_gaussian(p_pred.mean, p_pred.cov, q.mean, q.cov)
    )
    assert rev.signal(q, p_pred) != pytest.approx(
        kl_gaussian(q.mean, q.cov, p_pred.mean, p_pred.cov)
    )


def test_the_control_trigger_compares_the_absolute_cost_difference():
    from evtele.triggers import ControlTrigger

    assert ControlTrigger.signal(3.0, 1.0) == 2.0
    assert ControlTrigger.signal(1.0, 3.0) == 2.0
    assert ControlTrigger.signal(1.0, None) == np.inf
    assert ControlTrigger.signal(1.0, 0.0) == 1.0
    t = ControlTrigger(2.0)
    assert t.decide(3.0, 1.0) == (True, 2.0)  # eq. 16: >=
    assert t.decide(1.0, 3.0) == (True, 2.0)
    assert t.decide(2.5, 1.0) == (False, 1.5)
    assert t.decide(5.0, None) == (True, np.inf)  # the first decision always sends
    assert ControlTrigger(0.0).decide(1.0, 1.0) == (True, 0.0)


# ------------------------------------------------------------ ISO-TP single frames
def test_single_frames_classic_and_fd_escape_lengths_are_checked():
    r = Reassembler()
    assert r.feed(bytes([0x03, 1, 2, 3])) == b"\x01\x02\x03"  # the length fills the frame
    assert r.feed(bytes([0x02, 7, 8, 0xCC])) == b"\x07\x08"  # padding is dropped
    assert r.errors == {}
    assert r.feed(bytes([0x03, 1, 2])) is None  # one byte short
    assert r.errors == {"isotp_bad_frame": 1}
    # CAN FD escape: length 0 in the first nibble, the length in byte 1
    assert r.feed(bytes([0x00, 1, 9])) == b"\x09"
    assert r.feed(bytes([0x00, 3, 4, 5, 6])) == b"\x04\x05\x06"
    assert r.errors == {"isotp_bad_frame": 1}
    for bad in (bytes([0x00]), bytes([0x00, 0x00, 1]), bytes([0x00, 2, 9])):
        assert r.feed(bad) is None
    assert r.errors == {"isotp_bad_frame": 4}
    assert not r.busy


def test_a_single_frame_interrupts_a_half_received_message():
    from evtele.transport.segmentation import IsoTpProfile

    frames = IsoTpProfile(fd=False).segment(bytes(range(20)))
    assert len(frames) > 1
    r = Reassembler()
    assert r.feed(frames[0]) is None and r.busy
    assert r.feed(bytes([0x01, 0x42])) == b"\x42"
    assert r.errors == {"isotp_interrupted": 1} and not r.busy
    for f in frames[:-1]:
        assert r.feed(f) is None
    assert r.feed(frames[-1]) == bytes(range(20))


# ------------------------------------------------------------ link flags over a task
def test_with_link_flags_overrides_the_tasks_link_only_when_a_flag_is_given():
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.task import load_task
    from evtele.transport.config import link_from_args, with_link_flags

    task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
    assert with_link_flags(_flags([]), task) is task
    lossy = with_link_flags(_flags(["--loss", "0.25", "--link-seed", "4"]), task)
    assert lossy is not task and (lossy.link.loss, lossy.link.seed) == (0.25, 4)
    assert lossy.link.kind == "timed"
    assert lossy.duration_s == task.duration_s
    seeded = with_link_flags(_flags(["--link-seed", "4"]), task.with_overrides(link=None))
    assert (seeded.link.kind, seeded.link.seed) == ("ideal", 4)
    on_can = with_link_flags(_flags(["--link-seed", "4"]), task.with_overrides(link=None), "can")
    assert on_can.link.kind == "timed"
    with pytest.raises(ConfigError, match=r"^--latency, --loss: "):
        link_from_args(_flags(["--loss", "1.5", "--latency", "0.001"]), None, "memory")


def test_one_bit_per_second_is_a_bit_rate():
    assert parse_bitrate("1") == 1
    with pytest.raises(ConfigError):
        parse_bitrate("0")


# ------------------------------------------------------------ reading a CAN log
def test_a_can_log_is_read_in_bus_order_and_every_bad_frame_is_counted(tmp_path):
    import can

    from evtele.transport import ids
    from evtele.transport.canlog import read_can_log, read_can_log_entries
    from evtele.transport.segmentation import IsoTpProfile
    from evtele.wire import AckMsg, Codec, EstimateMsg, MsgType, ReceiptMsg

    codec = Codec()
    ack_est = codec.encode(AckMsg(MsgType.ESTIMATE, 5))
    broken = bytearray(ack_est)
    broken[3] ^= 0x01
    receipt = ReceiptMsg(MsgType.ESTIMATE, step=40, at=41, ref=7)
    rcpt_frames = IsoTpProfile(fd=False).segment(codec.encode(receipt, 300))
    estimate = EstimateMsg(3, np.arange(4.0), np.eye(4))
    est_frames = IsoTpProfile(fd=False).segment(codec.encode(estimate, 301))
    assert len(rcpt_frames) > 1 and len(est_frames) > 1
    frames = [
        (1.0, ids.EST_ACK, ack_est, False),
        (1.1, 0x7F0, b"\x01", False),  # no protocol identifier
        (1.2, ids.EST_ACK, ack_est, True),  # an extended identifier
        (1.3, ids.EST_FC, b"\x30\x00\x00", False),  # flow control: skipped, not counted
        (1.4, ids.EST_ACK, bytes(broken), False),
        (1.5, ids.EST_ACK, codec.encode(AckMsg(MsgType.POLICY, 6)), False),
        (1.6, ids.CTRL_ACK, codec.encode(AckMsg(MsgType.ESTIMATE, 7)), False),
        (1.7, ids.EST_ACK, bytes(broken), False),
        (1.8, 0x7F1, b"\x02", False),
        *[(2.0 + 0.01 * i, ids.EST_RCPT, f, False) for i, f in enumerate(rcpt_frames)],
        (2.5, ids.CTRL_ACK, codec.encode(AckMsg(MsgType.POLICY, 9)), False),
        (3.0, ids.EST_DATA, est_frames[0], False),  # the log ends inside a message
    ]
    path = tmp_path / "can.log"
    with can.io.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        for t, can_id, data, ext in frames:
            writer.on_message_received(
                can.Message(timestamp=t, arbitration_id=can_id, data=data, is_extended_id=ext)
            )
    got = read_can_log_entries(path)
    assert got.frames == len(frames)
    assert dict(got.rejected) == {
        "unknown_id": 3,
        "crc": 2,
        "wrong_type": 2,
        "isotp_truncated_at_end": 1,
    }
    assert [(e.can_id, e.seq) for e in got.entries] == [
        (ids.EST_ACK, 5),
        (ids.EST_RCPT, 300),
        (ids.CTRL_ACK, 9),
    ]
    t_rcpt = 2.0 + 0.01 * (len(rcpt_frames) - 1)  # when its last frame was seen
    assert [e.timestamp for e in got.entries] == pytest.approx([1.0, t_rcpt, 2.5])
    assert all(type(e.timestamp) is float for e in got.entries)
    assert got.entries[0].msg == AckMsg(MsgType.ESTIMATE, 5)
    assert got.entries[1].msg == receipt
    assert read_can_log(path) == []
    assert read_can_log(path, include_receipts=True) == [receipt]
    assert read_can_log(path, include_acks=True) == [
        AckMsg(MsgType.ESTIMATE, 5),
        AckMsg(MsgType.POLICY, 9),
    ]
    with pytest.raises(EvteleError, match="no CAN log at"):
        read_can_log_entries(tmp_path / "missing.log")


def test_a_one_byte_message_is_sent_and_costed():
    m = LinkModel()
    t = traffic_cost(m, [1], [1, 1], 1.0)
    assert (t.messages_est, t.messages_ctrl) == (1, 2)
    assert (t.frames_est, t.frames_ctrl) == (m.cost(1).frames, 2 * m.cost(1).frames)


# ------------------------------------------------------------ compact policies on the wire
def _compact(encoding, origin=None):
    from evtele.wire import PolicyMsg

    rng = np.random.default_rng(4)
    M, nu, nx = 12, 2, 3
    F, r, x_ref = rng.normal(size=(M, nu, nx)), rng.normal(size=(M, nu)), rng.normal(size=(M, nx))
    return PolicyMsg(7, F, r, origin=origin, encoding=encoding, x_ref=x_ref)


def _sealed(data):
    import zlib

    return data[:-4] + (zlib.crc32(data[:-4]) & 0xFFFFFFFF).to_bytes(4, "little")


def _reason_of(data):
    from evtele.wire import Codec, WireFormatError

    with pytest.raises(WireFormatError) as err:
        Codec().decode(data)
    return err.value.reason


@pytest.mark.parametrize("encoding", ["knots16", "knots32z"])
@pytest.mark.parametrize("origin", [None, 5], ids=["whole", "segment"])
def test_a_compact_policy_decodes_to_its_header_fields_and_keeps_its_body(encoding, origin):
    from evtele.wire import Codec, MsgType

    codec = Codec("float64")  # the float format of a compact body is its encoding's
    msg = _compact(encoding, origin)
    data = codec.encode(msg, 33)
    packet = codec.unpack(data)
    assert (packet.msg_type, packet.seq, packet.size) == (MsgType.POLICY, 33, len(data))
    assert packet.float_format == "float32"
    got = packet.msg
    assert (got.k0, got.origin, got.encoding, got.horizon, got.nu, got.nx) == (
        7,
        origin,
        encoding,
        12,
        2,
        3,
    )
    assert got.body == data[16 if origin is None else 20 : -4]
    assert codec.encode(got, 33) == data  # re-encodes to the same bytes, from its body
    assert codec.encoded_size(got) == codec.encoded_size(msg) == len(data)
    assert data[4] == (0 if origin is None else 2)  # flags: the segment bit only


def test_broken_compact_headers_are_refused_for_their_reason():
    import struct

    from evtele.wire import Codec, WireFormatError

    whole = Codec().encode(_compact("knots16"), 1)
    seg = Codec().encode(_compact("knots16", origin=5), 1)
    assert _reason_of(_sealed(whole[:4] + b"\x01" + whole[5:])) == "reserved"  # float64 flag
    assert _reason_of(_sealed(whole[:4] + b"\x03" + whole[5:])) == "reserved"
    assert _reason_of(_sealed(whole[:5] + b"\x00" + whole[6:])) == "dims"  # nx = 0
    assert _reason_of(_sealed(whole[:6] + b"\x00" + whole[7:])) == "dims"  # nu = 0
    for M in (0, (1 << 20) + 1):
        assert _reason_of(_sealed(whole[:12] + struct.pack("<I", M) + whole[16:])) == "dims"
    with pytest.raises(WireFormatError, match="shorter than a segment header") as err:
        Codec().decode(_sealed(seg[:16] + b"\x00\x00\x00\x00"))  # no room for the origin
    assert err.value.reason == "truncated"
    with pytest.raises(WireFormatError) as err:  # the header is whole, the body is empty
        Codec().decode(_sealed(seg[:20] + b"\x00\x00\x00\x00"))
    assert "segment header" not in str(err.value)


def test_can_fd_frame_bits_at_the_crc_boundary_and_with_extended_identifiers():
    from evtele.transport.timing import fd_frame_bits

    # no stuffing: arbitration 17 (36 extended) + 10 + IFS 3; data 5 + 8n + 4 + CRC + fixed stuff
    assert fd_frame_bits(16, stuffing="none") == (30, 5 + 128 + 4 + 17 + 6)
    assert fd_frame_bits(17, stuffing="none") == (30, 5 + 160 + 4 + 21 + 7)  # padded to 20
    assert fd_frame_bits(16, extended_id=True, stuffing="none") == (49, 5 + 128 + 4 + 17 + 6)
    assert fd_frame_bits(8, stuffing="none", ifs_bits=11) == (38, 5 + 64 + 4 + 17 + 6)


def test_first_and_consecutive_frames_are_checked_for_their_lengths():
    from evtele.transport.segmentation import IsoTpProfile

    def first(length, size=8):  # a classic first frame announcing ``length`` bytes
        return bytes([0x10 | (length >> 8), length & 0xFF]) + bytes(range(size - 2))

    r = Reassembler(max_size=100)
    assert r.feed(first(7)[:7]) is None  # shorter than 8
    assert r.feed(first(20, 9)) is None  # 9 bytes is no CAN FD length
    assert r.feed(first(6)) is None  # 6 bytes fit this frame: a single frame was due
    assert r.errors == {"isotp_bad_frame": 3} and not r.busy
    assert r.feed(first(7)) is None and r.busy  # 7 > 6: a real first frame
    assert r.feed(bytes([0x21, 6])) == bytes(range(6)) + b"\x06"
    assert r.feed(first(100)) is None and r.busy  # max_size itself is allowed
    r.feed(first(8))  # interrupts it
    assert r.errors == {"isotp_bad_frame": 3, "isotp_interrupted": 1}
    assert r.feed(first(101)) is None and not r.busy
    assert r.errors["isotp_too_long"] == 1
    # a consecutive frame shorter than the first one, with more to come: refused
    r = Reassembler()
    assert r.feed(first(20)) is None
    assert r.feed(bytes([0x21, 1, 2])) is None and not r.busy
    assert r.errors == {"isotp_bad_frame": 1}
    # the escape for lengths over 4095: 32 bits, big-endian
    big = bytes(range(256)) * 20
    frames = IsoTpProfile(fd=True).segment(big)
    assert frames[0][:2] == b"\x10\x00" and int.from_bytes(frames[0][2:6], "big") == len(big)
    r = Reassembler()
    out = [r.feed(f) for f in frames]
    assert out[-1] == big and out[:-1] == [None] * (len(frames) - 1) and not r.errors


def test_a_previewed_segment_keeps_its_origin_and_its_nominal_states():
    from evtele import policy_codec
    from evtele.wire import Codec

    codec = Codec()
    seg = _compact("knots16", origin=5)
    for name in ("full", "knots16"):
        got = codec.preview(seg, policy_codec.make_encoding(name))
        assert (got.k0, got.origin) == (7, 5)
        assert codec.decode(codec.encode(got, 9)) == got
    enc = policy_codec.make_encoding("knots16")
    assert codec.preview(seg, enc).body == enc.encode_body(seg.F, seg.r, seg.x_ref, "float32")
