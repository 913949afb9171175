"""Security: authenticated and fresh messages (a SecOC profile), keys, plausibility limits.

- :mod:`evtele.security.keys` -- key files (``evtele keygen``) and the KDF;
- :mod:`evtele.security.secoc` -- the MAC and freshness profile (protect/verify);
- :mod:`evtele.security.plausibility` -- limits on what a node accepts.

Nothing here logs, prints or ``repr``-s a key.
"""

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
