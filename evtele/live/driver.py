"""The robot behind the robot node: read a measurement, apply a torque.

:class:`RobotDriver` is what a real robot's driver implements;
:class:`SimulatedRobot` is the simulator's plant (:class:`evtele.sim.plant.Plant`)
behind it, with the same noise as the simulator for the same seed.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from evtele.sim.plant import Plant

__all__ = ["RobotDriver", "SimulatedRobot"]


class RobotDriver(ABC):
    """One robot, stepped by the robot node at its sampling time."""

    @abstractmethod
    def measure(self, k: int) -> np.ndarray:
        """The measurement ``y_k`` (shape ``[ny]``) at step ``k``."""

    @abstractmethod
    def apply(self, k: int, u: np.ndarray) -> None:
        """Apply the torque ``u_k`` (shape ``[nu]``) until the next step."""

    def true_state(self) -> np.ndarray | None:
        """The true state, where the driver knows it (a simulation); else ``None``."""
        return None


class SimulatedRobot(RobotDriver):
    """The simulator's plant: ``apply`` moves it on by one step."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant

    def measure(self, k: int) -> np.ndarray:
        return self.plant.measure(k)

    def apply(self, k: int, u: np.ndarray) -> None:
        self.plant.advance(k, u)

    def true_state(self) -> np.ndarray:
        return np.array(self.plant.x)
