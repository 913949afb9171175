"""evtele: event-based estimation and control for remote robot operation.

The package follows the blocks of the paper's Fig. 3:

- :mod:`evtele.robot` -- robot model (1), (2): Pinocchio dynamics, Jacobians, measurements
- :mod:`evtele.estimation` -- estimator E (3) and the state predictor (11)
- :mod:`evtele.divergence` -- d_est, the KL divergence (13) and alternatives
- :mod:`evtele.control` -- controller C (4)-(10): costs, policies, LQR, iLQG
- :mod:`evtele.triggers` -- the event triggers (12), (16), (17)
- :mod:`evtele.nodes` -- robot side (Fig. 3b) and operator side (Fig. 3a)
- :mod:`evtele.wire`, :mod:`evtele.transport` -- messages and the links that carry them
- :mod:`evtele.sim` -- plant, noise schedule, tasks, episodes
- :mod:`evtele.experiments` -- Sec. IV sweeps and metrics

Importing :mod:`evtele` has no side effects: no model loading, no servers.
"""

import logging

from evtele.errors import EvteleError

__version__ = "0.1.0"
__all__ = ["EvteleError", "__version__"]

logging.getLogger(__name__).addHandler(logging.NullHandler())
