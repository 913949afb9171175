"""The transport and link flags as a user gives them: every documented choice is taken,
and the link flags override only what they name of a task's ``[link]`` section.

Written against the survivors of ``make mutation`` in ``evtele/transport/config.py``
(docs/MUTATION.md). Only argparse and the task loader: no episode.
"""

from __future__ import annotations

import argparse

import pytest

from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.task import load_task
from evtele.transport.config import add_link_arguments, add_transport_arguments, with_link_flags
from evtele.transport.link import LinkSettings

TASK = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_transport_arguments(p)
    add_link_arguments(p)
    return p


@pytest.mark.parametrize(
    ("flags", "key", "value"),
    [
        (["--can-interface", "virtual"], "can_interface", "virtual"),
        (["--can-interface", "socketcan"], "can_interface", "socketcan"),
        (["--float-format", "float32"], "float_format", "float32"),
        (["--float-format", "float64"], "float_format", "float64"),
        ([], "float_format", "float32"),
        ([], "transport", "memory"),
        (["--link", "timed"], "link", "timed"),
    ],
)
def test_every_documented_choice_is_taken(flags, key, value):
    assert getattr(_parser().parse_args(flags), key) == value


def test_link_flags_override_only_what_they_name_of_the_tasks_link_section():
    task = load_task(TASK).with_overrides(link=LinkSettings("timed", latency_s=0.01, seed=4))
    args = _parser().parse_args(["--loss", "0.1"])
    link = with_link_flags(args, task).link
    assert (link.kind, link.latency_s, link.seed, link.loss) == ("timed", 0.01, 4, 0.1)
    unchanged = with_link_flags(_parser().parse_args([]), task)
    assert unchanged.link == task.link
