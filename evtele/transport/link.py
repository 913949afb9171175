"""The link model: when (and whether) each message reaches the other node.

The simulator owns the clock; a :class:`Link` owns the decision of when a
message that a node sent is delivered, and the transport only moves the
bytes (through the same codec, on CAN through python-can and can-isotp).

- :class:`IdealLink` is the paper's link: everything sent in a phase of a
  step arrives before the next phase. It reproduces the lockstep episodes of
  protocol v1 bit for bit.
- :class:`TimedLink` is a discrete-event model of one shared CAN bus: every
  message becomes its ISO-TP frames (``interfaces/PROTOCOL.md``,
  "Segmentation"), flow control included; both directions compete frame by
  frame and the lower identifier wins arbitration; each frame occupies the
  bus for its time in the bit-timing model that the accounting uses
  (:mod:`evtele.transport.timing`). A message arrives ``latency`` plus a
  uniform draw from ``[0, jitter]`` after its last frame. Frames are lost
  independently (probability ``loss``) or in bursts (Gilbert-Elliott, mean
  burst length ``burst_length`` frames, the same average loss): a lost single
  or consecutive frame loses its message; a lost first frame or flow-control
  frame loses it after the sender's N_Bs timeout, during which that sender's
  ISO-TP channel is blocked. The draws come from the link's own generator
  (``seed``), so the plant's noise is the same whatever the link does.

Each node's step runs at a fixed offset within the step (``PHASES``): the
robot senses at ``k Ts``, the operator runs at ``k Ts + Ts/3``, the robot
acts at ``k Ts + 2 Ts/3``.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from evtele.errors import ConfigError
from evtele.transport import ids
from evtele.wire import (
    EstimateMsg,
    Message,
    PolicyMsg,
    ReceiptMsg,
)

__all__ = [
    "PHASES",
    "Link",
    "IdealLink",
    "TimedLink",
    "LinkSettings",
    "MessageLog",
    "make_link",
    "LINK_NAMES",
]

Side = Literal["robot", "operator"]
LINK_NAMES = ("ideal", "timed")
#: Offsets of the three phases of a step, in steps: robot sense, operator, robot act.
PHASES = (0.0, 1.0 / 3.0, 2.0 / 3.0)
_PEER: dict[str, Side] = {"robot": "operator", "operator": "robot"}


@dataclass(frozen=True)
class LinkSettings:
    """The ``[link]`` section of a task, or the ``--link ...`` flags."""

    kind: str = "ideal"
    latency_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    burst_length: float = 1.0
    seed: int = 0
    n_bs_s: float = 0.1  # ISO-TP N_Bs: how long a sender waits for flow control
    segment_steps: int | None = None  # policy segments; None: automatic, 0: whole policies

    def __post_init__(self) -> None:
        if self.kind not in LINK_NAMES:
            raise ConfigError(f"link {self.kind!r} is unknown; use one of {', '.join(LINK_NAMES)}")
        for name in ("latency_s", "jitter_s", "n_bs_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"link {name.removesuffix('_s')}={v!r} must be a time >= 0 s")
        if not (isinstance(self.loss, int | float) and 0.0 <= self.loss < 1.0):
            raise ConfigError(f"link loss={self.loss!r} must be a probability in [0, 1)")
        if not (isinstance(self.burst_length, int | float) and self.burst_length >= 1.0):
            raise ConfigError(
                f"link burst_length={self.burst_length!r} must be >= 1 frame (1: independent loss)"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"link seed={self.seed!r} must be an integer >= 0")
        seg = self.segment_steps
        if seg is not None and (isinstance(seg, bool) or not isinstance(seg, int) or seg < 0):
            raise ConfigError(
                f"link segment_steps={seg!r} must be an integer >= 0 (0: whole policies)"
            )
        if self.kind == "ideal" and (self.latency_s or self.jitter_s or self.loss):
            raise ConfigError(
                "an ideal link has no latency, jitter or loss; use --link timed with them"
            )


@dataclass
class MessageLog:
    """One row per message a node handed to the link."""

    side: list[str] = field(default_factory=list)
    kind: list[str] = field(default_factory=list)  # estimate | policy | receipt
    sent_s: list[float] = field(default_factory=list)
    delivered_s: list[float] = field(default_factory=list)  # nan if lost
    nbytes: list[int] = field(default_factory=list)
    frames: list[int] = field(default_factory=list)
    bus_time_s: list[float] = field(default_factory=list)

    def add(self, side: str, kind: str, sent_s: float, nbytes: int) -> int:
        self.side.append(side)
        self.kind.append(kind)
        self.sent_s.append(sent_s)
        self.delivered_s.append(math.nan)
        self.nbytes.append(nbytes)
        self.frames.append(0)
        self.bus_time_s.append(0.0)
        return len(self.side) - 1


def _kind(msg: Message) -> str:
    if isinstance(msg, EstimateMsg):
        return "estimate"
    if isinstance(msg, PolicyMsg):
        return "policy"
    if isinstance(msg, ReceiptMsg):
        return "receipt"
    return "other"


class Link(ABC):
    """Between the nodes and a transport; driven by the simulator's clock (seconds)."""

    name: str
    #: every message arrives before the next phase of its step, whatever its size:
    #: :meth:`lead_steps` is 0 for every message
    zero_lead: bool = False

    def __init__(self, transport: Any, ts_s: float) -> None:
        self.transport = transport
        self.ts_s = float(ts_s)
        self.log = MessageLog()
        self.physical_losses = 0  # delivered by the model, lost on the real bus

    def submit(self, side: Side, msgs: tuple[Message, ...] | list[Message], t_s: float) -> None:
        """``side`` hands ``msgs`` to the link at time ``t_s`` (non-decreasing)."""
        for msg in msgs:
            nbytes = self.transport.wire_size(msg)
            row = self.log.add(side, _kind(msg), t_s, nbytes)
            self._submit(side, msg, t_s, row)

    def collect(self, side: Side, t_s: float) -> list[Message]:
        """Every message for ``side`` delivered by time ``t_s``, in order of arrival."""
        self._advance(t_s)
        due = self._due(side, t_s)
        if due:
            ep = self.transport.endpoint(_PEER[side])
            for _, msg in due:
                ep.send(msg)
            self.transport.sync()
        got = self.transport.endpoint(side).receive()
        # those the model delivered and the real bus did not (e.g. a hostile frame)
        self.physical_losses += max(0, len(due) - len(got))
        return got

    def lead_s(self, side: Side, nbytes: int, t_s: float) -> float:
        """How long a ``nbytes`` message from ``side`` sent at ``t_s`` should take (no loss)."""
        return 0.0

    def frames_per_message(self, nbytes: int) -> int:
        """Frames of one message of ``nbytes`` (flow control included)."""
        groups, fc = self.transport.link_model.profile.frame_lengths(nbytes)
        return sum(count for _, count in groups) + fc

    def lead_steps(self, side: Side, nbytes: int, k: int, phase: int, deadline_phase: int) -> int:
        """Steps after ``k`` from which a message sent in ``phase`` of ``k`` is there by
        ``deadline_phase`` of that step."""
        t = (k + PHASES[phase]) * self.ts_s
        arrival = t + self.lead_s(side, nbytes, t)
        steps = math.ceil(arrival / self.ts_s - PHASES[deadline_phase] - 1e-9) - k
        return max(0, steps)

    @abstractmethod
    def _submit(self, side: Side, msg: Message, t_s: float, row: int) -> None: ...

    @abstractmethod
    def _advance(self, t_s: float) -> None: ...

    @abstractmethod
    def _due(self, side: Side, t_s: float) -> list[tuple[int, Message]]: ...

    def stats(self, duration_s: float) -> dict[str, Any]:
        """Latency, loss and bus figures for summary.json."""
        L = self.log
        out: dict[str, Any] = {"link": self.name}
        for kind, key in (("estimate", "est"), ("policy", "ctrl")):
            lat = [
                d - s
                for k, s, d in zip(L.kind, L.sent_s, L.delivered_s, strict=True)
                if k == kind and not math.isnan(d)
            ]
            out[f"latency_{key}_s_mean"] = float(np.mean(lat)) if lat else 0.0
            out[f"latency_{key}_s_max"] = float(np.max(lat)) if lat else 0.0
        ctrl_bus = [b for k, b in zip(L.kind, L.bus_time_s, strict=True) if k == "policy"]
        out["max_bus_time_ctrl_msg_s"] = float(max(ctrl_bus)) if ctrl_bus else 0.0
        lost = [math.isnan(d) for d in L.delivered_s]
        out["messages_lost"] = int(sum(lost)) + self.physical_losses
        out["messages_destroyed"] = int(self.physical_losses)  # by the bus, e.g. an attacker
        out["messages_lost_by_kind"] = {
            kind: int(sum(1 for k, x in zip(L.kind, lost, strict=True) if k == kind and x))
            for kind in ("estimate", "policy", "receipt")
        }
        out["frames_lost"] = int(getattr(self, "frames_lost", 0))
        out["link_bus_time_s"] = float(sum(L.bus_time_s))
        out["link_bus_load"] = float(sum(L.bus_time_s)) / duration_s if duration_s > 0 else 0.0
        return out


class IdealLink(Link):
    """Lockstep: a message sent in one phase is delivered before the next."""

    name = "ideal"
    zero_lead = True

    def __init__(self, transport: Any, ts_s: float) -> None:
        super().__init__(transport, ts_s)
        self._queue: dict[str, list[tuple[int, Message]]] = {"robot": [], "operator": []}

    def collect(self, side: Side, t_s: float) -> list[Message]:
        # Nothing queued for this side (most phases of most steps): the link delivers
        # nothing, so only what the transport itself holds comes back, as in Link.collect.
        if self._queue[side]:
            return super().collect(side, t_s)
        return self.transport.endpoint(side).receive()  # type: ignore[no-any-return]

    def _submit(self, side: Side, msg: Message, t_s: float, row: int) -> None:
        self.log.delivered_s[row] = t_s
        self._queue[_PEER[side]].append((row, msg))

    def _advance(self, t_s: float) -> None:
        return None

    def _due(self, side: Side, t_s: float) -> list[tuple[int, Message]]:
        due, self._queue[side] = self._queue[side], []
        return due


# ------------------------------------------------------------------ timed
_SF, _FF, _CF, _FC = "SF", "FF", "CF", "FC"


@dataclass
class _Transfer:
    row: int
    side: Side
    msg: Message
    frames: list[tuple[int, int, str]]  # (can id, data length, role)
    ready_s: float
    remaining_s: float = 0.0  # bus time of the frames not sent yet
    #: the sender's queue order: lowest first, equal ones first in, first out (bisect_right)
    priority: float = 0.0
    i: int = 0
    failed: bool = False
    timeout_after: bool = False  # the sender waits N_Bs after its last frame, then gives up


@dataclass
class _Channel:
    """One ISO-TP sender: a queue of messages, one transfer at a time."""

    queue: list[_Transfer] = field(default_factory=list)
    blocked_until_s: float = 0.0


#: (data id, flow-control id) of each sender channel, per side and message kind
_CHANNEL_IDS: dict[tuple[str, str], tuple[int, int]] = {
    ("robot", "estimate"): (ids.EST_DATA, ids.EST_FC),
    ("operator", "receipt"): (ids.EST_RCPT, ids.EST_RCPT_FC),
    ("operator", "policy"): (ids.CTRL_DATA, ids.CTRL_FC),
    ("robot", "receipt"): (ids.CTRL_RCPT, ids.CTRL_RCPT_FC),
}
_ACK_IDS = {"robot": ids.CTRL_ACK, "operator": ids.EST_ACK}  # link-layer ack, sent by the receiver


class TimedLink(Link):
    """A shared CAN bus in simulated time (see the module docstring)."""

    name = "timed"

    def __init__(self, transport: Any, ts_s: float, settings: LinkSettings) -> None:
        super().__init__(transport, ts_s)
        self.settings = settings
        model = transport.link_model
        self._timing = model.timing
        self._profile = model.profile
        self._acks = bool(model.acks)
        self._rng = np.random.default_rng(settings.seed)
        self._channels: dict[tuple[str, str], _Channel] = {k: _Channel() for k in _CHANNEL_IDS}
        self._bus_free_s = 0.0
        self._arrivals: dict[str, list[tuple[float, int, int, Message]]] = {
            "robot": [],
            "operator": [],
        }
        self._order = itertools.count()  # ties between arrivals: first delivered first
        self.frames_sent = 0
        self.frames_lost = 0
        self.coalesced = 0  # messages sent again while their copy still waited in the queue
        self._bad = False  # Gilbert-Elliott state
        p, L = settings.loss, settings.burst_length
        self._p_bg = 1.0 / L  # probability to leave the bad state after a frame
        self._p_gb = p / (L * (1.0 - p))  # ... to enter it (0.0 when p is 0)
        self._frame_time: dict[int, float] = {}
        self._message_time: dict[int, float] = {}
        self._acks_due: list[tuple[float, int]] = []  # (ready time, can id)

    def submit(self, side: Side, msgs: tuple[Message, ...] | list[Message], t_s: float) -> None:
        # A message sent again while its earlier copy still waits in the sender's queue is
        # not queued twice (a sender keeps one copy of each segment or receipt it owes): on
        # a lossy bus, resends would otherwise pile up behind N_Bs timeouts and starve the
        # segments the robot needs next.
        fresh = []
        for msg in msgs:
            kind = _kind(msg)
            ch = self._channels.get((side, kind))
            if (
                ch is not None
                and kind != "estimate"
                and any(tr.msg is msg and tr.i == 0 for tr in ch.queue)
            ):
                self.coalesced += 1
                continue
            fresh.append(msg)
        super().submit(side, fresh, t_s)

    # ------------------------------------------------------------ frames
    def frames_of(self, side: Side, kind: str, nbytes: int) -> list[tuple[int, int, str]]:
        """The frames of one message on the bus, flow control included, in order."""
        data_id, fc_id = _CHANNEL_IDS[(side, kind)]
        prof = self._profile
        if nbytes <= prof.sf_max:
            return [(data_id, prof.frame_length((1 if nbytes <= 7 else 2) + nbytes), _SF)]
        rest = nbytes - (prof.tx_dl - (2 if nbytes <= 0xFFF else 6))
        per_cf = prof.tx_dl - 1
        frames = [(data_id, prof.tx_dl, _FF), (fc_id, 8, _FC)]
        n_cf = 0
        while rest > 0:
            used = min(per_cf, rest)
            frames.append((data_id, prof.frame_length(1 + used), _CF))
            rest -= used
            n_cf += 1
            if prof.blocksize and n_cf % prof.blocksize == 0 and rest > 0:
                frames.append((fc_id, 8, _FC))
        return frames

    def _time_of(self, length: int) -> float:
        t = self._frame_time.get(length)
        if t is None:
            t = self._timing.frame_time_s(length)
            self._frame_time[length] = t
        return t

    def _lost(self) -> bool:
        s = self.settings
        if s.loss == 0.0:
            return False
        if s.burst_length <= 1.0:
            return bool(self._rng.random() < s.loss)
        # Gilbert-Elliott (simplified Gilbert): every frame in the bad state is lost
        if self._bad:
            self._bad = not (self._rng.random() < self._p_bg)
        else:
            self._bad = bool(self._rng.random() < self._p_gb)
        return self._bad

    # ------------------------------------------------------------ model
    def _submit(self, side: Side, msg: Message, t_s: float, row: int) -> None:
        kind = self.log.kind[row]
        if (side, kind) not in self._channels:
            raise ConfigError(f"the {side} node cannot send a {kind}")
        frames = self.frames_of(side, kind, self.log.nbytes[row])
        self.log.frames[row] = len(frames)
        total = sum(self._time_of(length) for _, length, _ in frames)
        tr = _Transfer(row, side, msg, frames, t_s, total)
        if isinstance(msg, PolicyMsg):
            # The operator's queue serves the steps the robot needs first: a segment sent
            # again overtakes segments for later steps. One whose steps are all past goes as
            # if it were needed now, after the segment in force: the operator's record (and
            # so its predictor) waits on its receipt.
            now = math.floor(t_s / self.ts_s + 1e-9)
            expired = msg.k0 + msg.horizon <= now
            tr.priority = (now + 0.5) if expired else float(msg.k0)
        q = self._channels[(side, kind)].queue
        lo = 1 if q and q[0].i > 0 else 0  # a transfer under way is not interrupted
        keys = [x.priority for x in q[lo:]]
        q.insert(lo + bisect.bisect_right(keys, tr.priority), tr)

    def _advance(self, t_s: float) -> None:
        """Run the bus until every frame that starts before ``t_s`` has been sent."""
        while True:
            now = self._bus_free_s
            best_id, best_tr, best_ack = None, None, -1
            earliest = math.inf
            for ch in self._channels.values():
                if not ch.queue:
                    continue
                tr = ch.queue[0]
                ready = max(tr.ready_s, ch.blocked_until_s)
                earliest = min(earliest, ready)
                can_id = tr.frames[tr.i][0]
                if ready <= now and (best_id is None or can_id < best_id):
                    best_id, best_tr = can_id, tr  # best_ack is read only for an ack
            for j, (ready, can_id) in enumerate(self._acks_due):
                earliest = min(earliest, ready)
                if ready <= now and (best_id is None or can_id < best_id):
                    best_id, best_tr, best_ack = can_id, None, j
            if best_id is None:
                if earliest >= t_s:
                    return
                self._bus_free_s = earliest
                continue
            if now >= t_s:
                return
            if best_tr is None:
                self._acks_due.pop(best_ack)
                self._put_frame(now, 8)
            else:
                self._frame(best_tr, now)

    def _put_frame(self, start_s: float, length: int) -> tuple[float, bool]:
        end = start_s + self._time_of(length)
        self._bus_free_s = end
        self.frames_sent += 1
        lost = self._lost()
        self.frames_lost += lost
        return end, lost

    def _frame(self, tr: _Transfer, start_s: float) -> None:
        _, length, role = tr.frames[tr.i]
        end, lost = self._put_frame(start_s, length)
        self.log.bus_time_s[tr.row] += end - start_s
        tr.remaining_s -= end - start_s
        if lost and not tr.failed:
            tr.failed = True
            if role == _CF:
                # the receiver gives up; the sender, unaware, sends the rest of the block and
                # then waits in vain for the next flow control (if the message has one)
                nxt = [j for j in range(tr.i + 1, len(tr.frames)) if tr.frames[j][2] == _FC]
                if nxt:
                    tr.frames = tr.frames[: nxt[0]]
                    tr.timeout_after = True
            else:
                # a lost SF loses the message; a lost FF or FC leaves the sender waiting N_Bs
                tr.frames = tr.frames[: tr.i + 1]
                tr.timeout_after = role != _SF
            tr.remaining_s = sum(self._time_of(n) for _, n, _ in tr.frames[tr.i + 1 :])
        tr.i += 1
        tr.ready_s = end
        if tr.i < len(tr.frames):
            return
        ch = self._channels[(tr.side, self.log.kind[tr.row])]
        ch.queue.pop(0)
        ch.blocked_until_s = end + (self.settings.n_bs_s if tr.timeout_after else 0.0)
        for nxt_tr in ch.queue:
            nxt_tr.ready_s = max(nxt_tr.ready_s, ch.blocked_until_s)
        if tr.failed:
            return
        s = self.settings
        jitter = float(self._rng.uniform(0.0, s.jitter_s)) if s.jitter_s > 0 else 0.0
        arrive = end + s.latency_s + jitter
        self.log.delivered_s[tr.row] = arrive
        peer = _PEER[tr.side]
        heapq.heappush(self._arrivals[peer], (arrive, next(self._order), tr.row, tr.msg))
        if self._acks:
            self._acks_due.append((end, _ACK_IDS[peer]))

    def _due(self, side: Side, t_s: float) -> list[tuple[int, Message]]:
        out: list[tuple[int, Message]] = []
        q = self._arrivals[side]
        while q and q[0][0] <= t_s:
            _, _, row, msg = heapq.heappop(q)
            out.append((row, msg))
        return out

    def lead_s(self, side: Side, nbytes: int, t_s: float) -> float:
        """Backlog of the side's data channel plus the message's own frames, with 25 %
        for other traffic that wins arbitration, plus latency and jitter."""
        kind = "policy" if side == "operator" else "estimate"
        ch = self._channels[(side, kind)]
        backlog = max(0.0, self._bus_free_s - t_s, ch.blocked_until_s - t_s)
        backlog += sum(tr.remaining_s for tr in ch.queue)
        s = self.settings
        return 1.25 * (backlog + self.message_time_s(nbytes)) + s.latency_s + s.jitter_s

    def message_time_s(self, nbytes: int) -> float:
        """Bus time of the frames of one ``nbytes`` message (flow control included)."""
        t = self._message_time.get(nbytes)
        if t is None:
            groups, fc = self._profile.frame_lengths(nbytes)
            t = sum(n * self._time_of(length) for length, n in groups) + fc * self._time_of(8)
            self._message_time[nbytes] = t
        return t

    def stats(self, duration_s: float) -> dict[str, Any]:
        out = super().stats(duration_s)
        out["frames_link"] = self.frames_sent
        out["messages_coalesced"] = self.coalesced
        return out


def make_link(settings: LinkSettings, transport: Any, ts_s: float) -> Link:
    """The link of ``settings`` over ``transport``."""
    if settings.kind == "ideal":
        return IdealLink(transport, ts_s)
    return TimedLink(transport, ts_s, settings)
