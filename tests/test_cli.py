"""The command line as a user meets it: version, help, names, progress, robots, locks.

Bad input has its own table in tests/test_bad_input.py.
"""

from __future__ import annotations

import argparse
import io
import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

import evtele
import evtele.cli as cli
from evtele.cli import build_parser, main
from evtele.errors import EvteleError
from evtele.robot import SHIPPED_ROBOTS_DIR, quick_scope

ROOT = Path(__file__).resolve().parent.parent
PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"


def _subparsers(ap: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in ap._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_version_in_process_and_as_module(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"evtele {evtele.__version__}"
    r = subprocess.run(
        [sys.executable, "-m", "evtele", "--version"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and r.stdout.strip() == f"evtele {evtele.__version__}", r.stderr


def test_bare_evtele_prints_help_and_one_clear_error_line(capsys):
    assert main([]) == 2
    err = capsys.readouterr().err
    assert "usage: evtele" in err and "reproduce" in err
    assert err.strip().splitlines()[-1] == (
        "evtele: error: give a command, e.g. 'evtele demo' or 'evtele run'"
    )


def test_every_flag_has_help_and_shows_its_default():
    for name, p in _subparsers(build_parser()).items():
        text = p.format_help()
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            assert a.help, f"evtele {name} {a.option_strings or a.dest} has no help"
            if a.option_strings and not a.required and not isinstance(a.default, bool):
                assert "default" in (p._get_formatter()._get_help_string(a) or ""), (
                    f"evtele {name} {a.option_strings[0]} does not show its default"
                )
        assert "(default: 0)" in text or name in ("robots", "replay", "plot", "keygen"), name


def test_seed_is_the_name_everywhere_and_seed0_still_works():
    subs = _subparsers(build_parser())
    for name in ("run", "demo", "sweep", "reproduce"):
        assert "--seed" in subs[name]._option_string_actions, name
    a = subs["sweep"].parse_args(
        ["--task", "t", "--param", "delta_est", "--values", "1"] + ["--out", "o", "--seed0", "7"]
    )
    b = subs["sweep"].parse_args(
        ["--task", "t", "--param", "delta_est", "--values", "1"] + ["--out", "o", "--seed", "7"]
    )
    assert a.seed0 == b.seed0 == 7


def test_a_command_line_value_is_blamed_on_the_command_line(capsys):
    assert main(["run", "--delta-est", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--delta-est -1" in err and "command line" in err and "reach.toml" not in err


def test_data_bitrate_with_can_fd_is_accepted(tmp_path, capsys):
    argv = ["run", "--duration", "0.05", "--can-fd", "--bitrate", "1M", "--data-bitrate", "5M"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert (s["fd"], s["bitrate"], s["data_bitrate"]) == (True, 1_000_000, 5_000_000)


def test_robots_are_marked_from_their_descriptions_as_full_loading_finds():
    listed = [
        ln.strip()
        for ln in (ROOT / "tests" / "robots_in_scope.txt").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    quick = quick_scope()
    assert sorted(n for n, why in quick.items() if why is None) == sorted(listed)
    assert quick["solo12"] == "free-flyer base"


def test_robots_command_marks_scope_without_loading(capsys, monkeypatch):
    import evtele.robot

    def no_loading(*a, **k):
        raise AssertionError("evtele robots loaded a robot")

    monkeypatch.setattr(evtele.robot, "load_robot", no_loading)
    assert main(["robots"]) == 0
    lines = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines() if ln[:2] == "  "}
    assert lines["ur5"].endswith("in scope")
    assert "out: free-flyer base" in lines["solo12"]
    assert "out: joint" in lines["double_pendulum_continuous"]
    assert lines["two_link_arm"].endswith("in scope")


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_only_on_a_terminal_for_long_episodes_unless_quiet(monkeypatch):
    from evtele.sim.task import load_task

    task = load_task(PAPER)  # 20 s
    loud, quiet = argparse.Namespace(quiet=False), argparse.Namespace(quiet=True)
    assert cli._progress(task, loud, io.StringIO()) is None  # not a terminal
    assert cli._progress(task, quiet, _Tty()) is None
    assert cli._progress(task.with_overrides(duration_s=1.0), loud, _Tty()) is None
    stream = _Tty()
    bar = cli._progress(task, loud, stream)
    assert bar is not None and bar.total == task.n_steps
    bar.close()
    # the bar follows the episode loop's on_step callback
    monkeypatch.setattr(cli, "PROGRESS_MIN_S", 0.0)
    monkeypatch.setattr(cli, "PROGRESS_MININTERVAL_S", 0.0)
    monkeypatch.setattr(sys, "stderr", stream)
    res = cli._run_with_progress(task.with_overrides(duration_s=0.2), 0, loud)
    assert res.summary["n_steps"] == 20
    assert "20/20" in stream.getvalue()


def test_viz_wait_sees_a_browser_connection():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    port = srv.getsockname()[1]
    viewer = argparse.Namespace(url=f"http://127.0.0.1:{port}/static/")
    try:
        assert cli._connections_to(port) == 0
        client = socket.create_connection(("127.0.0.1", port))
        conn, _ = srv.accept()
        assert cli._connections_to(port) >= 1
        assert cli._wait_for_browser(viewer, stdin=io.StringIO(), poll_s=0.01) == "browser"
        client.close()
        conn.close()
    finally:
        srv.close()


def test_a_failed_can_run_leaves_no_can_log(tmp_path, monkeypatch, capsys):
    import evtele.sim.episode as ep

    def broken(setup, on_step=None):
        # the CAN transport has opened its live log by now
        raise EvteleError("the bus went away")

    monkeypatch.setattr(ep, "run_closed_loop", broken)
    out = tmp_path / "o"
    assert main(["run", "--duration", "0.1", "--transport", "can", "--out", str(out)]) == 2
    assert "the bus went away" in capsys.readouterr().err
    assert not out.exists()
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["run", "--duration", "0.1", "--transport", "can", "--out", str(out)]) == 2
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def _sweep(out: Path, *extra: str) -> list[str]:
    return ["sweep", "--task", str(PAPER), "--param", "delta_est", "--values", "1"] + [
        "--runs",
        "1",
        "--duration",
        "0.1",
        "--jobs",
        "1",
        "--no-progress",
        "--out",
        str(out),
        *extra,
    ]


def test_a_sweep_folder_is_locked_while_a_sweep_runs(tmp_path, capsys):
    from evtele.experiments.folder_lock import claim_folder

    out = tmp_path / "s"
    with claim_folder(out):
        assert main(_sweep(out)) == 2
    err = capsys.readouterr().err
    assert "in use by another sweep" in err and len(err.strip().splitlines()) == 1
    assert not (out / "episodes").exists()
    assert main(_sweep(out)) == 0  # released


def test_a_sweep_of_another_task_into_the_same_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(_sweep(out)) == 0
    before = sorted(p.name for p in (out / "episodes").iterdir())
    assert main(_sweep(out, "--duration", "0.2")) == 2  # another task configuration
    assert "another task configuration" in capsys.readouterr().err
    assert sorted(p.name for p in (out / "episodes").iterdir()) == before


def test_replay_and_plot_default_into_the_episode_folder(tmp_path, capsys):
    d = tmp_path / "ep"
    assert main(["run", "--duration", "0.3", "--out", str(d)]) == 0
    assert main(["replay", str(d)]) == 0
    assert main(["plot", str(d)]) == 0
    html, png = d / "replay.html", d / "episode.png"
    assert html.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    out = capsys.readouterr().out
    assert f"wrote {html}" in out and f"wrote {png}" in out


def test_run_summary_splits_the_final_error_with_units(tmp_path, capsys):
    assert main(["run", "--duration", "0.3"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if "position / velocity" in ln)
    q, v = line.split()[-5], line.split()[-2]
    assert line.endswith("rad/s") and float(q) > 0 and float(v) > 0
    assert "realised cost (9)" in out


@pytest.mark.parametrize("flag", ["--help"])
def test_help_exits_0_for_every_command(flag, capsys):
    for name in _subparsers(build_parser()):
        assert main([name, flag]) == 0
        assert "default" in capsys.readouterr().out or name in ("robots", "keygen")


def test_reproduce_exit_code_follows_the_kind_of_check_not_its_wording(monkeypatch, tmp_path):
    import evtele.experiments.reproduce as rp
    from evtele.experiments.report import Check

    def returning(checks):
        stats = argparse.Namespace(total=1, skipped=0, ran=1)
        res = argparse.Namespace(stats=stats, checks=checks, files={"report": tmp_path / "r.md"})
        return lambda **kw: res

    argv = ["reproduce", "--out", str(tmp_path / "o")]
    cases = [
        # (checks, exit code)
        ([Check("A bound, reworded", "p", "m", False, "c", "bound")], 1),
        (
            [
                Check("A bound, reworded", "p", "m", True, "c", "bound"),
                Check("Fact 1 (in words only)", "p", "m", False, "c"),
            ],
            0,
        ),
        ([Check("Fact 1: no bound kind at all", "p", "m", True, "c")], 1),
    ]
    for checks, code in cases:
        monkeypatch.setattr(rp, "reproduce", returning(checks))
        assert main(argv) == code, checks
    with pytest.raises(ValueError, match="kind"):
        Check("x", "p", "m", True, "c", "fact")
