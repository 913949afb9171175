"""The ``evtele`` command line.

    evtele run [--task FILE | --robot NAME] [--delta-est F] [--delta-ctrl F] [--seed N]
               [--control-law predicted|estimated] [--out DIR] [--quiet]
               [--transport memory|can] [--can-fd] [--bitrate B] [--data-bitrate B]
               [--can-interface virtual|socketcan] [--can-channel CH] [--viz [--viz-wait]]
    evtele robots [--check]
    evtele demo [--out DIR] [--seed N]
    evtele replay DIR [--html FILE]
    evtele plot DIR [--png FILE]
    evtele sweep (--task FILE | --robot NAME) --param KEY --values V1,V2 [--param ...]
                 --runs 50 [--jobs N | --scheduler ADDRESS|local:N] --out DIR
    evtele reproduce [--runs 50] [--out DIR] [--scheduler ADDRESS|local:N]
    evtele --version          python -m evtele ...
    evtele keygen FILE

Every user error is one line on stderr (exit code 2), never a traceback, and is
found before any work starts: nothing is written.
"""

from __future__ import annotations

import argparse
import atexit
import gc
import math
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from evtele import __version__
from evtele.errors import ConfigError, EvteleError

__all__ = ["main", "entry", "build_parser"]

PAPER_TASK = "two_link_arm/reach.toml"
DESCRIPTION = (
    "evtele: event-based estimation and control for operating a robot over a "
    "bandwidth-limited link. 'evtele demo' runs the paper's scenario end to end."
)
#: Episodes at least this long (simulated seconds) get a progress bar on a terminal.
PROGRESS_MIN_S = 5.0
#: Bit rates a CAN controller can be set to: classic/nominal, and CAN FD's data phase.
NOMINAL_BITRATE_RANGE = (10_000, 1_000_000)
DATA_BITRATE_MAX = 12_000_000
DEFAULT_DATA_BITRATE = 2_000_000
PROGRESS_MININTERVAL_S = 0.1
_TASK_LINK = "the task's [link] value"
_NONE_DEFAULTS = {
    "float_format": "the task's [wire] float_format",
    "can_channel": "none",
    "latency": _TASK_LINK,
    "jitter": _TASK_LINK,
    "loss": _TASK_LINK,
    "burst_length": _TASK_LINK,
    "link_seed": _TASK_LINK,
}


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line, like evtele's own errors."""

    def error(self, message: str) -> NoReturn:
        print(f"evtele: error: {message}; see '{self.prog} --help'", file=sys.stderr)
        sys.exit(2)


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows every flag's default, except where there is none to show (None, a switch)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.default is None or isinstance(action.default, bool) or "default" in text:
            return action.help
        return super()._get_help_string(action)


# ------------------------------------------------------------- validation
def _finite(value: float | None, flag: str, *, minimum: float, strict: bool, key: str) -> None:
    if value is None:
        return
    ok = math.isfinite(value) and (value > minimum if strict else value >= minimum)
    if not ok:
        rel = ">" if strict else ">="
        raise ConfigError(
            f"{flag} {value:g}: must be a finite number {rel} {minimum:g} "
            f"(command line; overrides the task's {key})"
        )


def _check_seed(seed: int, flag: str = "--seed") -> None:
    if seed < 0:
        raise ConfigError(f"{flag} must be an integer >= 0, got {seed}")


def _check_run_overrides(args: argparse.Namespace) -> None:
    _finite(args.delta_est, "--delta-est", minimum=0, strict=False, key="triggers.delta_est")
    _finite(args.delta_ctrl, "--delta-ctrl", minimum=0, strict=False, key="triggers.delta_ctrl")
    _finite(args.duration, "--duration", minimum=0, strict=True, key="scenario.duration_s")
    _check_seed(args.seed)


def _check_bitrates(args: argparse.Namespace) -> None:
    lo, hi = NOMINAL_BITRATE_RANGE
    if not lo <= args.bitrate <= hi:
        raise ConfigError(
            f"--bitrate {args.bitrate}: a CAN bus runs at {lo // 1000} kbit/s to "
            f"{hi // 1_000_000} Mbit/s, e.g. 500k or 1M"
        )
    if args.data_bitrate is None:
        args.data_bitrate = DEFAULT_DATA_BITRATE
        return
    if not args.can_fd:
        raise ConfigError("--data-bitrate needs --can-fd (classic CAN has no data phase)")
    if not args.bitrate <= args.data_bitrate <= DATA_BITRATE_MAX:
        raise ConfigError(
            f"--data-bitrate {args.data_bitrate}: must lie between --bitrate "
            f"({args.bitrate}) and {DATA_BITRATE_MAX // 1_000_000} Mbit/s, e.g. 2M"
        )


def _task_from_args(args):
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.task import default_task, load_task

    _check_run_overrides(args)
    if args.task and args.robot:
        raise ConfigError("give either --task FILE or --robot NAME, not both")
    if args.task is not None and not args.task.strip():
        raise ConfigError("--task '': give a task file, e.g. robots/two_link_arm/reach.toml")
    if args.robot is not None and not args.robot.strip():
        raise ConfigError("--robot '': give a robot name; 'evtele robots' lists them")
    if args.task:
        p = Path(args.task)
        if not p.is_file() and (SHIPPED_ROBOTS_DIR / args.task).is_file():
            p = SHIPPED_ROBOTS_DIR / args.task
        task = load_task(p)
    elif args.robot:
        shipped = SHIPPED_ROBOTS_DIR / args.robot / "reach.toml"
        task = (
            load_task(shipped)
            if shipped.is_file() and not args.default_task
            else default_task(args.robot)
        )
    else:
        task = load_task(SHIPPED_ROBOTS_DIR / PAPER_TASK)
    return task.with_overrides(
        delta_est=args.delta_est,
        delta_ctrl=args.delta_ctrl,
        control_law=args.control_law,
        duration_s=args.duration,
        policy_encoding=getattr(args, "policy_encoding", None),
    )


def _transport_from_args(args, task) -> tuple[str, dict]:
    """Transport name and options; the wire's float format defaults to the task's."""
    from evtele.transport import TransportOptions, available_transports

    if args.transport not in available_transports():
        names = ", ".join(available_transports())
        raise ConfigError(f"--transport {args.transport!r} is unknown; available: {names}")
    _check_bitrates(args)
    if args.float_format is None:
        args.float_format = task.float_format
    opts = TransportOptions.from_args(args).kwargs()
    opts.pop("log_path", None)  # run_episode puts can.log into the output folder
    return args.transport, opts


def _progress(task, args: argparse.Namespace, stream: Any = None):
    """A tqdm bar over the episode's steps, or None: only on a terminal, unless --quiet,
    for episodes of at least :data:`PROGRESS_MIN_S` seconds."""
    stream = sys.stderr if stream is None else stream
    if getattr(args, "quiet", False) or task.duration_s < PROGRESS_MIN_S:
        return None
    isatty = getattr(stream, "isatty", None)
    if isatty is None or not isatty():
        return None
    from tqdm import tqdm

    return tqdm(
        total=task.n_steps,
        desc=task.name,
        unit="step",
        file=stream,
        leave=False,
        mininterval=PROGRESS_MININTERVAL_S,
    )


def _held(ok: bool) -> str:
    return "held" if ok else "VIOLATED"


def final_errors(arrays: dict) -> tuple[float, float]:
    """``|q_K - q_goal|`` (rad, m for a prismatic joint) and ``|v_K - v_goal|`` (rad/s, m/s)."""
    import numpy as np

    e = np.asarray(arrays["x_true"])[-1] - np.asarray(arrays["x_goal"])
    nq = e.shape[0] // 2  # nq == nv in scope
    return float(np.linalg.norm(e[:nq])), float(np.linalg.norm(e[nq:]))


def _print_summary(s: dict, out: Path | None, arrays: dict | None = None) -> None:
    rows = [
        ("task", s.get("task")),
        ("seed", s.get("seed")),
        ("transport", s.get("transport")),
        ("delta_est / delta_ctrl", f"{s['delta_est']:g} / {s['delta_ctrl']:g}"),
        ("estimates sent (R_est)", f"{s['n_est']} of {s['n_steps']} ({s['R_est']:.3f})"),
        ("policies sent (R_ctrl)", f"{s['n_ctrl']} of {s['n_decisions']} ({s['R_ctrl']:.3f})"),
        ("P_est / max d_est", f"{s['P_est']:.4g} / {s['max_d_est']:.4g}"),
        ("P_ctrl / max d_ctrl", f"{s['P_ctrl']:.4g} / {s['max_d_ctrl']:.4g}"),
        ("Fact 1 / Fact 2", f"{_held(s['fact1_ok'])} / {_held(s['fact2_ok'])}"),
        (
            "Fact 1 at settled steps",
            f"{_held(s.get('fact1_settled_ok', s['fact1_ok']))} ({s.get('settled_steps', '?')} "
            f"settled; max d_est in flight {s.get('max_d_est_in_flight', 0.0):.4g})",
        ),
        ("bytes est / ctrl", f"{s['bytes_est']} / {s['bytes_ctrl']}"),
        (
            "final error |x_K - x_goal|",
            f"{s['final_error']:.4g} (start-goal {s['start_goal_distance']:.4g})",
        ),
    ]
    if arrays is not None:
        eq, ev = final_errors(arrays)
        rows.append(("  position / velocity", f"{eq:.4g} rad / {ev:.4g} rad/s"))
    rows += [
        ("realised cost (9)", f"{s['realized_cost']:.6g}"),
        ("wall time", f"{s['wall_time_s']:.2f} s"),
    ]
    if s.get("bus_load") is not None:
        bus = "CAN FD" if s.get("fd") else "classic CAN"
        rate = f"{s.get('bitrate', 0) / 1e3:g} kbit/s"
        where = "measured on the bus" if s.get("transport") == "can" else "modelled"
        rows.append((f"bus load ({bus} {rate}, {where})", f"{100 * s['bus_load']:.1f} %"))
    if s.get("link") == "timed":
        rows += [
            (
                "link (timed)",
                f"latency {s.get('link_latency_s', 0):g} s, jitter {s.get('link_jitter_s', 0):g} s,"
                f" frame loss {s.get('link_loss', 0):g}, burst {s.get('link_burst_length', 1):g}",
            ),
            (
                "latency est / ctrl (mean, max)",
                f"{s['latency_est_s_mean']:.4f}, {s['latency_est_s_max']:.4f} / "
                f"{s['latency_ctrl_s_mean']:.3f}, {s['latency_ctrl_s_max']:.3f} s",
            ),
            (
                "lost frames / messages",
                f"{s['frames_lost']} / {s['messages_lost']} (retransmissions "
                f"{s['retransmissions']}, late policies {s['late_policies']})",
            ),
            (
                "desyncs found by the nodes",
                f"{s['desync_events']} ({s['desync_steps']} steps, longest "
                f"{s['desync_max_steps']}, unresolved {s['desync_unresolved']})",
            ),
            ("predictors agree at settled steps", s.get("predictors_agree")),
        ]
    for p in s.get("policies_sent", []):
        rows.append(
            (
                f"policy at k={p['k']}",
                f"{p['bytes']} B, bus time {1e3 * p['bus_time_s']:.2f} ms ({p['encoding']})",
            )
        )
    rows.append(("rejected messages", s.get("rejected", 0)))
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
    if out is not None:
        print(f"  results in {out}/ (episode.npz, summary.json)")


def _run_with_progress(task, seed: int, args, *, on_step=None, **kw):
    """``run_episode`` with a progress bar (see :func:`_progress`) fed by ``on_step``."""
    from evtele.sim.episode import run_episode

    bar = _progress(task, args)
    step = on_step
    if bar is not None:

        def step(k, *a):
            if on_step is not None:
                on_step(k, *a)
            bar.update(1)

    try:
        return run_episode(task, seed, on_step=step, **kw)
    finally:
        if bar is not None:
            bar.close()


def _wait_for_browser(viewer, stdin=None, poll_s: float = 0.2) -> str:
    """Block until a browser holds a connection to the viewer or Enter is pressed."""
    import select
    import time
    from urllib.parse import urlparse

    stdin = sys.stdin if stdin is None else stdin
    port = urlparse(viewer.url).port
    tty = hasattr(stdin, "fileno") and stdin.isatty()
    print(f"open {viewer.url} in a browser (or press Enter) to start", file=sys.stderr)
    while True:
        if port is not None and _connections_to(port) > 0:
            return "browser"
        if tty:
            ready, _, _ = select.select([stdin], [], [], poll_s)
            if ready:
                stdin.readline()
                return "enter"
        else:
            time.sleep(poll_s)


def _connections_to(port: int) -> int:
    """Established TCP connections to local ``port`` (Linux /proc/net/tcp; 0 elsewhere)."""
    n = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                next(f, None)
                for line in f:
                    parts = line.split()
                    local, state = parts[1], parts[3]
                    if state == "01" and int(local.rsplit(":", 1)[1], 16) == port:
                        n += 1
        except (OSError, ValueError, IndexError):
            continue
    return n


_WARNED_UNAUTHENTICATED = False


def _warn_unauthenticated() -> None:
    """Say once per process that a CAN run is not authenticated (issue 11)."""
    global _WARNED_UNAUTHENTICATED
    if not _WARNED_UNAUTHENTICATED:
        _WARNED_UNAUTHENTICATED = True
        print(
            "evtele: warning: this CAN run is unauthenticated: anyone on the bus can forge "
            "or replay messages; pass --key FILE (evtele keygen FILE) or --insecure",
            file=sys.stderr,
        )


def cmd_run(args) -> int:
    from evtele.sim.episode import GUARANTEE_VIOLATED_EXIT
    from evtele.transport.config import guarantees_held, with_link_flags

    task = _task_from_args(args)
    name, opts = _transport_from_args(args, task)
    task = with_link_flags(args, task, name)
    if args.viz_wait and not args.viz:
        raise ConfigError("--viz-wait needs --viz")
    key_file = args.key or task.security.get("key_file")
    if name == "can":  # issue 11: nothing on a bus may command an unbounded torque
        from evtele.security.plausibility import require_torque_limits

        require_torque_limits(task.load_robot())
        if key_file is None and not args.insecure:
            _warn_unauthenticated()
    if key_file is not None:
        from evtele.security.keys import load_key_file

        load_key_file(key_file)  # a bad key file fails before anything runs
    out = None if args.out is None else _check_out(args.out)
    on_step = None
    viewer = None
    if args.viz:
        from evtele.viz import LiveViewer

        robot = task.load_robot()
        import numpy as np

        viewer = LiveViewer(robot, np.asarray(task.x_goal), realtime=True)
        print(f"meshcat viewer at {viewer.url}", file=sys.stderr)
        if args.viz_wait:
            _wait_for_browser(viewer)

        def on_step(k, x_true, p_hat, p_check, est_sent, ctrl_sent):
            viewer.update(k, x_true, p_hat.mean, p_check.mean, est_sent, ctrl_sent)

    created = _NewFiles(out, ["can.log"] if name == "can" else [])
    try:
        res = _run_with_progress(
            task,
            args.seed,
            args,
            transport=name,
            transport_options=opts,
            out_dir=out,
            on_step=on_step,
            key_file=key_file,
        )
    except BaseException:
        created.remove()  # a failed run leaves nothing behind
        raise
    finally:
        if viewer is not None:
            if args.viz_wait and sys.stdin.isatty():
                print("press Enter to close the viewer", file=sys.stderr)
                sys.stdin.readline()
            viewer.close()
    _print_summary(res.summary, out, res.arrays)
    _link_warnings(res.summary)
    return 0 if guarantees_held(res.summary) else GUARANTEE_VIOLATED_EXIT


def _link_warnings(s: dict) -> None:
    load = s.get("bus_load")
    if load is not None and load > 1.0:
        print(
            f"evtele: warning: the bus load is {100 * load:.0f} %: the traffic does not fit "
            "the bus (use a faster bus or CAN FD, or larger thresholds)",
            file=sys.stderr,
        )
    period = s.get("replan_period_s")
    longest = s.get("max_bus_time_ctrl_msg_s", 0.0)
    if period and longest > period:
        print(
            f"evtele: warning: a policy needs {longest:.2f} s on the bus, longer than its "
            f"decision period of {period:g} s",
            file=sys.stderr,
        )


class _NewFiles:
    """Files (and the folder) a run would create, to remove them if it fails."""

    def __init__(self, out: Path | None, names: list[str]) -> None:
        self.out = out
        self.folder_new = out is not None and not out.exists()
        self.new = [] if out is None else [out / n for n in names if not (out / n).exists()]

    def remove(self) -> None:
        for f in self.new:
            try:
                f.unlink()
            except OSError:
                pass
        if self.folder_new and self.out is not None:
            try:
                self.out.rmdir()  # only if empty
            except OSError:
                pass


def _check_out(text: str, flag: str = "--out") -> Path:
    from evtele.outpaths import check_output_dir

    return check_output_dir(text, flag)


def cmd_demo(args) -> int:
    """The paper's scenario end to end: one episode, what it saved against periodic
    communication, its plot and replay, and where they are."""
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.task import load_task

    _check_seed(args.seed)
    out = _check_out(args.out)
    task = load_task(SHIPPED_ROBOTS_DIR / PAPER_TASK)
    print(f"evtele demo: {task.description}")
    res = _run_with_progress(task, args.seed, args, out_dir=out)
    s = res.summary
    _print_summary(s, out, res.arrays)
    periodic = _run_with_progress(
        task.with_overrides(delta_est=0.0, delta_ctrl=0.0), args.seed, args
    )
    p = periodic.summary
    print("  against periodic communication (delta_est = delta_ctrl = 0, same seed):")
    print(f"    estimates {s['n_est']} vs {p['n_est']}, policies {s['n_ctrl']} vs {p['n_ctrl']}")
    total, total_p = s["bytes_est"] + s["bytes_ctrl"], p["bytes_est"] + p["bytes_ctrl"]
    print(f"    bytes {total} vs {total_p} ({100 * (1 - total / total_p):.1f} % saved)")
    print(f"    realised cost (9) {s['realized_cost']:.4g} vs {p['realized_cost']:.4g}")
    eq, ev = final_errors(res.arrays)
    pq, pv = final_errors(periodic.arrays)
    print(f"    final position error {eq:.4g} vs {pq:.4g} rad")
    print(f"    final velocity error {ev:.4g} vs {pv:.4g} rad/s")
    if s.get("bus_load") is not None and p.get("bus_load") is not None:
        print(f"    modelled bus load {100 * s['bus_load']:.1f} % vs {100 * p['bus_load']:.1f} %")
    try:
        from evtele.viz import plot_episode, write_replay_html

        png = plot_episode(out, out / "episode.png")
        html = write_replay_html(out, out / "replay.html")
        print(f"  plot (paper Fig. 5 layout): {png}")
        print(f"  3D replay (open in a browser): {html}")
    except ImportError as err:  # the viz extras are dependencies, but say so if missing
        print(f"  (no plot or replay: {err})")
    return 0 if (s["fact1_ok"] and s["fact2_ok"]) else 1


def cmd_robots(args) -> int:
    from evtele.robot import available_robots, quick_scope, robot_scope
    from evtele.sim.task import find_tasks

    tasks = find_tasks()
    print("Task files (evtele run --task robots/<robot>/<task>.toml):")
    for robot, files in tasks.items():
        for f in files:
            print(f"  {robot}/{f.name}")
    print("Robots (evtele run --robot NAME; in scope: fixed base, revolute/prismatic joints):")
    robots = available_robots()
    erd = [n for n, src in robots.items() if src == "example-robot-data"]
    quick = {} if args.check else quick_scope(erd)
    for name, src in robots.items():
        if args.check:
            # Loading is the only sure test of scope, and takes up to seconds per robot:
            # print each line as soon as it is known.
            why = robot_scope([name])[name]
        elif src == "example-robot-data":
            why = quick[name]
        else:
            why = None  # shipped: the tests run every shipped robot
        mark = "in scope" if why is None else "out: " + why
        print(f"  {name:<28} {src:<20} {mark}", flush=True)
    if not args.check:
        print("(read from the robot descriptions; evtele robots --check loads each robot, ~1 min)")
    return 0


def _episode_dir(text: str) -> Path:
    d = Path(text)
    if not text.strip() or not d.is_dir():
        raise ConfigError(f"episode folder {text!r} does not exist; give the --out of a run")
    return d


def cmd_replay(args) -> int:
    from evtele.outpaths import check_output_file

    d = _episode_dir(args.dir)
    html = check_output_file(args.html if args.html is not None else d / "replay.html", "--html")
    from evtele.viz import write_replay_html

    path = write_replay_html(d, html)
    print(f"wrote {path}")
    return 0


def cmd_plot(args) -> int:
    from evtele.outpaths import check_output_file

    d = _episode_dir(args.dir)
    png = check_output_file(args.png if args.png is not None else d / "episode.png", "--png")
    from evtele.viz import plot_episode

    path = plot_episode(d, png)
    print(f"wrote {path}")
    return 0


def _check_sweep_numbers(args) -> None:
    if args.runs < 1:
        raise ConfigError(f"--runs must be >= 1, got {args.runs}")
    if args.jobs < 0:
        raise ConfigError(f"--jobs must be >= 0 (0 = all cores), got {args.jobs}")
    _check_seed(args.seed0, "--seed (or --seed0)")
    _finite(args.duration, "--duration", minimum=0, strict=True, key="scenario.duration_s")


def cmd_sweep(args) -> int:
    from evtele.experiments.folder_lock import claim_folder
    from evtele.experiments.sweep import sweep_main

    _check_sweep_numbers(args)
    _check_out(args.out)
    with claim_folder(args.out):  # the grid's tasks are checked by sweep_main
        return sweep_main(args)


def cmd_reproduce(args) -> int:
    from evtele.experiments.folder_lock import claim_folder
    from evtele.experiments.reproduce import reproduce_main

    _check_sweep_numbers(args)
    _check_out(args.out)
    with claim_folder(args.out):
        return reproduce_main(args)


def cmd_robustness(args) -> int:
    from evtele.experiments.folder_lock import claim_folder
    from evtele.experiments.robustness import markdown_table, run_robustness
    from evtele.experiments.sweep import parse_values

    _check_sweep_numbers(args)
    _check_out(args.out)
    losses = parse_values(args.losses, "--losses")
    lats = parse_values(args.latencies, "--latencies")
    for v in losses:
        if not 0.0 <= v < 1.0:
            raise ConfigError(f"--losses: {v} is not a probability in [0, 1)")
    for v in lats:
        if not (v >= 0.0 and math.isfinite(v)):
            raise ConfigError(f"--latencies: {v} is not a time >= 0 s")
    from evtele.experiments.reproduce import paper_task

    task = paper_task().with_overrides(policy_encoding=getattr(args, "policy_encoding", None))
    with claim_folder(args.out):
        res, rows, csv_path, png = run_robustness(
            task=task,
            out_dir=args.out,
            runs=args.runs,
            losses=losses,
            latencies_s=lats,
            duration_s=args.duration,
            classic=args.classic,
            jobs=args.jobs,
            seed0=args.seed0,
            progress=not args.no_progress,
            scheduler=args.scheduler,
        )
    st = res.stats
    print(
        f"robustness: {st.total} episodes ({st.skipped} skipped, {st.ran} run, "
        f"{len(st.failed)} failed) in {st.wall_s:.1f} s"
    )
    print(markdown_table(rows), end="")
    print(f"  {csv_path}, {png}")
    for key, err in st.failed:
        print(f"evtele: episode {key.stem} failed: {err.splitlines()[0]}", file=sys.stderr)
    held = all(r["fact1_settled_ok"] and r["predictors_agree"] for r in rows)
    return 0 if held and not st.failed else 1


# ------------------------------------------------------------------ parser
def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--task",
        help="task file (TOML), a path or relative to the shipped robots/ folder, e.g. "
        "two_link_arm/reach.toml (default: the paper's task)",
    )
    p.add_argument(
        "--robot", help="robot name or URDF path; uses its reach.toml, else a default task"
    )
    p.add_argument(
        "--default-task", action="store_true", help="with --robot: ignore shipped task files"
    )
    p.add_argument(
        "--delta-est", type=float, help="estimation threshold (12); 0 = periodic (default: task's)"
    )
    p.add_argument(
        "--delta-ctrl", type=float, help="control threshold (16); 0 = periodic (default: task's)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the episode's random generator")
    p.add_argument(
        "--control-law",
        choices=["predicted", "estimated"],
        help="input from the predicted (19) or the estimated (20) state (default: task's)",
    )
    p.add_argument("--duration", type=float, help="episode duration, s (default: task's)")
    _add_policy_encoding(p)


def _add_policy_encoding(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--policy-encoding",
        help="policy encoding: auto (default), full, knots16z, knots16z:0.03, ... "
        "(overrides the task's [wire] policy_encoding; see PROTOCOL.md section 19)",
    )


def _add_sweep_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=50, help="seeds per point")
    p.add_argument("--jobs", type=int, default=0, help="parallel processes (0 = all cores)")
    p.add_argument("--duration", type=float, help="override the task duration, s (default: task's)")
    p.add_argument(
        "--seed",
        "--seed0",
        dest="seed0",
        metavar="N",
        type=int,
        default=0,
        help="first seed; runs use seed .. seed+runs-1 (--seed0 is a deprecated alias)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_policy_encoding(p)


def _say_none_defaults(p: argparse.ArgumentParser) -> None:
    """Say in the help what the transport and link options' ``None`` defaults mean."""
    for a in p._actions:
        if a.dest in _NONE_DEFAULTS and "default" not in (a.help or ""):
            a.help = f"{a.help} (default: {_NONE_DEFAULTS[a.dest]})"


def _add_scheduler_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scheduler",
        help="run on Dask: a scheduler address (tcp://host:8786) or local:N for N local "
        "worker processes on 127.0.0.1 (default: a local process pool)",
    )


def build_parser() -> argparse.ArgumentParser:
    from evtele.transport.config import add_link_arguments, add_transport_arguments

    fmt: dict[str, Any] = {"formatter_class": _Formatter}
    ap = _Parser(prog="evtele", description=DESCRIPTION, **fmt)
    ap.add_argument("--version", action="version", version=f"evtele {__version__}")
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")

    p = sub.add_parser("run", help="run one episode and print a summary", **fmt)
    _add_run_options(p)
    p.add_argument(
        "--out", help="output folder for episode.npz and summary.json (default: none written)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    add_transport_arguments(p)
    add_link_arguments(p)
    # None: the task file's [wire] float_format; and --data-bitrate given or not
    p.set_defaults(float_format=None, data_bitrate=None)
    _say_none_defaults(p)
    p.add_argument("--viz", action="store_true", help="show the episode live in meshcat")
    p.add_argument(
        "--viz-wait",
        action="store_true",
        help="with --viz: start when a browser connects (or Enter), close on Enter",
    )
    p.add_argument(
        "--key",
        help="key file (evtele keygen): authenticate every message; or [security] key_file "
        "(default: none, unauthenticated)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="run over CAN without a key and without the warning that says so",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="the paper's scenario end to end", **fmt)
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("robots", help="list robots and task files, marking those in scope", **fmt)
    p.add_argument("--check", action="store_true", help="load each robot: in or out of scope, why")
    p.set_defaults(func=cmd_robots)

    p = sub.add_parser("replay", help="write a self-contained HTML replay of an episode", **fmt)
    p.add_argument("dir", help="episode folder (the --out of evtele run)")
    p.add_argument("--html", help="replay page to write (default: DIR/replay.html)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("plot", help="plot an episode in the layout of the paper's Fig. 5", **fmt)
    p.add_argument("dir", help="episode folder (the --out of evtele run)")
    p.add_argument("--png", help="image to write (default: DIR/episode.png)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("sweep", help="Monte-Carlo sweep over a grid of task keys", **fmt)
    p.add_argument(
        "--task",
        help="task file (TOML), e.g. robots/two_link_arm/reach.toml (default: --robot)",
    )
    p.add_argument(
        "--robot",
        help="robot name; uses its reach.toml or a default task (default: --task)",
    )
    p.add_argument(
        "--param",
        action="append",
        help="task key to sweep, dotted (triggers.delta_est, noise.measurement_std, ...); "
        "repeat --param KEY --values ... for a grid (default: none, the task as it is)",
    )
    p.add_argument(
        "--values",
        action="append",
        help="comma-separated values of the --param before it (TOML values: 0.01, kl, "
        "[1, 2]; default: none)",
    )
    p.add_argument("--out", required=True, help="output folder (resumable; locked while it runs)")
    _add_sweep_common(p)
    add_link_arguments(p)
    _say_none_defaults(p)
    _add_scheduler_option(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("reproduce", help="the paper's Sec. IV: Figs. 5-8 and a report", **fmt)
    p.add_argument("--out", default="out/reproduce", help="output folder (resumable)")
    _add_sweep_common(p)
    add_link_arguments(p)
    _say_none_defaults(p)
    _add_scheduler_option(p)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser(
        "robustness",
        help="the paper scenario over a lossy, delayed CAN bus: loss x latency grid",
        **fmt,
    )
    p.add_argument("--out", default="out/robustness", help="output folder (resumable)")
    p.add_argument(
        "--losses", default="0,0.01,0.05,0.1,0.2", help="frame loss probabilities, comma-separated"
    )
    p.add_argument("--latencies", default="0,0.01,0.05,0.1", help="latencies in s, comma-separated")
    p.add_argument(
        "--classic", action="store_true", help="classic CAN 500 kbit/s (default: CAN FD 500k/2M)"
    )
    _add_sweep_common(p)
    _add_scheduler_option(p)
    p.set_defaults(func=cmd_robustness, runs=20)

    from evtele.live.commands import add_live_commands

    add_live_commands(sub, fmt, _add_run_options, _task_from_args)  # issue 16

    p = sub.add_parser("keygen", help="write a new key file (mode 0600) for authenticated runs")
    p.add_argument("file", help="where to write it; an existing file is never overwritten")
    p.set_defaults(func=cmd_keygen)
    return ap


def cmd_keygen(args) -> int:
    """``evtele keygen FILE``: a fresh 256-bit key (see evtele.security.keys)."""
    from evtele.security.keys import write_key_file

    path = write_key_file(args.file)
    print(f"wrote key file {path} (mode 0600); pass it as --key {path} or [security] key_file")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the command in ``argv`` (default ``sys.argv[1:]``); its exit code.

    Returns, never exits the process (tests call it); :func:`entry` is the
    command line's entry point.
    """
    return _dispatch(argv)[0]


def _dispatch(
    argv: list[str] | None, on_parsed: Callable[[argparse.Namespace], None] | None = None
) -> tuple[int, str | None]:
    """Exit code and command name of ``argv``; ``on_parsed(args)`` runs before the command."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a usage error (2), already printed
        return (int(exc.code or 0) if isinstance(exc.code, int | None) else 2), None
    if args.cmd is None:
        parser.print_help(sys.stderr)
        print("evtele: error: give a command, e.g. 'evtele demo' or 'evtele run'", file=sys.stderr)
        return 2, None
    try:
        if on_parsed is not None:
            on_parsed(args)
        return int(args.func(args)), args.cmd
    except EvteleError as err:
        print(f"evtele: error: {err}", file=sys.stderr)
        return 2, args.cmd
    except KeyboardInterrupt:
        print("evtele: interrupted", file=sys.stderr)
        return 130, args.cmd


# ------------------------------------------------------------- entry point
#: Commands after which :func:`entry` ends the process without the interpreter's
#: teardown. ``run`` is the short command whose start-up issue 15 counts; every
#: file it writes is closed (atomic writes, the transport and the viewer closed in
#: ``finally``) before :func:`main` returns. The long commands (sweeps, live
#: operation) gain nothing measurable and keep the full teardown.
FAST_EXIT_COMMANDS = frozenset({"run"})
#: ``EVTELE_FAST_EXIT=0`` in the environment keeps the full teardown after every command.
FAST_EXIT_ENV = "EVTELE_FAST_EXIT"


def _start_up_done(args: argparse.Namespace) -> None:
    """The start-up is over: freeze what it allocated, and collect garbage again.

    :func:`entry` turns the cyclic garbage collector off while the command line
    and the modules a command needs are imported: those objects (module code,
    numba's registries, about 10^5 of them) live as long as the process, and the
    collector's passes over them were 0.03 s of a fresh ``evtele run``. Frozen
    (:func:`gc.freeze`), later passes skip them too.
    """
    if args.cmd == "run":
        import evtele.sim.episode  # noqa: F401  # what cmd_run imports first, before the collector

    gc.freeze()
    gc.enable()


def _fast_exit_ok(cmd: str | None) -> bool:
    if cmd not in FAST_EXIT_COMMANDS or os.environ.get(FAST_EXIT_ENV, "1") == "0":
        return False
    # the interpreter would join these before its atexit handlers; let it
    main_thread = threading.main_thread()
    return all(t is main_thread or t.daemon for t in threading.enumerate())


def _exit_now(code: int) -> NoReturn:
    """End the process as the interpreter's exit would, minus freeing every object.

    What an exit must still do is done here: the ``atexit`` handlers
    (``logging.shutdown``, ``weakref.finalize`` with ``atexit=True`` such as
    temporary folders, multiprocessing's children, numba's and llvmlite's
    shutdown hooks) and flushing stdout and stderr. What is skipped is the
    teardown that follows: freeing every module, numba's and llvmlite's compiled
    code and the episode's objects, 0.1-0.2 s of a fresh ``evtele run``'s wall
    time that changes nothing on disk. Should flushing fail (a closed pipe), the
    interpreter's own exit takes over and reports it as it always does.
    """
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except Exception:  # noqa: BLE001 - the interpreter's exit reports it
        sys.exit(code)
    atexit._run_exitfuncs()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except Exception:  # noqa: BLE001
        sys.exit(code)
    os._exit(code & 0xFF)


#: The exit status of a command whose standard output was closed under it, as a
#: shell reports a process that SIGPIPE ended (128 + 13).
EXIT_STDOUT_CLOSED = 141


def _stdout_pipe_closed() -> bool:
    """Whether standard output is a pipe or socket whose reader has gone."""
    import select

    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poller.poll(0))
    except (OSError, ValueError, AttributeError):
        return False


def _stdout_closed() -> NoReturn:
    """Standard output went away (``evtele robots | head -1``): no traceback, as a
    command line tool killed by SIGPIPE prints none. What the command wrote to its
    files is complete; what it would still have printed goes nowhere."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush
    except (OSError, ValueError):
        pass
    sys.exit(EXIT_STDOUT_CLOSED)


def entry() -> NoReturn:
    """The ``evtele`` console script, ``python -m evtele`` and ``python -m evtele.cli``.

    :func:`main`, with the start-up's garbage collection deferred (see
    :func:`_start_up_done`) and, after the commands in :data:`FAST_EXIT_COMMANDS`,
    a fast exit (see :func:`_exit_now`).
    """
    gc.disable()
    try:
        code, cmd = _dispatch(sys.argv[1:], _start_up_done)
    except BrokenPipeError:
        if not _stdout_pipe_closed():
            raise  # another pipe (a socket, a child): reported as any error is
        _stdout_closed()
    finally:
        gc.enable()
    if _fast_exit_ok(cmd):
        _exit_now(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
