"""The suite every transport passes: memory, CAN (classic) and CAN FD on the virtual bus.

The contract (docs/CONTRACTS.md): ``send`` returns the message exactly as the
peer decodes it, ``receive`` drains what arrived, ``sync`` is the lockstep
barrier, ``stats`` has the summary.json keys. Message sizes include the
acceptance sizes: the arm (nx=4, nu=2, M=2000) and the UR5 (nx=12, nu=6, M=300).
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import numpy as np
import pytest

from evtele.errors import TransportError
from evtele.transport import Transport, available_transports, create_transport
from evtele.wire import Codec, EstimateMsg, PolicyMsg

TRANSPORTS = {
    "memory": ("memory", {}),
    "can": ("can", {}),
    "can-fd": ("can", {"fd": True}),
}
STATS_KEYS = {
    "frames_est",
    "frames_ctrl",
    "bus_time_est_s",
    "bus_time_ctrl_s",
    "bus_load",
    "rejected",
}


def test_every_registered_transport_is_in_the_suite() -> None:
    assert sorted({name for name, _ in TRANSPORTS.values()}) == available_transports()


def _make(kind: str, **extra: object) -> Transport:
    name, options = TRANSPORTS[kind]
    return create_transport(name, **{**options, **extra})


@pytest.fixture(params=list(TRANSPORTS))
def link(request: pytest.FixtureRequest) -> Iterator[Transport]:
    transport = _make(request.param)
    yield transport
    transport.close()


def _estimate(rng: np.random.Generator, nx: int, step: int = 0) -> EstimateMsg:
    a = rng.normal(size=(nx, nx))
    return EstimateMsg(step, rng.normal(size=nx), a @ a.T + np.eye(nx))


def _policy(rng: np.random.Generator, M: int, nu: int, nx: int, k0: int = 0) -> PolicyMsg:
    return PolicyMsg(k0, rng.normal(size=(M, nu, nx)), rng.normal(size=(M, nu)))


def test_send_returns_what_the_peer_decodes(link: Transport) -> None:
    rng = np.random.default_rng(1)
    robot, operator = link.endpoint("robot"), link.endpoint("operator")
    base = _estimate(rng, 4, step=12)
    est = EstimateMsg(12, base.mean, base.cov + np.triu(np.full((4, 4), 1e-9), 1))  # not symmetric
    sent = robot.send(est)
    link.sync(timeout_s=10)
    got = operator.receive()
    assert got == [sent] and sent != est  # rounded to float32 on the wire
    assert isinstance(sent, EstimateMsg) and np.array_equal(sent.cov, sent.cov.T)
    pol = _policy(rng, 30, 2, 4, k0=12)
    sent_pol = operator.send(pol)
    link.sync(timeout_s=10)
    assert robot.receive() == [sent_pol]
    assert robot.receive() == [] and operator.receive() == []


def test_messages_arrive_in_order_and_are_counted(link: Transport) -> None:
    rng = np.random.default_rng(2)
    robot, operator = link.endpoint("robot"), link.endpoint("operator")
    sent = [robot.send(_estimate(rng, 4, step=k)) for k in range(5)]
    link.sync(timeout_s=10)
    assert operator.receive() == sent
    stats = link.stats(episode_duration_s=2.0)
    assert STATS_KEYS <= set(stats) and stats["transport"] == link.name
    assert stats["messages_est"] == 5 and stats["messages_ctrl"] == 0
    assert stats["rejected"] == 0 and stats["rejected_by_reason"] == {}
    records = link.records
    assert [r.seq for r in records] == [0, 1, 2, 3, 4] and robot.last_sent == records[-1]
    assert all(r.payload_bytes == 72 for r in records)
    assert stats["frames_est"] == sum(r.frames for r in records)  # observed on CAN = modelled
    assert stats["bus_time_est_s"] == pytest.approx(sum(r.bus_time_s for r in records))
    assert stats["bus_load"] == pytest.approx(stats["bus_time_est_s"] / 2.0)
    assert link.stats()["bus_load"] is None
    json.loads(json.dumps(stats))  # goes into summary.json as it is


def test_sides_send_only_their_message_type(link: Transport) -> None:
    rng = np.random.default_rng(3)
    with pytest.raises(TransportError, match="robot endpoint sends EstimateMsg"):
        link.endpoint("robot").send(_policy(rng, 2, 1, 2))  # type: ignore[arg-type]
    with pytest.raises(TransportError, match="operator endpoint sends PolicyMsg"):
        link.endpoint("operator").send(_estimate(rng, 2))  # type: ignore[arg-type]
    with pytest.raises(TransportError, match="unknown side 'plant'"):
        link.endpoint("plant")  # type: ignore[arg-type]
    assert link.endpoint("robot") is link.endpoint("robot")


def test_closed_transport_refuses_to_send(link: Transport) -> None:
    link.close()
    link.close()  # idempotent
    with pytest.raises(TransportError, match="closed"):
        link.endpoint("robot").send(_estimate(np.random.default_rng(4), 2))
    assert STATS_KEYS <= set(link.stats())


def test_oversized_message_is_refused_by_the_sender() -> None:
    with create_transport("memory", max_message_bytes=1000) as link:
        with pytest.raises(TransportError, match="exceeds max_message_bytes=1000"):
            link.endpoint("operator").send(_policy(np.random.default_rng(5), 100, 2, 4))


SIZES = {"arm": (2000, 2, 4), "ur5": (300, 6, 12)}


@pytest.mark.parametrize("fmt", ["float32", "float64"])
@pytest.mark.parametrize("kind", list(TRANSPORTS))
def test_arm_and_ur5_sizes(kind: str, fmt: str) -> None:
    """Acceptance: the largest messages of the paper's arm and of a UR5 get through whole."""
    rng = np.random.default_rng(6)
    with _make(kind, float_format=fmt) as link:
        robot, operator = link.endpoint("robot"), link.endpoint("operator")
        for name, (M, nu, nx) in SIZES.items():
            est_sent = robot.send(_estimate(rng, nx, step=3))
            pol = _policy(rng, M, nu, nx, k0=3)
            pol_sent = operator.send(pol)
            link.sync(timeout_s=60)
            assert operator.receive() == [est_sent], name
            assert robot.receive() == [pol_sent], name
            assert link.records[-1].payload_bytes == Codec(fmt).encoded_size(pol_sent)  # type: ignore[arg-type]
            # send() returns the message as the receiver decodes it: float64 carries the
            # policy exactly, float32 rounds it (to float32 precision, no worse)
            assert (pol_sent == pol) is (fmt == "float64"), name
            np.testing.assert_allclose(pol_sent.F, pol.F, rtol=1e-6, atol=1e-30)
        stats = link.stats()
        assert stats["rejected"] == 0
        assert stats["frames_ctrl"] == sum(r.frames for r in link.records if r.kind == "ctrl")


@pytest.mark.parametrize("kind", list(TRANSPORTS))
def test_without_acks(kind: str) -> None:
    rng = np.random.default_rng(7)
    with _make(kind, acks=False) as link:
        assert not link.acks
        sent = link.endpoint("robot").send(_estimate(rng, 4))
        link.sync(timeout_s=10)
        assert link.endpoint("operator").receive() == [sent]
        no_ack = link.link_model.cost(72)
        assert link.stats()["frames_est"] == no_ack.frames == link.records[0].frames
        assert link.stats()["rejected"] == 0
