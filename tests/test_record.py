"""The episode record (evtele/sim/record.py) is what the writer writes, the viewer reads
and the README documents: a real episode is compared with it in both directions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evtele.errors import EvteleError
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim import record
from evtele.sim.episode import EpisodeResult, run_episode, write_episode
from evtele.sim.task import load_task
from evtele.viz.episode_log import EpisodeFileError, load_episode

ROOT = Path(__file__).resolve().parent.parent
PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


@pytest.fixture(scope="module", params=["memory", "can"])
def episode(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"ep_{request.param}")
    task = load_task(PAPER).with_overrides(duration_s=0.3, replan_period_s=0.1)
    res = run_episode(task, 1, transport=request.param, out_dir=out)
    return res, out


def test_every_written_array_is_in_the_record_and_back(episode):
    res, out = episode
    with np.load(out / "episode.npz") as z:
        written = set(z.files)
        assert record.check_arrays({k: z[k] for k in z.files}) == []
    known = {f.name for f in record.EPISODE_ARRAYS}
    assert written - known == set(), f"arrays not in evtele/sim/record.py: {written - known}"
    assert known - written == set(), f"record arrays the writer lacks: {known - written}"
    for f in record.EPISODE_ARRAYS:
        assert str(res.arrays[f.name].dtype) == f.dtype, f.name


def test_every_summary_key_is_in_the_record_and_back(episode):
    _, out = episode
    s = json.loads((out / "summary.json").read_text())
    assert record.check_summary(s) == []
    known = {f.name for f in record.SUMMARY_KEYS}
    assert set(s) - known == set(), f"summary keys not in evtele/sim/record.py: {set(s) - known}"


def test_the_readme_tables_are_generated_from_the_record():
    text = (ROOT / "README.md").read_text()
    assert record.update_readme(text) == text, "run: python -m evtele.sim.record README.md"
    for which, (begin, _) in record.README_MARKERS.items():
        assert begin in text, which


def test_the_writer_refuses_an_array_of_the_wrong_shape(episode, tmp_path):
    res, _ = episode
    arrays = dict(res.arrays)
    arrays["x_hat"] = arrays["x_hat"][:, :1]
    with pytest.raises(EvteleError, match="'x_hat' has shape"):
        write_episode(EpisodeResult(arrays, res.summary), tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
    del arrays["x_hat"]
    assert record.check_arrays(arrays) == ["array 'x_hat' [K, nx] is missing"]


def test_an_unknown_extra_array_does_not_break_the_writer_or_the_reader(episode, tmp_path):
    res, _ = episode
    arrays = {**res.arrays, "link_delay_s": np.zeros(3)}
    write_episode(EpisodeResult(arrays, res.summary), tmp_path / "extra")
    assert load_episode(tmp_path / "extra").n_steps == 30


def test_the_viewer_reads_shapes_from_the_record(episode, tmp_path):
    res, out = episode
    with np.load(out / "episode.npz") as z:
        a = {k: z[k] for k in z.files}
    a["gamma_ctrl"] = a["gamma_ctrl"][:-1]
    d = tmp_path / "short"
    d.mkdir()
    np.savez(d / "episode.npz", **a)
    with pytest.raises(
        EpisodeFileError, match=r"'gamma_ctrl' has shape \(2,\), expected \(3,\) = \[C\]"
    ):
        load_episode(d)


def test_summary_types_are_checked():
    s = {f.name: 0 for f in record.SUMMARY_KEYS}
    problems = record.check_summary(s)
    assert any("'fact1_ok' is int, expected bool" in p for p in problems)
    assert any("'task' is int, expected str" in p for p in problems)
    assert not any("'R_est'" in p for p in problems)  # an int is a JSON number
