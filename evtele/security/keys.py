"""Key files and the per-direction keys derived from them.

A key file holds one 256-bit master key ``K`` as one line of text::

    evtele-key-v1 <64 lowercase hex digits>

written by ``evtele keygen FILE`` with mode 0600. It is refused, with a
one-line message that names the file, when it is missing, not a regular file,
readable or writable by group or others, or not exactly in that format.

From ``K`` each direction gets its own AES-128 key by the KDF of NIST
SP 800-108r1 in counter mode with AES-CMAC as the PRF (one block, so one
PRF call)::

    K_dir = AES-CMAC(K, [1]_4 || "evtele secoc v1" || 0x00 || context || [128]_4)

``[i]_4`` is a 32-bit big-endian integer, ``context`` is the ASCII string
``"robot->operator"`` or ``"operator->robot"``. AES-CMAC is keyed with the
256-bit ``K`` (AES-256) here and with the 128-bit ``K_dir`` (AES-128) for the
messages (:mod:`evtele.security.secoc`).

No object here shows a key in its ``repr`` or ``str``, and nothing logs one.
"""

from __future__ import annotations

import os
import secrets
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.kdf.kbkdf import KBKDFCMAC, CounterLocation, Mode

from evtele.errors import ConfigError

__all__ = [
    "KeyFileError",
    "MasterKey",
    "DirectionKeys",
    "DIRECTIONS",
    "KDF_LABEL",
    "write_key_file",
    "load_key_file",
    "derive_direction_key",
    "derive_keys",
]

KEY_FILE_TAG = "evtele-key-v1"
MASTER_KEY_BYTES = 32
DIRECTION_KEY_BYTES = 16
KDF_LABEL = b"evtele secoc v1"
#: direction name -> KDF context
DIRECTIONS: dict[str, bytes] = {
    "robot->operator": b"robot->operator",
    "operator->robot": b"operator->robot",
}


class KeyFileError(ConfigError):
    """A key file is missing, unsafe or malformed (the message says which and what to do)."""


@dataclass(frozen=True)
class MasterKey:
    """The master key of a key file. ``repr`` shows where it came from, never the key."""

    _key: bytes = field(repr=False)
    source: str = ""

    def __post_init__(self) -> None:
        if len(self._key) != MASTER_KEY_BYTES:
            raise KeyFileError(
                f"key {self.source or '(in memory)'}: {len(self._key)} bytes, "
                f"need {MASTER_KEY_BYTES}; make one with 'evtele keygen FILE'"
            )

    def __repr__(self) -> str:
        return f"MasterKey(source={self.source!r})"

    __str__ = __repr__

    def __reduce__(self):  # keep keys out of pickles (worker processes, caches)
        raise TypeError("a MasterKey is not picklable; pass the key file's path instead")


@dataclass(frozen=True)
class DirectionKeys:
    """The AES-128 key of each direction, derived from one master key."""

    _keys: dict = field(repr=False)
    source: str = ""

    def key(self, direction: str) -> bytes:
        if direction not in self._keys:
            raise KeyError(f"direction {direction!r}; use one of {sorted(self._keys)}")
        return self._keys[direction]

    def __repr__(self) -> str:
        return f"DirectionKeys(source={self.source!r}, directions={sorted(self._keys)})"

    __str__ = __repr__

    def __reduce__(self):
        raise TypeError("DirectionKeys are not picklable; pass the key file's path instead")


def derive_direction_key(master: MasterKey, direction: str) -> bytes:
    """``K_dir`` of the module docstring (NIST SP 800-108r1 counter mode, AES-CMAC PRF)."""
    if direction not in DIRECTIONS:
        raise KeyError(f"direction {direction!r}; use one of {sorted(DIRECTIONS)}")
    kdf = KBKDFCMAC(
        algorithm=algorithms.AES,
        mode=Mode.CounterMode,
        length=DIRECTION_KEY_BYTES,
        rlen=4,
        llen=4,
        location=CounterLocation.BeforeFixed,
        label=KDF_LABEL,
        context=DIRECTIONS[direction],
        fixed=None,
    )
    return kdf.derive(master._key)


def derive_keys(master: MasterKey) -> DirectionKeys:
    return DirectionKeys({d: derive_direction_key(master, d) for d in DIRECTIONS}, master.source)


def key_id(master: MasterKey) -> str:
    """A public 8-byte fingerprint of a key (hex), to tell key files apart in logs.

    ``AES-CMAC(K, "evtele key id")[:8]``: it reveals nothing usable about ``K``.
    """
    c = cmac.CMAC(algorithms.AES(master._key))
    c.update(b"evtele key id")
    return c.finalize()[:8].hex()


def write_key_file(path: str | Path) -> Path:
    """Write a fresh random key to ``path`` with mode 0600; never overwrite a file."""
    p = Path(path)
    if p.exists() or p.is_symlink():
        raise KeyFileError(
            f"key file {str(p)!r} already exists; refusing to overwrite it "
            f"(delete it yourself or choose another name)"
        )
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise KeyFileError(f"key file {str(p)!r}: folder {str(parent)!r} does not exist")
    text = f"{KEY_FILE_TAG} {secrets.token_bytes(MASTER_KEY_BYTES).hex()}\n".encode()
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=parent)  # mkstemp: mode 0600
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        # link() fails if the name appeared meanwhile: no race can make us overwrite
        try:
            os.link(tmp, p)
        except FileExistsError as err:
            raise KeyFileError(
                f"key file {str(p)!r} already exists; refusing to overwrite it"
            ) from err
    finally:
        os.unlink(tmp)
    return p


def load_key_file(path: str | Path) -> MasterKey:
    """The master key in ``path``, after checking that the file is private and well formed."""
    p = Path(path)
    src = str(p)
    try:
        st = os.stat(p)
    except FileNotFoundError as err:
        raise KeyFileError(
            f"key file {src!r} does not exist; make one with 'evtele keygen {src}'"
        ) from err
    except OSError as err:
        raise KeyFileError(f"key file {src!r} cannot be read ({err.strerror})") from err
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {src!r} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(
            f"key file {src!r} has mode {stat.S_IMODE(st.st_mode):04o}: others may read it; "
            f"run 'chmod 600 {src}' (and consider the key leaked if others could read it)"
        )
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise KeyFileError(f"key file {src!r} cannot be read ({err.strerror})") from err
    bad = KeyFileError(
        f"key file {src!r} is not an evtele key file (expected one line "
        f"'{KEY_FILE_TAG} <{2 * MASTER_KEY_BYTES} hex digits>'); make one with "
        f"'evtele keygen FILE'"
    )
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as err:
        raise bad from err
    parts = text.split()
    if len(parts) != 2 or parts[0] != KEY_FILE_TAG or text.count("\n") > 1:
        raise bad
    hexkey = parts[1]
    if len(hexkey) != 2 * MASTER_KEY_BYTES:
        raise KeyFileError(
            f"key file {src!r} holds {len(hexkey) // 2} bytes of key, need "
            f"{MASTER_KEY_BYTES}; make a new one with 'evtele keygen FILE'"
        )
    try:
        key = bytes.fromhex(hexkey)
    except ValueError as err:
        raise bad from err
    return MasterKey(key, src)
