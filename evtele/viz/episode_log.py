"""Read an episode output folder (``episode.npz`` + ``summary.json``) for display.

The folder layout is fixed in docs/CONTRACTS.md ("Episode output folder");
this module reads only the arrays the viewer and the plot need and checks
their shapes, so that a truncated or foreign file fails with a message that
names the file and the array instead of an IndexError deep in a plot.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evtele.errors import EvteleError
from evtele.sim.record import check_arrays

__all__ = ["EpisodeFileError", "EpisodeLog", "load_episode"]


class EpisodeFileError(EvteleError):
    """An episode folder is missing, incomplete, or has arrays of the wrong shape."""


@dataclass(frozen=True, eq=False)
class EpisodeLog:
    """The logged arrays of one episode; ``K`` steps, ``C`` decision steps.

    Shapes: ``t [K]``, ``x_true [K+1, nx]``, ``x_hat [K, nx]``,
    ``x_check [K, nx]``, ``u [K, nu]``, ``gamma_est [K]``,
    ``d_est_trigger [K]``, ``ctrl_steps [C]``, ``gamma_ctrl [C]``,
    ``d_ctrl_trigger [C]``, ``x_goal [nx]``.
    """

    directory: Path
    t: np.ndarray
    x_true: np.ndarray
    x_hat: np.ndarray
    x_check: np.ndarray
    u: np.ndarray
    gamma_est: np.ndarray
    d_est_trigger: np.ndarray
    ctrl_steps: np.ndarray
    gamma_ctrl: np.ndarray
    d_ctrl_trigger: np.ndarray
    x_goal: np.ndarray
    ts_s: float
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        """``K``, the number of logged steps."""
        return int(self.t.shape[0])

    @property
    def nx(self) -> int:
        return int(self.x_hat.shape[1])

    @property
    def robot_name(self) -> str | None:
        """What ``load_robot`` accepts for this episode (``summary.json`` key ``robot``)."""
        r = self.summary.get("robot")
        return None if r is None else str(r)

    @property
    def delta_est(self) -> float | None:
        return _opt_float(self.summary.get("delta_est"))

    @property
    def delta_ctrl(self) -> float | None:
        return _opt_float(self.summary.get("delta_ctrl"))

    @property
    def est_steps(self) -> np.ndarray:
        """``[n_est]`` steps at which an estimate was sent (gamma_est = 1)."""
        return np.flatnonzero(self.gamma_est)

    @property
    def policy_steps(self) -> np.ndarray:
        """``[n_ctrl]`` steps at which a policy was sent (gamma_ctrl = 1)."""
        return self.ctrl_steps[np.flatnonzero(self.gamma_ctrl)]


def _opt_float(v: Any) -> float | None:
    try:
        return None if v is None else float(v)
    except (TypeError, ValueError):
        return None


_NEEDED = (
    "t",
    "x_true",
    "x_hat",
    "x_check",
    "u",
    "gamma_est",
    "d_est_trigger",
    "ctrl_steps",
    "gamma_ctrl",
    "d_ctrl_trigger",
    "x_goal",
    "ts_s",
)


def load_episode(episode_dir: str | Path) -> EpisodeLog:
    """Load ``episode_dir/episode.npz`` and ``episode_dir/summary.json``.

    ``summary.json`` is optional for display (without it the robot must be
    given explicitly and the thresholds are not drawn). Raises
    :class:`EpisodeFileError` naming the file and the offending array.
    """
    d = Path(episode_dir)
    npz_path = d / "episode.npz"
    if not npz_path.is_file():
        raise EpisodeFileError(
            f"{str(npz_path)!r} does not exist; give the output folder of 'evtele run'"
        )
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            missing = [k for k in _NEEDED if k not in z.files]
            if missing:
                raise EpisodeFileError(
                    f"{str(npz_path)!r} lacks the arrays {missing}; it was not written by "
                    f"evtele's episode writer (see docs/CONTRACTS.md)"
                )
            a = {k: np.asarray(z[k]) for k in _NEEDED}
    except EpisodeFileError:
        raise
    except Exception as err:  # zipfile/pickle errors of a damaged file
        raise EpisodeFileError(f"{str(npz_path)!r} could not be read ({err})") from err
    summary: dict[str, Any] = {}
    sj = d / "summary.json"
    if sj.is_file():
        try:
            summary = json.loads(sj.read_text())
        except json.JSONDecodeError as err:
            raise EpisodeFileError(f"{str(sj)!r} is not valid JSON ({err})") from err
    log = EpisodeLog(
        directory=d,
        t=a["t"].astype(float),
        x_true=a["x_true"].astype(float),
        x_hat=a["x_hat"].astype(float),
        x_check=a["x_check"].astype(float),
        u=a["u"].astype(float),
        gamma_est=a["gamma_est"].astype(np.int8),
        d_est_trigger=a["d_est_trigger"].astype(float),
        ctrl_steps=a["ctrl_steps"].astype(np.int64),
        gamma_ctrl=a["gamma_ctrl"].astype(np.int8),
        d_ctrl_trigger=a["d_ctrl_trigger"].astype(float),
        x_goal=a["x_goal"].astype(float),
        ts_s=float(a["ts_s"]),
        summary=summary,
    )
    _check_shapes(log, npz_path)
    return log


def _check_shapes(log: EpisodeLog, src: Path) -> None:
    K = log.n_steps
    if K == 0 or log.x_hat.ndim != 2:
        raise EpisodeFileError(f"{str(src)!r}: empty episode or x_hat is not [K, nx]")
    arrays = {k: getattr(log, k) for k in _NEEDED}
    problems = check_arrays(arrays, _NEEDED)  # shapes from evtele/sim/record.py
    if problems:
        raise EpisodeFileError(f"{str(src)!r}: {problems[0]}")
    C = log.ctrl_steps.shape[0]
    if C and (log.ctrl_steps.min() < 0 or log.ctrl_steps.max() >= K):
        raise EpisodeFileError(f"{str(src)!r}: ctrl_steps must lie in 0..{K - 1}")
    if not (log.ts_s > 0):
        raise EpisodeFileError(f"{str(src)!r}: ts_s={log.ts_s} must be positive")
