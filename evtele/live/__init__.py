"""Live operation: the robot node and the operator node as separate processes, in real time,
over a shared CAN bus (python-can-remote or SocketCAN). See the README, "Live operation".

The names below are imported on first use (PEP 562), so that ``evtele.live.commands``,
which the command line imports to register ``evtele robot|operator|live|bus``, does
not load python-can and the whole simulator into every ``evtele run``.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "BusBridge",
    "LiveCanTransport",
    "DeadlineLog",
    "StepClock",
    "RobotDriver",
    "SimulatedRobot",
]

_WHERE = {
    "BusBridge": "evtele.live.bus",
    "LiveCanTransport": "evtele.live.bus",
    "DeadlineLog": "evtele.live.clock",
    "StepClock": "evtele.live.clock",
    "RobotDriver": "evtele.live.driver",
    "SimulatedRobot": "evtele.live.driver",
}


def __getattr__(name: str) -> Any:
    try:
        module = _WHERE[name]
    except KeyError:
        raise AttributeError(f"module 'evtele.live' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
