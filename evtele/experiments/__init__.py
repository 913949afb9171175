"""Sec. IV experiments: Monte-Carlo sweeps over the thresholds, metrics, Figs. 5-8.

- :mod:`~evtele.experiments.metrics` -- means and standard errors over runs, trigger rates in time
- :mod:`~evtele.experiments.store` -- one atomic JSON record per finished episode (resumable)
- :mod:`~evtele.experiments.runner` -- episodes in parallel processes, with a progress bar
- :mod:`~evtele.experiments.sweep` -- ``evtele sweep``: results.csv, aggregated.csv
- :mod:`~evtele.experiments.reproduce` -- ``evtele reproduce``: the paper's Figs. 5-8 and report.md
- :mod:`~evtele.experiments.figures`, :mod:`~evtele.experiments.report` -- PNGs and the report

Importing this package loads neither matplotlib nor any episode machinery.
"""

from evtele.experiments.metrics import MeanSE, aggregate, binned_rate, mean_se
from evtele.experiments.runner import RunStats, run_episodes
from evtele.experiments.store import EpisodeKey, EpisodeStore, task_fingerprint
from evtele.experiments.sweep import SweepResult, parse_values, run_sweep

__all__ = [
    "EpisodeKey",
    "EpisodeStore",
    "MeanSE",
    "RunStats",
    "SweepResult",
    "aggregate",
    "binned_rate",
    "mean_se",
    "parse_values",
    "run_episodes",
    "run_sweep",
    "task_fingerprint",
]
