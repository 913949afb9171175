"""One exception root for the whole package.

Every error a user can cause derives from :class:`EvteleError` and carries a
one-line message that says what went wrong, which input, and what to do.
Errors from C++ bindings (Pinocchio, ProxSuite) are wrapped with ``raise ...
from err`` so that their raw text never reaches a user as the only message.
"""

from __future__ import annotations

__all__ = [
    "EvteleError",
    "RobotLoadError",
    "UnsupportedRobotError",
    "ConfigError",
    "DimensionError",
    "SolverError",
    "WireError",
    "TransportError",
]


class EvteleError(Exception):
    """Root of every error raised by evtele."""


class RobotLoadError(EvteleError):
    """A robot description could not be found or parsed."""


class UnsupportedRobotError(EvteleError):
    """The robot loads but is outside the supported scope (e.g. a floating base)."""


class ConfigError(EvteleError):
    """A task file or command-line option is invalid."""


class DimensionError(EvteleError, ValueError):
    """An array has the wrong shape for the model it is used with."""


class SolverError(EvteleError):
    """A numerical solver failed in a way the caller must handle."""


class WireError(EvteleError):
    """A message on the wire is malformed (bad length, version, CRC, ...)."""


class TransportError(EvteleError):
    """A transport could not be created or used."""
