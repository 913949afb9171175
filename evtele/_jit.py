"""``njit`` for evtele's kernels: numba's, with a faster load from its on-disk cache.

Before numba loads its first cached kernel it "refreshes" its compiler: it
imports and registers every implementation it could ever compile (its whole
numpy, linear algebra, random, typed-container and datetime support, and
scipy.linalg to find BLAS). That took about 0.3 CPU s, a third of a fresh
``evtele run``'s start-up, and loading the machine code of a cached kernel
needs none of it. The cache of a kernel decorated here therefore loads
without that refresh, nor numba's extension entry points (0.01 s, which the
dispatcher runs before any call's first compilation); numba's own path
(extensions, refresh, then load or compile) runs when the cache has no entry
for the call's types, is stale, or fails to load, and numba's compiler
refreshes itself before any compilation. The runtime
(NRT) that kernels which allocate arrays call into is initialised first.

``EVTELE_NUMBA_FAST_LOAD=0`` in the environment turns this off (numba's own
loading throughout); the loaded machine code is the same either way.
"""

from __future__ import annotations

import os
import types
from collections.abc import Callable
from typing import Any

import numba

__all__ = ["njit", "fast_load_enabled"]


def fast_load_enabled() -> bool:
    """Whether kernels decorated from now on load from the cache without a refresh."""
    return os.environ.get("EVTELE_NUMBA_FAST_LOAD", "1") != "0"


def _load_without_refresh(self: Any, sig: Any, target_context: Any) -> Any:
    from numba.core.runtime import rtsys

    rtsys.initialize(target_context)
    try:
        data = self._load_overload(sig, target_context)
    except Exception:  # noqa: BLE001 - numba's own path below reports what is wrong
        data = None
    if data is None:  # no entry for these types, or stale: numba's path (refresh, load)
        from numba.core import entrypoints

        entrypoints.init_all()  # what the dispatcher defers to here (see njit), before compiling
        return type(self).load_overload(self, sig, target_context)
    return data


def _extensions_when_compiling() -> None:
    """The dispatcher's hook before a call's compilation chain, deferred: numba runs
    every installed ``numba_extensions`` entry point there (0.01 s: it reads the
    entry points of every installed distribution), which loading machine code from
    the cache does not need; :func:`_load_without_refresh` runs them before numba's
    own path, which may compile."""


def njit(**options: Any) -> Callable[[Callable[..., Any]], Any]:
    """``numba.njit(**options)``; with ``cache=True`` the cache loads as the module says."""
    decorate = numba.njit(**options)
    if not options.get("cache") or not fast_load_enabled():
        return decorate

    def wrap(fn: Callable[..., Any]) -> Any:
        disp = decorate(fn)
        cache = getattr(disp, "_cache", None)
        if cache is not None and hasattr(cache, "_load_overload"):
            cache.load_overload = types.MethodType(_load_without_refresh, cache)
            disp._compilation_chain_init_hook = _extensions_when_compiling
        return disp

    return wrap
