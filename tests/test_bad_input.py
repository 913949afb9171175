"""Bad input is refused before any work starts: exit 2, one line on stderr, nothing written.

A table of command lines (run in-process through :func:`evtele.cli.main`) and
task files. Every case must return 2, print exactly one line that starts with
``evtele: error:`` and contains the case's needle (what names the problem),
print no traceback, and leave the output path it was given untouched. A case
that slipped through validation would start an episode: the run cases carry a
short ``--duration`` so that such a slip fails fast, on the exit code.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from evtele.cli import main
from evtele.robot import SHIPPED_ROBOTS_DIR

PAPER = (SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml").read_text()
URDF = (SHIPPED_ROBOTS_DIR / "two_link_arm" / "two_link_arm.urdf").read_text()


def _sub(pattern: str, repl: str, text: str = PAPER) -> str:
    out, n = re.subn(pattern, repl, text, count=1, flags=re.M)
    assert n == 1, pattern
    return out


def _urdf_task(name: str) -> str:
    return _sub(r"^model = .*$", f'model = "{name}.urdf"')


# name -> (task file text or bytes, needle of the error)
TASKS: dict[str, tuple[str | bytes, str]] = {
    "not_toml": ("[task\nname = 1", "not valid TOML"),
    "not_utf8": (PAPER.encode() + b"\n# \xff\xfe caf\xe9\n", "not UTF-8"),
    "latin1_name": (_sub(r"^name = .*$", 'name = "caf\xe9"').encode("latin-1"), "not UTF-8"),
    "empty": ("", "task.name"),
    "unknown_section": (PAPER + "\n[extra]\nx = 1\n", "unknown section"),
    "misspelt_key": (_sub(r"^delta_est = ", "delta_ets = "), "did you mean"),
    "missing_ts": (_sub(r"^ts_s = .*$", ""), "robot.ts_s"),
    "missing_x0": (_sub(r"^x0 = .*$", ""), "scenario.x0"),
    "string_ts": (_sub(r"^ts_s = .*$", 'ts_s = "fast"'), "robot.ts_s"),
    "bool_duration": (_sub(r"^duration_s = .*$", "duration_s = true"), "duration_s"),
    "zero_ts": (_sub(r"^ts_s = .*$", "ts_s = 0.0"), "robot.ts_s"),
    "nan_ts": (_sub(r"^ts_s = .*$", "ts_s = nan"), "robot.ts_s"),
    "inf_ts": (_sub(r"^ts_s = .*$", "ts_s = inf"), "robot.ts_s"),
    "negative_duration": (_sub(r"^duration_s = .*$", "duration_s = -1.0"), "duration_s"),
    "nan_duration": (_sub(r"^duration_s = .*$", "duration_s = nan"), "duration_s"),
    "inf_duration": (_sub(r"^duration_s = .*$", "duration_s = inf"), "duration_s"),
    "huge_duration": (_sub(r"^duration_s = .*$", "duration_s = 1e12"), "GB"),
    "tiny_duration": (_sub(r"^duration_s = .*$", "duration_s = 1e-5"), "shorter than one step"),
    "x0_short": (_sub(r"^x0 = .*$", "x0 = [0.0, 0.0]"), "scenario.x0"),
    "x0_nan": (_sub(r"^x0 = .*$", "x0 = [nan, 0.0, 0.0, 0.0]"), "scenario.x0"),
    "x0_inf": (_sub(r"^x0 = .*$", "x0 = [0.0, inf, 0.0, 0.0]"), "scenario.x0"),
    "x0_string": (_sub(r"^x0 = .*$", 'x0 = ["a", 0.0, 0.0, 0.0]'), "scenario.x0"),
    "goal_past_limit": (_sub(r"^x_goal = .*$", "x_goal = [20.0, 0.0, 0.0, 0.0]"), "URDF limits"),
    "start_past_limit": (_sub(r"^x0 = .*$", "x0 = [0.0, -13.0, 0.0, 0.0]"), "URDF limits"),
    "goal_nan": (_sub(r"^x_goal = .*$", "x_goal = [0.0, 0.0, nan, 0.0]"), "scenario.x_goal"),
    "process_std_negative": (_sub(r"^process_std = .*$", "process_std = -1e-4"), "process_std"),
    "process_std_nan": (_sub(r"^process_std = .*$", "process_std = nan"), "process_std"),
    "process_std_dim": (_sub(r"^process_std = .*$", "process_std = [1e-4, 1e-4]"), "process_std"),
    "measurement_std_zero": (
        _sub(r"^measurement_std = .*$", "measurement_std = 0.0"),
        "measurement_std",
    ),
    "initial_std_inf": (_sub(r"^initial_std = .*$", "initial_std = inf"), "initial_std"),
    "measurement_unknown": (
        _sub(r"^measurement = .*$", 'measurement = "camera"'),
        "noise.measurement",
    ),
    "window_start_nan": (_sub(r"^start_s = .*$", "start_s = nan"), "start_s"),
    "window_end_inf": (_sub(r"^end_s = .*$", "end_s = inf"), "end_s"),
    "window_scale_nan": (_sub(r"^scale = .*$", "scale = nan"), "scale"),
    "window_scale_negative": (_sub(r"^scale = .*$", "scale = -2.0"), "scale"),
    "window_backwards": (_sub(r"^end_s = .*$", "end_s = 1.0"), "before start_s"),
    "window_start_negative": (_sub(r"^start_s = .*$", "start_s = -1.0"), "start_s"),
    "window_unknown_key": (_sub(r"^robot_knows = .*$", "robot_know = true"), "robot_know"),
    "window_missing_end": (_sub(r"^end_s = .*$", ""), "end_s"),
    "window_knows_string": (_sub(r"^robot_knows = .*$", 'robot_knows = "yes"'), "robot_knows"),
    "windows_not_list": (
        _sub(r"^\[\[noise.windows\]\]", "windows = 3\n[dummy_section_never]"),
        "noise",
    ),
    "control_weight_negative": (
        _sub(r"^control_weight = .*$", "control_weight = -1.0"),
        "control_weight",
    ),
    "terminal_weights_nan": (
        _sub(r"^terminal_weights = .*$", "terminal_weights = [nan, 1.0, 1.0, 1.0]"),
        "terminal_weights",
    ),
    "state_weights_negative": (
        PAPER.replace("[cost]\n", "[cost]\nstate_weights = -1.0\n"),
        "state_weights",
    ),
    "delta_est_negative": (_sub(r"^delta_est = .*$", "delta_est = -1.0"), "delta_est"),
    "delta_est_nan": (_sub(r"^delta_est = .*$", "delta_est = nan"), "delta_est"),
    "delta_est_inf": (_sub(r"^delta_est = .*$", "delta_est = inf"), "delta_est"),
    "delta_ctrl_negative": (_sub(r"^delta_ctrl = .*$", "delta_ctrl = -1e-6"), "delta_ctrl"),
    "divergence_unknown": (_sub(r"^divergence = .*$", 'divergence = "hellinger2"'), "divergence"),
    "replan_zero": (_sub(r"^replan_period_s = .*$", "replan_period_s = 0.0"), "replan_period_s"),
    "replan_nan": (_sub(r"^replan_period_s = .*$", "replan_period_s = nan"), "replan_period_s"),
    "law_unknown": (_sub(r"^law = .*$", 'law = "optimal"'), "control.law"),
    "integrator_unknown": (_sub(r"^integrator = .*$", 'integrator = "rk45"'), "integrator"),
    "max_iters_zero": (_sub(r"^max_iters = .*$", "max_iters = 0"), "max_iters"),
    "max_iters_float": (_sub(r"^max_iters = .*$", "max_iters = 2.5"), "max_iters"),
    "tol_nan": (PAPER.replace("[solver]\n", "[solver]\ntol_grad = nan\n"), "tol_grad"),
    "reg_negative": (PAPER.replace("[solver]\n", "[solver]\nreg_init = -1.0\n"), "reg_init"),
    "float_format_unknown": (
        _sub(r"^float_format = .*$", 'float_format = "float16"'),
        "float_format",
    ),
    "u_max_negative": (PAPER.replace("[robot]\n", "[robot]\nu_max = -1.0\n"), "u_max"),
    "u_max_nan": (PAPER.replace("[robot]\n", "[robot]\nu_max = nan\n"), "u_max"),
    "u_max_dim": (PAPER.replace("[robot]\n", "[robot]\nu_max = [1.0, 2.0, 3.0]\n"), "u_max"),
    "robot_unknown": (_sub(r"^model = .*$", 'model = "no_such_robot"'), "no_such_robot"),
    "robot_out_of_scope": (_sub(r"^model = .*$", 'model = "solo12"'), "solo12"),
    "urdf_missing": (_urdf_task("missing"), "does not exist"),
    "urdf_mass_nan": (_urdf_task("mass_nan"), "mass"),
    "urdf_mass_negative": (_urdf_task("mass_negative"), "mass"),
    "urdf_mass_text": (_urdf_task("mass_text"), "could not be parsed completely"),
    "urdf_limit_text": (_urdf_task("limit_text"), "could not be parsed completely"),
    "urdf_limit_inf": (_urdf_task("limit_inf"), "limit"),
    "urdf_inertia_nan": (_urdf_task("inertia_nan"), "inertia"),
    "urdf_origin_inf": (_urdf_task("origin_inf"), "origin"),
    "urdf_not_xml": (_urdf_task("not_xml"), "well-formed"),
    "urdf_no_robot": (_urdf_task("no_robot"), "no <robot>"),
    "urdf_bad_joint_type": (_urdf_task("bad_joint_type"), "could not be parsed"),
    "urdf_continuous": (_urdf_task("continuous"), "continuous"),
}

URDFS: dict[str, str] = {
    "mass_nan": re.sub(r'<mass value="[^"]*"', '<mass value="nan"', URDF, count=1),
    "mass_negative": re.sub(r'<mass value="[^"]*"', '<mass value="-1"', URDF, count=1),
    "mass_text": re.sub(r'<mass value="[^"]*"', '<mass value="heavy"', URDF, count=1),
    "limit_text": re.sub(r'lower="[^"]*"', 'lower="low"', URDF, count=1),
    "limit_inf": re.sub(r'upper="[^"]*"', 'upper="inf"', URDF, count=1),
    "inertia_nan": re.sub(r'izz="[^"]*"', 'izz="nan"', URDF, count=1),
    "origin_inf": re.sub(r'xyz="[^"]*"', 'xyz="0 inf 0"', URDF, count=1),
    "not_xml": URDF[: len(URDF) // 2],
    "no_robot": "<?xml version='1.0'?>\n<nothing/>\n",
    "bad_joint_type": re.sub(r'type="revolute"', 'type="hinge"', URDF, count=1),
    "continuous": re.sub(r'type="revolute"', 'type="continuous"', URDF, count=1),
}


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bad")
    for name, (text, _) in TASKS.items():
        p = d / f"{name}.toml"
        (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)
    for name, text in URDFS.items():
        (d / f"{name}.urdf").write_text(text)
    (d / "a_file").write_text("not a folder\n")
    (d / "a_folder").mkdir()
    (d / "empty_episode").mkdir()
    corrupt = d / "corrupt_episode"
    corrupt.mkdir()
    (corrupt / "episode.npz").write_bytes(b"PK\x03\x04 not a zip")
    (corrupt / "summary.json").write_text("{")
    return d


RUN = ["run", "--duration", "0.1"]
SWEEP = ["sweep", "--param", "delta_est", "--values", "1", "--runs", "1", "--duration", "0.1"]
OUT_CASES = {
    # {out} problems, valid for every command that writes a folder
    "out_is_file": ("{d}/a_file", "is a file"),
    "out_under_file": ("{d}/a_file/sub", "which is a file"),
    "out_under_file_deep": ("{d}/a_file/a/b/c", "which is a file"),
    "out_proc": ("/proc/evtele-out", "/proc"),
    "out_sys": ("/sys/evtele-out", "/sys"),
    "out_dev_null": ("/dev/null", "/dev"),
    "out_empty": ("", "give a folder name"),
    "out_blank": ("   ", "give a folder name"),
    "out_nul": ("{d}/x\0y", "NUL"),
    "out_too_long": ("{d}/" + "x" * 300, "cannot be written"),
}

# id -> (argv, needle); {d} is the folder of the files above, {o} a fresh output path
CASES: dict[str, tuple[list[str], str]] = {}
for name, (_, needle) in TASKS.items():
    CASES[f"run_task_{name}"] = ([*RUN, "--task", f"{{d}}/{name}.toml", "--out", "{o}"], needle)
    if name not in ("huge_duration", "tiny_duration", "negative_duration", "nan_duration"):
        CASES[f"sweep_task_{name}"] = (
            [*SWEEP, "--task", f"{{d}}/{name}.toml", "--out", "{o}"],
            needle,
        )
for name, (out, needle) in OUT_CASES.items():
    CASES[f"run_{name}"] = ([*RUN, "--out", out], needle)
    CASES[f"demo_{name}"] = (["demo", "--out", out], needle)
    CASES[f"sweep_{name}"] = (
        [*SWEEP, "--task", str(SHIPPED_ROBOTS_DIR / "two_link_arm/reach.toml"), "--out", out],
        needle,
    )
    CASES[f"reproduce_{name}"] = (["reproduce", "--runs", "1", "--out", out], needle)
    if name not in ("out_empty", "out_blank", "out_is_file"):  # an existing file: overwritten
        CASES[f"replay_html_{name}"] = (["replay", "{d}/a_folder", "--html", out], needle)

CASES.update(
    {
        # run: numbers on the command line name the flag, not the task file
        "run_delta_est_negative": ([*RUN, "--delta-est", "-1", "--out", "{o}"], "--delta-est -1"),
        "run_delta_est_nan": ([*RUN, "--delta-est", "nan", "--out", "{o}"], "--delta-est"),
        "run_delta_est_inf": ([*RUN, "--delta-est", "inf", "--out", "{o}"], "--delta-est"),
        "run_delta_est_text": ([*RUN, "--delta-est", "big", "--out", "{o}"], "--delta-est"),
        "run_delta_est_empty": ([*RUN, "--delta-est", "", "--out", "{o}"], "--delta-est"),
        "run_delta_ctrl_negative": (
            [*RUN, "--delta-ctrl", "-1e-6", "--out", "{o}"],
            "--delta-ctrl",
        ),
        "run_delta_ctrl_nan": ([*RUN, "--delta-ctrl", "nan", "--out", "{o}"], "--delta-ctrl"),
        "run_duration_zero": (["run", "--duration", "0", "--out", "{o}"], "--duration"),
        "run_duration_negative": (["run", "--duration", "-3", "--out", "{o}"], "--duration"),
        "run_duration_nan": (["run", "--duration", "nan", "--out", "{o}"], "--duration"),
        "run_duration_inf": (["run", "--duration", "inf", "--out", "{o}"], "--duration"),
        "run_duration_huge": (["run", "--duration", "1e13", "--out", "{o}"], "GB"),
        "run_duration_text": (["run", "--duration", "long", "--out", "{o}"], "--duration"),
        "run_seed_negative": ([*RUN, "--seed", "-1", "--out", "{o}"], "--seed"),
        "run_seed_float": ([*RUN, "--seed", "1.5", "--out", "{o}"], "--seed"),
        "run_seed_text": ([*RUN, "--seed", "abc", "--out", "{o}"], "--seed"),
        "run_law_unknown": ([*RUN, "--control-law", "best", "--out", "{o}"], "--control-law"),
        "run_task_missing": ([*RUN, "--task", "{d}/nope.toml", "--out", "{o}"], "does not exist"),
        "run_task_empty_name": ([*RUN, "--task", "", "--out", "{o}"], "--task"),
        "run_task_is_folder": ([*RUN, "--task", "{d}/a_folder", "--out", "{o}"], "does not exist"),
        "run_task_and_robot": (
            [*RUN, "--task", "{d}/empty.toml", "--robot", "ur5", "--out", "{o}"],
            "not both",
        ),
        "run_robot_unknown": ([*RUN, "--robot", "robbie", "--out", "{o}"], "robbie"),
        "run_robot_empty": ([*RUN, "--robot", "", "--out", "{o}"], "--robot"),
        "run_robot_free_flyer": ([*RUN, "--robot", "solo12", "--out", "{o}"], "solo12"),
        "run_robot_urdf_missing": ([*RUN, "--robot", "{d}/none.urdf", "--out", "{o}"], "exist"),
        "run_robot_urdf_mass_nan": ([*RUN, "--robot", "{d}/mass_nan.urdf", "--out", "{o}"], "mass"),
        "run_robot_urdf_mass_text": (
            [*RUN, "--robot", "{d}/mass_text.urdf", "--out", "{o}"],
            "parsed completely",
        ),
        "run_robot_urdf_not_xml": ([*RUN, "--robot", "{d}/not_xml.urdf", "--out", "{o}"], "XML"),
        "run_transport_unknown": ([*RUN, "--transport", "pigeon", "--out", "{o}"], "pigeon"),
        "run_bitrate_12": ([*RUN, "--bitrate", "12", "--out", "{o}"], "--bitrate 12"),
        "run_bitrate_zero": ([*RUN, "--bitrate", "0", "--out", "{o}"], "bit rate"),
        "run_bitrate_negative": ([*RUN, "--bitrate=-500k", "--out", "{o}"], "bit rate"),
        "run_bitrate_too_fast": ([*RUN, "--bitrate", "5M", "--out", "{o}"], "--bitrate"),
        "run_bitrate_text": ([*RUN, "--bitrate", "fast", "--out", "{o}"], "bit rate"),
        "run_bitrate_fraction": ([*RUN, "--bitrate", "1.5", "--out", "{o}"], "whole number"),
        "run_data_bitrate_without_fd": (
            [*RUN, "--data-bitrate", "4M", "--out", "{o}"],
            "--data-bitrate needs --can-fd",
        ),
        "run_data_bitrate_below_nominal": (
            [*RUN, "--can-fd", "--data-bitrate", "100k", "--out", "{o}"],
            "--data-bitrate",
        ),
        "run_data_bitrate_too_fast": (
            [*RUN, "--can-fd", "--data-bitrate", "50M", "--out", "{o}"],
            "--data-bitrate",
        ),
        "run_can_channel_without_can": (
            [*RUN, "--can-channel", "vcan0", "--out", "{o}"],
            "--transport can",
        ),
        "run_socketcan_without_channel": (
            [*RUN, "--transport", "can", "--can-interface", "socketcan", "--out", "{o}"],
            "--can-channel",
        ),
        "run_can_interface_unknown": (
            [*RUN, "--transport", "can", "--can-interface", "usb", "--out", "{o}"],
            "--can-interface",
        ),
        "run_float_format_unknown": ([*RUN, "--float-format", "f16", "--out", "{o}"], "float"),
        "run_viz_wait_without_viz": ([*RUN, "--viz-wait", "--out", "{o}"], "--viz-wait needs"),
        "run_unknown_flag": ([*RUN, "--colour", "red", "--out", "{o}"], "--colour"),
        "unknown_command": (["fly", "--out", "{o}"], "fly"),
        "demo_seed_negative": (["demo", "--seed", "-1", "--out", "{o}"], "--seed"),
        "demo_seed_text": (["demo", "--seed", "x", "--out", "{o}"], "--seed"),
        "demo_unknown_flag": (["demo", "--fast", "--out", "{o}"], "--fast"),
        # replay / plot: the episode folder, then the output file
        "replay_no_dir": (["replay", "{d}/nope", "--html", "{o}"], "does not exist"),
        "replay_empty_dir_name": (["replay", "", "--html", "{o}"], "does not exist"),
        "replay_dir_is_file": (["replay", "{d}/a_file", "--html", "{o}"], "does not exist"),
        "replay_empty_episode": (["replay", "{d}/empty_episode", "--html", "{o}"], "episode"),
        "replay_corrupt_episode": (["replay", "{d}/corrupt_episode", "--html", "{o}"], "episode"),
        "replay_html_empty": (["replay", "{d}/a_folder", "--html", ""], "file name"),
        "replay_html_is_folder": (["replay", "{d}/a_folder", "--html", "{d}"], "is a folder"),
        "plot_no_dir": (["plot", "{d}/nope", "--png", "{o}"], "does not exist"),
        "plot_dir_is_file": (["plot", "{d}/a_file", "--png", "{o}"], "does not exist"),
        "plot_empty_episode": (["plot", "{d}/empty_episode", "--png", "{o}"], "episode"),
        "plot_corrupt_episode": (["plot", "{d}/corrupt_episode", "--png", "{o}"], "episode"),
        "plot_png_empty": (["plot", "{d}/a_folder", "--png", ""], "file name"),
        "plot_png_is_folder": (["plot", "{d}/a_folder", "--png", "{d}"], "is a folder"),
        "plot_png_under_file": (["plot", "{d}/a_folder", "--png", "{d}/a_file/x.png"], "a file"),
        "plot_png_proc": (["plot", "{d}/a_folder", "--png", "/proc/x.png"], "/proc"),
        # sweep and reproduce numbers
        "sweep_values_text": ([*SWEEP[:4], "a", "--task", "{d}/empty.toml", "--out", "{o}"], "a"),
        "sweep_values_negative": (
            ["sweep", "--param", "delta_est", "--values", "-1", "--task", "x", "--out", "{o}"],
            ">= 0",
        ),
        "sweep_values_nan": (
            ["sweep", "--param", "delta_est", "--values", "nan", "--task", "x", "--out", "{o}"],
            "finite",
        ),
        "sweep_values_empty": (
            ["sweep", "--param", "delta_est", "--values", "", "--task", "x", "--out", "{o}"],
            "--values",
        ),
        "sweep_values_twice": (
            ["sweep", "--param", "delta_est", "--values", "1,1", "--task", "x", "--out", "{o}"],
            "twice",
        ),
        "sweep_param_unknown": (
            [
                "sweep",
                "--param",
                "nosuch.key",
                "--values",
                "1",
                "--task",
                str(SHIPPED_ROBOTS_DIR / "two_link_arm/reach.toml"),
                "--out",
                "{o}",
            ],
            "nosuch",
        ),
        "sweep_runs_zero": ([*SWEEP, "--runs", "0", "--task", "x", "--out", "{o}"], "--runs"),
        "sweep_jobs_negative": ([*SWEEP, "--jobs", "-2", "--task", "x", "--out", "{o}"], "--jobs"),
        "sweep_seed_negative": ([*SWEEP, "--seed", "-1", "--task", "x", "--out", "{o}"], "--seed"),
        "sweep_seed0_negative": (
            [*SWEEP, "--seed0", "-1", "--task", "x", "--out", "{o}"],
            "--seed",
        ),
        "sweep_duration_nan": (
            [*SWEEP, "--duration", "nan", "--task", "x", "--out", "{o}"],
            "--duration",
        ),
        "sweep_missing_out": ([*SWEEP, "--task", "x"], "--out"),
        "sweep_task_missing": ([*SWEEP, "--task", "{d}/nope.toml", "--out", "{o}"], "not exist"),
        "reproduce_runs_zero": (["reproduce", "--runs", "0", "--out", "{o}"], "--runs"),
        "reproduce_runs_text": (["reproduce", "--runs", "many", "--out", "{o}"], "--runs"),
        "reproduce_jobs_negative": (["reproduce", "--jobs", "-1", "--out", "{o}"], "--jobs"),
        "reproduce_seed_negative": (["reproduce", "--seed", "-5", "--out", "{o}"], "--seed"),
        "reproduce_duration_negative": (
            ["reproduce", "--duration", "-1", "--out", "{o}"],
            "--duration",
        ),
        "reproduce_duration_inf": (
            ["reproduce", "--duration", "inf", "--out", "{o}"],
            "--duration",
        ),
    }
)


def test_the_table_is_large_enough():
    assert len(CASES) >= 150, len(CASES)


def _snapshot(d: Path) -> dict[str, int]:
    return {str(p): p.stat().st_size for p in d.rglob("*")}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_one_line_exit_2_nothing_written(case, files, tmp_path, capsys):
    argv_t, needle = CASES[case]
    out = tmp_path / "out"
    argv = [a.replace("{d}", str(files)).replace("{o}", str(out)) for a in argv_t]
    before = _snapshot(files)
    cwd = os.getcwd()
    os.chdir(tmp_path)  # a default output (out/demo, out/reproduce) would land here
    try:
        rc = main(argv)
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("evtele: error:"), err
    assert needle in lines[0], (needle, lines[0])
    assert not out.exists(), f"{out} was written"
    assert sorted(p.name for p in tmp_path.iterdir()) == [], list(tmp_path.iterdir())
    assert _snapshot(files) == before, "an input folder was changed"
