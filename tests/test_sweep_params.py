"""``--param KEY --values ...``: any task-file key, repeated into a grid, values checked
as a task file's, and aggregates that count failed episodes (n_runs, n_failed).

Fake episodes (no dynamics) that echo the task they were given, so that what
reached each episode can be asserted exactly.
"""

from __future__ import annotations

import json

import pytest
from test_experiments import fake_episode

from evtele.cli import main as cli_main
from evtele.errors import ConfigError
from evtele.experiments.reproduce import short_horizon
from evtele.experiments.store import EpisodeKey
from evtele.experiments.sweep import parse_axis, resolve_param, run_sweep, variant_task
from evtele.experiments.tables import read_csv
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.task import load_task

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


@pytest.fixture(scope="module")
def task():
    return short_horizon(load_task(PAPER), 2.0)


def echo_episode(task, seed, out_dir=None):
    """fake_episode whose summary also says what the task held."""
    res = fake_episode(task, seed, out_dir)
    res.summary["final_error"] = float(task.measurement_std[0])
    res.summary["realized_cost"] = 1.0 if task.divergence == "kl_reversed" else 0.0
    res.summary["duration_seen"] = task.duration_s
    return res


def failing_at_002(task, seed, out_dir=None):
    if task.measurement_std[0] == 0.02 and seed == 1:
        raise RuntimeError("diverged")
    return echo_episode(task, seed, out_dir)


def test_param_names_resolve_to_dotted_task_keys():
    assert resolve_param("delta_est") == "triggers.delta_est"  # the old spelling
    assert resolve_param("noise.measurement_std") == "noise.measurement_std"
    assert resolve_param("measurement_std") == "noise.measurement_std"  # unique bare key
    with pytest.raises(ConfigError, match="did you mean 'noise.measurement_std'"):
        resolve_param("noise.measurment_std")
    ax = parse_axis("noise.measurement_std", "0.01, [0.01, 0.02]")
    assert ax.values == (0.01, [0.01, 0.02])
    assert parse_axis("triggers.divergence", "kl,kl_reversed").values == ("kl", "kl_reversed")
    assert parse_axis("wire.float_format", '"float64"').values == ("float64",)
    with pytest.raises(ConfigError, match="appears twice"):
        parse_axis("control.replan_period_s", "1,1")


def test_variant_task_checks_values_as_a_task_file_and_keeps_overrides(task):
    v = variant_task(task, {"noise.measurement_std": 0.02, "triggers.divergence": "kl_reversed"})
    assert v.measurement_std == (0.02, 0.02) and v.divergence == "kl_reversed"
    assert v.duration_s == task.duration_s == 2.0  # the short horizon stays
    assert v.noise_windows == task.noise_windows
    with pytest.raises(ConfigError, match="noise.measurement_std: must be > 0"):
        variant_task(task, {"noise.measurement_std": -1.0})
    with pytest.raises(ConfigError, match="has 3 values"):
        variant_task(task, {"noise.measurement_std": [0.1, 0.2, 0.3]})
    with pytest.raises(ConfigError, match="triggers.divergence: 'nope' is unknown"):
        variant_task(task, {"triggers.divergence": "nope"})
    with pytest.raises(ConfigError, match="must be a number"):
        variant_task(task, {"control.replan_period_s": "soon"})


def test_a_grid_of_two_axes_runs_every_point_with_its_task(tmp_path, task):
    res = run_sweep(
        task,
        axes=[("noise.measurement_std", "0.01,0.02"), ("delta_est", "1,5")],
        runs=3,
        out_dir=tmp_path,
        jobs=1,
        progress=False,
        episode_fn=echo_episode,
    )
    assert (res.stats.total, res.stats.ran) == (12, 12)
    rows = read_csv(tmp_path / "results.csv")
    assert list(rows[0])[:3] == ["noise.measurement_std", "delta_est", "delta_ctrl"]
    # each episode ran the task of its grid point
    assert all(r["final_error"] == r["noise.measurement_std"] for r in rows)
    assert {(r["noise.measurement_std"], r["delta_est"]) for r in rows} == {
        (m, d) for m in (0.01, 0.02) for d in (1.0, 5.0)
    }
    agg = read_csv(tmp_path / "aggregated.csv")
    assert [(a["noise.measurement_std"], a["delta_est"]) for a in agg] == [
        (0.01, 1.0), (0.01, 5.0), (0.02, 1.0), (0.02, 5.0)
    ]  # fmt: skip
    assert all(a["n_runs"] == 3 and a["n_failed"] == 0 for a in agg)
    # the record says which params made it; the thresholds stay in the key's own fields
    recs = [json.loads(p.read_text()) for p in (tmp_path / "episodes").glob("*.json")]
    assert len(recs) == 12
    assert all(set(r["key"]) == {"delta_est", "delta_ctrl", "seed", "params"} for r in recs)
    assert {r["key"]["params"]["noise.measurement_std"] for r in recs} == {0.01, 0.02}
    # resume: nothing reruns; a new value adds only its own episodes
    again = run_sweep(
        task,
        axes=[("noise.measurement_std", "0.01,0.02,0.03"), ("delta_est", "1,5")],
        runs=3,
        out_dir=tmp_path,
        jobs=1,
        progress=False,
        episode_fn=echo_episode,
    )
    assert (again.stats.skipped, again.stats.ran) == (12, 6)


def test_failed_episodes_are_counted_not_dropped(tmp_path, task, capsys):
    res = run_sweep(
        task,
        "noise.measurement_std",
        [0.01, 0.02],
        runs=3,
        out_dir=tmp_path,
        jobs=1,
        progress=False,
        episode_fn=failing_at_002,
    )
    assert len(res.stats.failed) == 1
    a01, a02 = res.aggregated[0.01], res.aggregated[0.02]
    assert (a01["n_runs"], a01["n_failed"]) == (3, 0)
    assert (a02["n_runs"], a02["n_failed"]) == (2, 1)
    agg = read_csv(tmp_path / "aggregated.csv")
    assert [(a["n_runs"], a["n_failed"]) for a in agg] == [(3, 0), (2, 1)]


def test_a_point_whose_every_run_failed_still_has_a_row(tmp_path, task):
    def key_rows():
        return read_csv(tmp_path / "aggregated.csv")

    res = run_sweep(
        task,
        "noise.measurement_std",
        [0.02],
        runs=1,
        seed0=1,
        out_dir=tmp_path,
        jobs=1,
        progress=False,
        episode_fn=failing_at_002,
    )
    assert res.aggregated[0.02]["n_runs"] == 0 and res.aggregated[0.02]["n_failed"] == 1
    assert [(r["n_runs"], r["n_failed"], r["R_est_mean"]) for r in key_rows()] == [(0, 1, "")]


def test_sweep_cli_grid_robot_and_table(tmp_path, capsys, monkeypatch):
    import evtele.experiments.runner as runner

    real = runner.run_episodes

    def with_echo(*a, **kw):
        kw["episode_fn"] = failing_at_002
        return real(*a, **kw)

    monkeypatch.setattr("evtele.experiments.sweep.run_episodes", with_echo)
    argv = ["sweep", "--robot", "two_link_arm", "--duration", "1", "--runs", "2",
            "--param", "noise.measurement_std", "--values", "0.01,0.02",
            "--param", "triggers.divergence", "--values", "kl,kl_reversed",
            "--jobs", "1", "--no-progress", "--out", str(tmp_path)]  # fmt: skip
    assert cli_main(argv) == 1  # one episode failed
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("  ")]
    assert "runs" in lines[0] and "failed" in lines[0] and "noise.measurement_std" in lines[0]
    body = [ln.split() for ln in lines[1:5]]
    assert [(b[0], b[1], b[2], b[3]) for b in body] == [
        ("0.01", "kl", "2", "0"), ("0.01", "kl_reversed", "2", "0"),
        ("0.02", "kl", "1", "1"), ("0.02", "kl_reversed", "1", "1"),
    ]  # fmt: skip
    rows = read_csv(tmp_path / "results.csv")
    assert {r["realized_cost"] for r in rows if r["triggers.divergence"] == "kl_reversed"} == {1.0}


@pytest.mark.parametrize(
    "extra,msg",
    [
        (["--param", "noise.measurment_std", "--values", "1"], "did you mean"),
        (["--param", "noise.measurement_std", "--values", "0"], "must be > 0"),
        (["--param", "control.law", "--values", "psychic"], "control.law"),
        (["--param", "delta_est"], "in pairs"),
        (["--param", "delta_est", "--values", "1", "--param", "delta_est", "--values", "2"],
         "given twice"),
        (["--param", "delta_est", "--values", "1", "--scheduler", "local:0"], "local:N"),
    ],
)  # fmt: skip
def test_sweep_param_errors_are_one_line(tmp_path, capsys, extra, msg):
    argv = ["sweep", "--task", str(PAPER), "--out", str(tmp_path), *extra]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err and err.startswith("evtele: error:"), err
    assert not (tmp_path / "episodes").exists()


def test_keys_with_params_have_their_own_stem_and_old_keys_keep_theirs():
    old = EpisodeKey(2.0, 1e-6, 3)
    assert old.stem == "de2.0_dc1e-06_s00003" and old.as_dict() == {
        "delta_est": 2.0, "delta_ctrl": 1e-6, "seed": 3
    }  # fmt: skip
    a = EpisodeKey(2.0, 1e-6, 3, {"noise.measurement_std": 0.02})
    b = EpisodeKey(2.0, 1e-6, 3, {"noise.measurement_std": 0.01})
    assert a.stem != b.stem and a.stem.startswith(old.stem + "_p")
    assert EpisodeKey(**a.as_dict()) == a and hash(EpisodeKey(**a.as_dict())) == hash(a)
    assert sorted([a, old, b]) == [old, b, a]
