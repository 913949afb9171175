"""Fixtures shared by the whole test suite: a seeded generator and robots loaded once.

Keep this file generic; fixtures that only one test module needs belong in that module.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from evtele.robot import RobotModel, load_robot

#: Under ``make mutation``: at most this many examples per hypothesis test, and no
#: shrinking (a mutant only needs one failing example, not the smallest one).
MUTATION_MAX_EXAMPLES = 25


def pytest_configure(config: pytest.Config) -> None:
    """Under ``make mutation``, in a mutant's run only: collect each test file once.

    mutmut names a mutant's tests one by one (``file::test[id]``, up to 270 of them
    from 22 files) and pytest resolves each name from the file system root on its own;
    the names are kept (``_NAMED``) and pytest is given their files instead, then
    ``pytest_collection_modifyitems`` keeps exactly the named tests and
    ``pytest_pycollect_makeitem`` builds no others. Which tests run is unchanged."""
    if not os.environ.get("MUTANT_UNDER_TEST", "").startswith("evtele."):
        return
    # A mutant that breaks a transport's close(), or is stopped at its timeout, leaves its
    # temporary folders behind (a whole run left about 700 CAN log folders in /tmp): they go
    # to mutants/tmp instead, which the next `make mutation` removes with mutants/.
    tmp = Path("tmp").resolve()  # mutmut runs a mutant's tests in mutants/
    tmp.mkdir(exist_ok=True)
    tempfile.tempdir = str(tmp)
    args = list(config.args)
    if not args or any("::" not in arg for arg in args):
        return  # a whole file named: pytest's own collection
    files = {config.invocation_params.dir / arg.partition("::")[0] for arg in args}
    folders = {f.parent for f in files}
    if len(folders) != 1:
        return
    config.stash[_NAMED] = frozenset(args)
    config.stash[_NAMED_FILES] = frozenset(files)
    config.stash[_NAMED_PARTS] = frozenset(
        part.split("[", 1)[0] for arg in args for part in arg.split("::")[1:]
    )
    # one argument: pytest collects a file named on its own once per name, and the
    # folder of a file given as a file path once per file (78 files each time)
    config.args[:] = [str(folders.pop())]


_NAMED = pytest.StashKey[frozenset[str]]()
_NAMED_FILES = pytest.StashKey[frozenset[Path]]()
_NAMED_PARTS = pytest.StashKey[frozenset[str]]()


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """In a mutant's run: only the files of the tests mutmut named (see pytest_configure)."""
    files = config.stash.get(_NAMED_FILES, None)
    if files is None or collection_path in files:
        return None
    return True


@pytest.hookimpl(tryfirst=True)
def pytest_pycollect_makeitem(collector: pytest.Collector, name: str, obj: object) -> object:
    """In a mutant's run: no test items for the functions and classes mutmut did not
    name (pytest would build every test of each file, parametrized and with its fixture
    closure, only to drop it)."""
    parts = collector.config.stash.get(_NAMED_PARTS, None)
    if parts is None or name in parts:
        return None  # pytest's own collection
    return []


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under ``make mutation`` only (mutmut sets ``MUTANT_UNDER_TEST``): run the quickest
    tests first, so that a mutant is killed by the cheapest test that can kill it (mutmut
    stops at the first failure), and make the property tests cheaper (see
    ``MUTATION_MAX_EXAMPLES``). Durations come from mutmut's stats run."""
    mutant = os.environ.get("MUTANT_UNDER_TEST")
    if not mutant:
        return
    if not mutant.startswith("evtele."):  # mutmut's own runs: stats, the forced failure
        _cheaper_property_tests(items)
        if mutant == "fail":  # the last run before the mutants': workers inherit them
            _durations()
        return
    named = config.stash.get(_NAMED, None)
    if named is not None:  # the tests mutmut named, exactly (see pytest_configure)
        # as pytest matches them: a name without parameters means all of its cases
        kept = [i for i in items if i.nodeid in named or i.nodeid.split("[")[0] in named]
        missing = named - {i.nodeid for i in kept} - {i.nodeid.split("[")[0] for i in kept}
        if missing:  # as pytest would have refused them
            raise pytest.UsageError(f"not found: {sorted(missing)[:3]}")
        if len(kept) < len(items):
            keep = set(kept)
            config.hook.pytest_deselected(items=[i for i in items if i not in keep])
            items[:] = kept
    module = mutant.split(".x", 1)[0]
    kept = [item for item in items if _judges(module, item.nodeid)]
    if len(kept) < len(items):
        config.hook.pytest_deselected(items=[i for i in items if not _judges(module, i.nodeid)])
        items[:] = kept
    _cheaper_property_tests(items)
    durations = _durations()
    items.sort(key=lambda item: durations.get(item.nodeid, 0.0))
    for item in items:  # a mutant that loops fails its first test, not mutmut's timeout
        if item.get_closest_marker("timeout") is None:
            cost = durations.get(item.nodeid, 0.0)
            item.add_marker(pytest.mark.timeout(MUTANT_TEST_TIMEOUT_S + 10 * cost))


#: Under a mutant, each test's wall-clock bound: this plus ten times its cost in mutmut's
#: clean run (call and set-up, below). mutmut's own timeout is for the mutant's whole set of
#: tests, (their time + 3 s) x 5: 30 to 110 s for a mutant of the CAN transport that makes a
#: wait endless, most of it spent in the first test. Ten seconds is over 30 times what any
#: selected test takes on a loaded machine, so a mutant is not killed by a slow core.
MUTANT_TEST_TIMEOUT_S = 10.0


#: A test's cost for the order of a mutant's tests: mutmut's measured duration of its
#: call (``mutmut-stats.json``, 1.3 MB) plus the longest set-up of a test of its file in
#: mutmut's clean run (``SETUP_DURATIONS``). mutmut measures calls only, so a test of a
#: file whose module fixture runs a CAN episode (1 s) looked as cheap as a direct call
#: and ran first for every mutant of the CAN log reader. Read once, by the forced-failure
#: run, before mutmut forks a process for each mutant.
_COST: dict[str, float] = {}
SETUP_DURATIONS = "mutmut-setup-durations.json"
_SETUP_MEASURED: dict[str, float] = {}


def _durations() -> dict[str, float]:
    if not _COST:
        try:
            calls = json.loads(Path("mutmut-stats.json").read_text())["duration_by_test"]
        except (OSError, ValueError, KeyError):
            return _COST
        try:
            setups = json.loads(Path(SETUP_DURATIONS).read_text())
        except (OSError, ValueError):
            setups = {}
        by_file: dict[str, float] = {}
        for nodeid, t in setups.items():
            path = nodeid.partition("::")[0]
            by_file[path] = max(by_file.get(path, 0.0), t)
        for nodeid, t in calls.items():
            _COST[nodeid] = t + by_file.get(nodeid.partition("::")[0], 0.0)
    return _COST


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """In mutmut's clean run (``MUTANT_UNDER_TEST`` empty): each test's set-up time."""
    if report.when == "setup" and os.environ.get("MUTANT_UNDER_TEST") == "":
        _SETUP_MEASURED[report.nodeid] = report.duration


def pytest_sessionfinish(session: pytest.Session) -> None:
    if _SETUP_MEASURED and os.environ.get("MUTANT_UNDER_TEST") == "":
        path = Path(SETUP_DURATIONS)
        try:
            known = json.loads(path.read_text())
        except (OSError, ValueError):
            known = {}
        known.update(_SETUP_MEASURED)
        path.write_text(json.dumps(known, indent=0, sort_keys=True))
        _SETUP_MEASURED.clear()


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
    "tests/test_mutation_can_bus.py",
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
