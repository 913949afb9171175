"""Transports: the links that carry estimates and policies between robot and operator.

A registry maps a transport name to ``(module, class)``; the module is only
imported when that transport is created, so ``import evtele.transport`` does
not load python-can.

    >>> from evtele.transport import create_transport
    >>> with create_transport("memory", float_format="float32") as link:
    ...     robot, operator = link.endpoint("robot"), link.endpoint("operator")

See :class:`~evtele.transport.base.Transport` for the interface,
``interfaces/PROTOCOL.md`` for the wire format.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from evtele.errors import TransportError
from evtele.transport.base import SIDES, Endpoint, Rejections, SendRecord, Transport
from evtele.transport.config import TransportOptions, add_transport_arguments, parse_bitrate

__all__ = [
    "SIDES",
    "Endpoint",
    "Rejections",
    "SendRecord",
    "Transport",
    "TransportOptions",
    "add_transport_arguments",
    "available_transports",
    "create_transport",
    "parse_bitrate",
    "register_transport",
    "transport_class",
]

_REGISTRY: dict[str, tuple[str, str]] = {
    "memory": ("evtele.transport.memory", "MemoryTransport"),
    "can": ("evtele.transport.can", "CanTransport"),
}


def available_transports() -> list[str]:
    """Names :func:`create_transport` accepts, sorted."""
    return sorted(_REGISTRY)


def register_transport(name: str, module: str, class_name: str) -> None:
    """Make ``create_transport(name)`` build ``module.class_name`` (imported on first use)."""
    _REGISTRY[name] = (module, class_name)


def transport_class(name: str) -> type[Transport]:
    """The class registered under ``name``; imports its module now."""
    try:
        module_name, class_name = _REGISTRY[name]
    except KeyError:
        raise TransportError(
            f"unknown transport {name!r}; available: {', '.join(available_transports())}"
        ) from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise TransportError(f"transport {name!r} cannot be loaded ({module_name}): {err}") from err
    cls = getattr(module, class_name)
    if not (isinstance(cls, type) and issubclass(cls, Transport)):
        raise TransportError(f"{module_name}.{class_name} is not a Transport")
    return cls


def create_transport(name: str, **options: Any) -> Transport:
    """Build the transport ``name`` with keyword ``options``.

    ``create_transport("can", fd=True, bitrate=500_000, data_bitrate=2_000_000,
    interface="virtual", channel=None, float_format="float32", log_path=out / "can.log")``.
    Unknown names and unknown options raise :class:`TransportError` listing what exists.
    """
    cls = transport_class(name)
    accepted = [
        p.name
        for p in inspect.signature(cls.__init__).parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    ]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise TransportError(
            f"transport {name!r} has no option {', '.join(unknown)}; "
            f"its options: {', '.join(accepted)}"
        )
    return cls(**options)
