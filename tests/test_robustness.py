"""``evtele robustness``: the paper scenario over a lossy, delayed CAN bus (short horizon).

The full grid (5 losses x 4 latencies x 20 runs of 20 s) is measured in
docs/LINK.md; here a 0.6 s version checks what the command decides: which
episodes it runs and how, that its table is the mean of its records, that the
figure draws the table, and that a rerun resumes instead of recomputing.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from evtele.cli import main
from evtele.experiments.robustness import plot_robustness, robustness_rows, run_robustness


def test_the_grid_runs_each_point_on_its_link_and_tables_its_records(tmp_path):
    out = tmp_path / "rb"
    kw = dict(out_dir=out, runs=2, losses=(0.0, 0.2), latencies_s=(0.05,), duration_s=0.6, jobs=1)
    res, rows, csv_path, png = run_robustness(progress=False, **kw)
    assert res.stats.ran == 4 and not res.stats.failed
    by_point: dict[tuple[float, float], list[dict]] = {}
    for s in res.summaries:
        # each run on the timed link of its point, its draws seeded with its own seed
        assert s["link"] == "timed" and s["link_seed"] == s["seed"]
        by_point.setdefault((s["link_loss"], s["link_latency_s"]), []).append(s)
    assert sorted(by_point) == [(0.0, 0.05), (0.2, 0.05)]
    lossless, lossy = (by_point[p] for p in sorted(by_point))
    assert all(s["frames_lost"] == 0 for s in lossless)
    assert sum(s["frames_lost"] for s in lossy) > 0
    # the table is the mean over each point's records
    with open(csv_path) as f:
        table = list(csv.DictReader(f))
    assert len(table) == 2 == len(rows)
    for row, members in zip(table, (lossless, lossy), strict=True):
        assert int(row["n_runs"]) == 2
        assert float(row["R_est_mean"]) == pytest.approx(np.mean([s["R_est"] for s in members]))
        msgs = np.mean([s["n_est"] + s["n_ctrl"] for s in members])
        assert float(row["messages_mean"]) == pytest.approx(msgs)
        err = np.mean([s["final_error"] for s in members])
        assert float(row["final_error_mean"]) == pytest.approx(err)
    # the figure draws the table
    drawn = plot_robustness(rows, tmp_path / "again.png")
    assert png.is_file() and png.stat().st_size > 1000
    xs, ys = drawn["retransmissions"][0.05]
    assert xs == [0.0, 20.0]
    assert ys == pytest.approx([r["retransmissions_mean"] for r in rows])
    # a rerun resumes: nothing is computed again, the same table comes out
    res2, rows2, _, _ = run_robustness(progress=False, **kw)
    assert res2.stats.ran == 0 and res2.stats.skipped == 4
    assert json.dumps(rows2, sort_keys=True) == json.dumps(rows, sort_keys=True)
    assert robustness_rows(res2.summaries) == rows2


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--losses", "0,1.5"], "--losses: 1.5 is not a probability"),
        (["--latencies", "-0.01"], "--latencies must be finite and >= 0"),
        (["--runs", "0"], "--runs must be >= 1"),
    ],
)
def test_bad_robustness_flags_are_one_line_errors(flags, needle, capsys, tmp_path):
    assert main(["robustness", "--out", str(tmp_path / "o"), "--no-progress", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "o").exists()
