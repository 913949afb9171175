"""Visualisation: live meshcat view, self-contained HTML replay, Fig. 5 plot.

- :func:`write_replay_html` -- ``evtele replay DIR --html FILE``
- :func:`plot_episode` -- ``evtele plot DIR``
- :class:`LiveViewer` -- ``evtele run --viz``
- :func:`load_episode` -- read an episode folder for display

See docs/VIZ.md for the scene legend. Importing this package loads neither
meshcat, Pinocchio's viewer nor matplotlib: the names resolve on first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__all__ = [
    "write_replay_html",
    "plot_episode",
    "LiveViewer",
    "load_episode",
    "EpisodeLog",
    "EpisodeFileError",
    "VizError",
    "LEGEND",
]

_WHERE = {
    "write_replay_html": "evtele.viz.replay",
    "plot_episode": "evtele.viz.plot",
    "LiveViewer": "evtele.viz.live",
    "load_episode": "evtele.viz.episode_log",
    "EpisodeLog": "evtele.viz.episode_log",
    "EpisodeFileError": "evtele.viz.episode_log",
    "VizError": "evtele.viz.scene",
    "LEGEND": "evtele.viz.scene",
}

if TYPE_CHECKING:  # pragma: no cover
    from evtele.viz.episode_log import EpisodeFileError, EpisodeLog, load_episode
    from evtele.viz.live import LiveViewer
    from evtele.viz.plot import plot_episode
    from evtele.viz.replay import write_replay_html
    from evtele.viz.scene import LEGEND, VizError


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'evtele.viz' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
