"""Fixtures shared by the whole test suite: a seeded generator and robots loaded once.

Keep this file generic; fixtures that only one test module needs belong in that module.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from evtele.robot import RobotModel, load_robot


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under ``make mutation`` only: run the quickest tests first, so that a mutant is
    killed by the cheapest test that can kill it (mutmut stops at the first failure and
    passes the tests in no particular order). Durations come from mutmut's stats run."""
    if not os.environ.get("MUTANT_UNDER_TEST"):
        return
    try:
        durations = json.loads(Path("mutmut-stats.json").read_text())["duration_by_test"]
    except (OSError, ValueError, KeyError):
        return
    items.sort(key=lambda item: durations.get(item.nodeid, 0.0))


#: Seed of the ``rng`` fixture. Fixed so that every failure reproduces.
SEED = 20160711


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh ``np.random.Generator`` with a fixed seed, one per test."""
    return np.random.default_rng(SEED)


@pytest.fixture(scope="session")
def robot_loader() -> Callable[..., RobotModel]:
    """``get(name, integrator="euler", ts_s=0.01) -> RobotModel``, loading each robot once.

    Loading ur5 or panda from example-robot-data takes about half a second; the
    Pinocchio model is shared, other options are applied with ``with_options``.
    """
    loaded: dict[str, RobotModel] = {}
    variants: dict[tuple[str, str, float], RobotModel] = {}

    def get(name: str, integrator: str = "euler", ts_s: float = 0.01) -> RobotModel:
        key = (name, integrator, float(ts_s))
        if key not in variants:
            if name not in loaded:
                loaded[name] = load_robot(name)
            variants[key] = loaded[name].with_options(integrator=integrator, ts_s=ts_s)
        return variants[key]

    return get


@pytest.fixture(scope="session")
def arm(robot_loader: Callable[..., RobotModel]) -> RobotModel:
    """The paper's two-link planar arm (Sec. IV, Table I), semi-implicit Euler, 0.01 s."""
    return robot_loader("two_link_arm")
