"""Live operation: the robot node and the operator node as separate processes, in real time,
over a shared CAN bus (python-can-remote or SocketCAN). See the README, "Live operation"."""

from evtele.live.bus import BusBridge, LiveCanTransport
from evtele.live.clock import DeadlineLog, StepClock
from evtele.live.driver import RobotDriver, SimulatedRobot

__all__ = [
    "BusBridge",
    "LiveCanTransport",
    "DeadlineLog",
    "StepClock",
    "RobotDriver",
    "SimulatedRobot",
]
