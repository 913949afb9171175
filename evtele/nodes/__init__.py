"""The two nodes of Fig. 3: the robot side (b) and the operator side (a).

They know the maths only through small interfaces (Estimator, Divergence,
Controller, Policy) and each other only through a transport endpoint.
"""

from evtele.nodes.base import NodeCounters
from evtele.nodes.operator_node import ControlDecision, OperatorNode
from evtele.nodes.robot_node import ControlLaw, RobotNode

__all__ = ["RobotNode", "OperatorNode", "ControlDecision", "ControlLaw", "NodeCounters"]
