"""Authenticated, fresh messages: evtele's profile of AUTOSAR SecOC.

A *secured message* is the protocol's message (header, payload and CRC-32,
the "authentic PDU") followed by a truncated freshness value and a truncated
MAC::

    secured = inner || FV_low (u32, little-endian) || MAC (8 bytes)
    MAC     = AES-CMAC(K_dir, data_id (u16 LE) || inner || FV (u64 LE))[:8]

- ``K_dir`` is the AES-128 key of the sender's direction
  (:mod:`evtele.security.keys`); ``data_id`` names the message kind
  (:data:`DATA_IDS`), so that a genuine message of one kind cannot pass as
  another; ``FV`` is the full 64-bit freshness value.
- **Freshness**: each sender keeps one 64-bit counter per message kind,
  starting at 1, and protects every *transmission* (a retransmission too) with
  the next value. Only the low 32 bits travel. The receiver, whose last
  accepted value of that kind is ``L`` (0 at first), reconstructs the one
  ``FV`` with those low bits in ``[L + 1 - 2^31, L + 1 + 2^31)``.
- **Acceptance**: the MAC must match (else ``auth_failed``); then
  ``L < FV <= L + WINDOW`` (``WINDOW`` = 2^24). A valid MAC with ``FV <= L``
  is ``replayed`` when ``FV`` is one of the last :data:`HISTORY` values
  accepted (or ``L``), ``stale`` otherwise (a genuine message that was
  superseded before it arrived); ``FV > L + WINDOW`` is ``out_of_window``. A
  message shorter than the 12 bytes of the trailer plus one is ``malformed``.
  The MAC is checked before the freshness, so a forgery always counts as
  ``auth_failed`` and a copy of a genuine message as ``replayed``. A rejection
  changes nothing; an acceptance sets ``L = FV``.
- **Restarts** (:class:`FreshnessStore`): the sender persists a *reserved
  upper bound* ``U`` of its counter before it uses any value ``>= U``
  (``U = FV + RESERVE_BLOCK``, one atomic write per 65,536 messages) and
  restarts at ``U``, above every value it may have used; the receiver
  persists ``L`` atomically before it delivers a message. So neither a
  restarted sender nor a restarted receiver lets an old message through, and
  a message captured in an earlier run with the same key and state is
  ``replayed`` or ``stale`` in a later one. A sender that restarts skips at
  most ``RESERVE_BLOCK`` values, well inside ``WINDOW``.

Security level: 64-bit MAC (a forgery succeeds with probability 2^-64 per
try), 128-bit keys, a 64-bit counter that does not wrap in practice (the
sender refuses to go past 2^64 - 1).
"""

from __future__ import annotations

import contextlib
import fcntl
import hmac
import json
import os
import struct
import tempfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from evtele.errors import ConfigError, WireError
from evtele.security.keys import DirectionKeys

__all__ = [
    "MAC_BYTES",
    "FV_WIRE_BYTES",
    "TRAILER_BYTES",
    "WINDOW",
    "RESERVE_BLOCK",
    "HISTORY",
    "DATA_IDS",
    "KIND_OF_TYPE",
    "kind_of",
    "REJECT_REASONS",
    "MessageKind",
    "AuthError",
    "FreshnessStore",
    "SecOCEndpoint",
    "compute_mac",
    "reconstruct_fv",
]

MAC_BYTES = 8
FV_WIRE_BYTES = 4
TRAILER_BYTES = FV_WIRE_BYTES + MAC_BYTES
WINDOW = 1 << 24
RESERVE_BLOCK = 1 << 16
HISTORY = 64
FV_MAX = (1 << 64) - 1
_FV_WIRE_MOD = 1 << (8 * FV_WIRE_BYTES)
_HALF = _FV_WIRE_MOD >> 1

REJECT_REASONS = ("malformed", "auth_failed", "replayed", "stale", "out_of_window")

SIDES = ("robot", "operator")


@dataclass(frozen=True)
class MessageKind:
    """A kind of message: its data id in the MAC and the side that sends it."""

    name: str
    data_id: int
    sender: str  # "robot" or "operator"

    @property
    def direction(self) -> str:
        return "robot->operator" if self.sender == "robot" else "operator->robot"


def _kinds(*kinds: MessageKind) -> dict[str, MessageKind]:
    return {k.name: k for k in kinds}


#: The kinds of the protocol's messages. The data ids equal the CAN identifiers
#: the kinds travel on, which makes a trace easy to read; they are independent
#: of them.
DATA_IDS: dict[str, MessageKind] = _kinds(
    MessageKind("estimate", 0x0110, "robot"),
    MessageKind("ack_estimate", 0x0112, "operator"),
    MessageKind("receipt_estimate", 0x0113, "operator"),
    MessageKind("policy", 0x0120, "operator"),
    MessageKind("ack_policy", 0x0122, "robot"),
    MessageKind("receipt_policy", 0x0118, "robot"),
)
#: message type code (header byte 1 of the inner message) -> kind
KIND_OF_TYPE: dict[int, str] = {
    0x01: "estimate",
    0x02: "policy",
    0x03: "receipt_estimate",
    0x04: "receipt_policy",
    0x81: "ack_estimate",
    0x82: "ack_policy",
}


def kind_of(data: bytes) -> str | None:
    """The kind a secured message claims, from byte 1 of its inner message (``None``: none).

    Only a claim: the MAC over the kind's data id decides whether it is true.
    """
    return KIND_OF_TYPE.get(data[1]) if len(data) > TRAILER_BYTES + 1 else None


class AuthError(WireError):
    """A secured message was rejected; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def reconstruct_fv(fv_low: int, last: int) -> int:
    """The full freshness value with low bits ``fv_low`` nearest above ``last``.

    The one value ``FV`` with ``FV mod 2^32 = fv_low`` in
    ``[last + 1 - 2^31, last + 1 + 2^31)``; it may be <= 0 or > 2^64 - 1 near
    the ends of the range, which no genuine message has.
    """
    ref = last + 1
    fv = (ref & ~(_FV_WIRE_MOD - 1)) | fv_low
    if fv < ref - _HALF:
        fv += _FV_WIRE_MOD
    elif fv >= ref + _HALF:
        fv -= _FV_WIRE_MOD
    return fv


def compute_mac(key: bytes, data_id: int, inner: bytes, fv: int) -> bytes:
    """``AES-CMAC(key, data_id (u16 LE) || inner || FV (u64 LE))[:MAC_BYTES]``."""
    c = cmac.CMAC(algorithms.AES(key))
    c.update(struct.pack("<H", data_id))
    c.update(inner)
    c.update(struct.pack("<Q", fv))
    return c.finalize()[:MAC_BYTES]


# ------------------------------------------------------------------ freshness
class FreshnessStore:
    """The freshness state of one side, in memory or persisted in a JSON file.

    ``tx[kind]``: the next counter value to use and the reserved upper bound
    (persisted); ``rx[kind]``: the last accepted value (persisted). With a
    ``path``, the file is locked for the life of the store (two processes must
    never send with the same counters) and every change that matters across a
    restart is written atomically (temporary file, fsync, rename) before it
    takes effect (fsynced for the sender's bound, and for the receiver's last
    value with ``sync_rx``). Without one, the state lasts as long as the object.
    """

    def __init__(self, path: str | Path | None = None, *, sync_rx: bool = False) -> None:
        self.path = None if path is None else Path(path)
        self.sync_rx = bool(sync_rx)
        self._tx_next: dict[str, int] = {}
        self._tx_reserved: dict[str, int] = {}
        self._rx_last: dict[str, int] = {}
        self._lock_fd: int | None = None
        if self.path is not None:
            self._lock()
            self._load()

    def _lock(self) -> None:
        assert self.path is not None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(str(self.path) + ".lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            raise ConfigError(
                f"freshness state {str(self.path)!r} is in use by another process; "
                f"two senders must never share counters (give each its own state file)"
            ) from err
        self._lock_fd = fd

    def close(self) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    def _load(self) -> None:
        assert self.path is not None
        if not self.path.exists():
            return
        src = str(self.path)
        try:
            raw = json.loads(self.path.read_text())
            tx = {str(k): int(v) for k, v in raw["tx_reserved"].items()}
            rx = {str(k): int(v) for k, v in raw["rx_last"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise ConfigError(
                f"freshness state {src!r} is unreadable ({err}); it must not be "
                f"guessed: restore it, or start over with a new key (evtele keygen)"
            ) from err
        if any(not (0 <= v <= FV_MAX + 1) for v in (*tx.values(), *rx.values())):
            raise ConfigError(f"freshness state {src!r} holds a value outside 0..2^64")
        self._tx_reserved = tx
        self._tx_next = dict(tx)  # every value below the bound may have been used
        self._rx_last = rx

    def _save(self, tx_reserved: dict[str, int], rx_last: dict[str, int], sync: bool) -> None:
        if self.path is None:
            return
        data = json.dumps(
            {"profile": "evtele-secoc-1", "tx_reserved": tx_reserved, "rx_last": rx_last},
            sort_keys=True,
        ).encode()
        d = self.path.parent
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=d)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                if sync:
                    os.fsync(f.fileno())
            os.replace(tmp, self.path)
            if sync:
                dfd = os.open(d, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise

    # sender
    def next_tx(self, kind: str) -> int:
        """Take the next freshness value of ``kind`` (persisting a new bound first if due)."""
        fv = self._tx_next.get(kind, 1)
        if fv > FV_MAX:
            raise ConfigError(
                f"freshness counter of {kind!r} is exhausted; make a new key (evtele keygen)"
            )
        if fv >= self._tx_reserved.get(kind, 0):
            reserved = dict(self._tx_reserved)
            reserved[kind] = min(fv + RESERVE_BLOCK, FV_MAX + 1)
            self._save(reserved, self._rx_last, sync=True)
            self._tx_reserved = reserved
        self._tx_next[kind] = fv + 1
        return fv

    # receiver
    def last_rx(self, kind: str) -> int:
        return self._rx_last.get(kind, 0)

    def accept_rx(self, kind: str, fv: int) -> None:
        if self.path is None:
            self._rx_last[kind] = fv
            return
        rx = dict(self._rx_last)
        rx[kind] = fv
        self._save(self._tx_reserved, rx, sync=self.sync_rx)  # first persist, then take effect
        self._rx_last = rx

    def __repr__(self) -> str:
        return f"FreshnessStore(path={None if self.path is None else str(self.path)!r})"


# ------------------------------------------------------------------ endpoint
class SecOCEndpoint:
    """One side's protect/verify, with its keys and freshness state.

    ``side`` is ``"robot"`` or ``"operator"``; it protects the kinds it sends
    and verifies the kinds the other side sends. ``kinds`` maps kind names to
    :class:`MessageKind` (default: :data:`DATA_IDS`).
    """

    def __init__(
        self,
        side: str,
        keys: DirectionKeys,
        store: FreshnessStore | None = None,
        *,
        kinds: dict[str, MessageKind] | None = None,
    ) -> None:
        if side not in SIDES:
            raise ConfigError(f"side={side!r}: use 'robot' or 'operator'")
        self.side = side
        self.kinds = dict(DATA_IDS if kinds is None else kinds)
        self.store = store if store is not None else FreshnessStore()
        # per kind: a keyed CMAC context, copied per message (saves the key
        # schedule), and the data id's bytes
        self.__mac_ctx = {
            name: (
                cmac.CMAC(algorithms.AES(keys.key(mk.direction))),
                mk.data_id.to_bytes(2, "little"),
            )
            for name, mk in self.kinds.items()
        }
        self._history: dict[str, deque[int]] = {}
        self._sends = frozenset(k for k, mk in self.kinds.items() if mk.sender == side)
        self._receives = frozenset(self.kinds) - self._sends

    def __repr__(self) -> str:
        return f"SecOCEndpoint(side={self.side!r}, store={self.store!r})"

    __str__ = __repr__

    def __reduce__(self):
        raise TypeError("a SecOCEndpoint holds keys and is not picklable")

    def _kind(self, kind: str, sending: bool) -> MessageKind:
        mk = self.kinds.get(kind)
        if mk is None:
            raise ConfigError(f"message kind {kind!r} is unknown; use one of {sorted(self.kinds)}")
        if (mk.sender == self.side) != sending:
            verb = "send" if sending else "receive"
            raise ConfigError(f"the {self.side} does not {verb} {kind!r} messages")
        return mk

    def _mac(self, kind: str, inner: bytes, fv: int) -> bytes:
        base, data_id = self.__mac_ctx[kind]
        c = base.copy()
        c.update(data_id + inner + fv.to_bytes(8, "little"))
        return c.finalize()[:MAC_BYTES]

    def protect(self, inner: bytes, kind: str) -> bytes:
        """``inner || FV_low || MAC`` with the next freshness value of ``kind``."""
        if kind not in self._sends:
            self._kind(kind, sending=True)  # raises the error that says why
        if type(inner) is not bytes:
            inner = bytes(inner)
        fv = self.store.next_tx(kind)
        low = (fv & (_FV_WIRE_MOD - 1)).to_bytes(FV_WIRE_BYTES, "little")
        return inner + low + self._mac(kind, inner, fv)

    def verify(self, data: bytes, kind: str) -> bytes:
        """The inner message of a secured message of ``kind``, or :class:`AuthError`.

        Nothing changes on a rejection; on acceptance the freshness state
        advances (and is persisted) before this returns.
        """
        if kind not in self._receives:
            self._kind(kind, sending=False)
        if type(data) is not bytes:
            data = bytes(data)
        n = len(data)
        if n <= TRAILER_BYTES:
            raise AuthError("malformed", f"{n} bytes, a secured message has > {TRAILER_BYTES}")
        inner = data[: n - TRAILER_BYTES]
        fv_low = int.from_bytes(data[n - TRAILER_BYTES : n - MAC_BYTES], "little")
        last = self.store.last_rx(kind)
        fv = reconstruct_fv(fv_low, last)
        if not (0 <= fv <= FV_MAX) or not hmac.compare_digest(
            self._mac(kind, inner, fv), data[n - MAC_BYTES :]
        ):
            raise AuthError("auth_failed", f"{kind}: the MAC does not match")
        if fv <= last:
            hist = self._history.get(kind, ())
            if fv == last or fv in hist:
                raise AuthError("replayed", f"{kind}: freshness {fv} was accepted before")
            raise AuthError("stale", f"{kind}: freshness {fv} <= last accepted {last}")
        if fv > last + WINDOW:
            raise AuthError(
                "out_of_window", f"{kind}: freshness {fv} > last accepted {last} + {WINDOW}"
            )
        self.store.accept_rx(kind, fv)
        self._history.setdefault(kind, deque(maxlen=HISTORY)).append(fv)
        return inner

    @staticmethod
    def overhead_bytes() -> int:
        """Bytes a secured message adds to its inner message."""
        return TRAILER_BYTES
