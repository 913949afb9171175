"""Fixtures shared by the whole test suite: a seeded generator and robots loaded once.

Keep this file generic; fixtures that only one test module needs belong in that module.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from evtele.robot import RobotModel, load_robot

#: Under ``make mutation``: at most this many examples per hypothesis test, and no
#: shrinking (a mutant only needs one failing example, not the smallest one).
MUTATION_MAX_EXAMPLES = 25


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under ``make mutation`` only (mutmut sets ``MUTANT_UNDER_TEST``): run the quickest
    tests first, so that a mutant is killed by the cheapest test that can kill it (mutmut
    stops at the first failure), and make the property tests cheaper (see
    ``MUTATION_MAX_EXAMPLES``). Durations come from mutmut's stats run."""
    mutant = os.environ.get("MUTANT_UNDER_TEST")
    if not mutant:
        return
    _cheaper_property_tests(items)
    if not mutant.startswith("evtele."):  # mutmut's own runs: stats, the forced failure
        return
    module = mutant.split(".x", 1)[0]
    kept = [item for item in items if _judges(module, item.nodeid)]
    if len(kept) < len(items):
        config.hook.pytest_deselected(items=[i for i in items if i not in kept])
        items[:] = kept
    try:
        durations = json.loads(Path("mutmut-stats.json").read_text())["duration_by_test"]
    except (OSError, ValueError, KeyError):
        return
    items.sort(key=lambda item: durations.get(item.nodeid, 0.0))


#: Under ``make mutation``, which selected tests judge the mutants of which module
#: (mutmut runs every selected test that executes the mutated function, and a surviving
#: mutant pays for all of them):
#:
#: - the tests that run a CAN bus (threads, ISO-TP timers and timeouts: mostly waiting)
#:   judge the mutants of ``evtele/transport/`` only;
#: - the episode-level tests (whole episodes over the links) do not judge the mutants
#:   of the wire format, the triggers and the divergences, whose own tests call them
#:   directly.
_CAN_BUS_FILES = (
    "tests/test_transport_can.py",
    "tests/test_link_can.py",
    "tests/test_mutation_can.py",
)
_EPISODE_FILES = ("tests/test_link.py", "tests/test_episode.py", "tests/test_linear_nodes.py")
_BELOW_THE_EPISODE = ("evtele.wire", "evtele.triggers", "evtele.divergence")


def _judges(module: str, nodeid: str) -> bool:
    """Whether the test ``nodeid`` judges the mutants of ``module`` (``evtele.wire``)."""
    if _runs_a_can_bus(nodeid) and not module.startswith("evtele.transport"):
        return False
    return not (module in _BELOW_THE_EPISODE and nodeid.partition("::")[0] in _EPISODE_FILES)


def _runs_a_can_bus(nodeid: str) -> bool:
    path, _, rest = nodeid.partition("::")
    return path in _CAN_BUS_FILES or (
        path == "tests/test_transport_conformance.py"
        and re.search(r"[\[-]can(-fd)?[\]-]", rest) is not None
    )


def _cheaper_property_tests(items: list[pytest.Item]) -> None:
    from hypothesis import Phase, settings

    for item in items:
        test = getattr(item, "obj", None)
        old = getattr(test, "_hypothesis_internal_use_settings", None)
        if old is None or getattr(test, "_evtele_mutation_settings", False):
            continue
        test._hypothesis_internal_use_settings = settings(  # type: ignore[union-attr]
            parent=old,
            max_examples=min(old.max_examples, MUTATION_MAX_EXAMPLES),
            phases=[p for p in old.phases if p not in (Phase.shrink, Phase.explain)],
        )
        test._evtele_mutation_settings = True  # type: ignore[union-attr]


#: Seed of the ``rng`` fixture. Fixed so that every failure reproduces.
SEED = 20160711


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh ``np.random.Generator`` with a fixed seed, one per test."""
    return np.random.default_rng(SEED)


# Module-level, not per session: a process that runs pytest several times (mutmut's
# workers are forked from the process that ran its stats) loads each robot once.
_LOADED_ROBOTS: dict[str, RobotModel] = {}
_ROBOT_VARIANTS: dict[tuple[str, str, float], RobotModel] = {}


@pytest.fixture(scope="session")
def robot_loader() -> Callable[..., RobotModel]:
    """``get(name, integrator="euler", ts_s=0.01) -> RobotModel``, loading each robot once.

    Loading ur5 or panda from example-robot-data takes about half a second; the
    Pinocchio model is shared, other options are applied with ``with_options``.
    """
    loaded, variants = _LOADED_ROBOTS, _ROBOT_VARIANTS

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
