"""Fixtures shared by the whole test suite: a seeded generator and robots loaded once.

Keep this file generic; fixtures that only one test module needs belong in that module.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from evtele.robot import RobotModel, load_robot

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
