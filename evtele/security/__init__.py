"""Security: authenticated and fresh messages (a SecOC profile), keys, plausibility limits.

- :mod:`evtele.security.keys` -- key files (``evtele keygen``) and the KDF;
- :mod:`evtele.security.secoc` -- the MAC and freshness profile (protect/verify);
- :mod:`evtele.security.plausibility` -- limits on what a node accepts.

Nothing here logs, prints or ``repr``-s a key.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# The names are loaded on first use: the keys and the MAC need ``cryptography`` (about
# 15 ms of import), which an episode without [security] key_file never touches, while
# every node imports the plausibility limits.
_WHERE = {
    "KeyFileError": "keys",
    "MasterKey": "keys",
    "derive_keys": "keys",
    "load_key_file": "keys",
    "write_key_file": "keys",
    "Plausibility": "plausibility",
    "estimate_problem": "plausibility",
    "policy_problem": "plausibility",
    "DATA_IDS": "secoc",
    "REJECT_REASONS": "secoc",
    "TRAILER_BYTES": "secoc",
    "AuthError": "secoc",
    "FreshnessStore": "secoc",
    "MessageKind": "secoc",
    "SecOCEndpoint": "secoc",
}

__all__ = [
    "KeyFileError",
    "MasterKey",
    "derive_keys",
    "load_key_file",
    "write_key_file",
    "Plausibility",
    "estimate_problem",
    "policy_problem",
    "DATA_IDS",
    "REJECT_REASONS",
    "TRAILER_BYTES",
    "AuthError",
    "FreshnessStore",
    "MessageKind",
    "SecOCEndpoint",
]

if TYPE_CHECKING:
    from evtele.security.keys import (
        KeyFileError,
        MasterKey,
        derive_keys,
        load_key_file,
        write_key_file,
    )
    from evtele.security.plausibility import Plausibility, estimate_problem, policy_problem
    from evtele.security.secoc import (
        DATA_IDS,
        REJECT_REASONS,
        TRAILER_BYTES,
        AuthError,
        FreshnessStore,
        MessageKind,
        SecOCEndpoint,
    )


def __getattr__(name: str) -> Any:
    where = _WHERE.get(name)
    if where is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{where}"), name)
    globals()[name] = value
    return value
