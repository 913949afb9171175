"""The ``evtele`` command line.

    evtele run [--task FILE | --robot NAME] [--delta-est F] [--delta-ctrl F] [--seed N]
               [--control-law predicted|estimated] [--out DIR]
               [--transport memory|can] [--can-fd] [--bitrate B] [--data-bitrate B]
               [--can-interface virtual|socketcan] [--can-channel CH] [--viz]
    evtele robots [--check]
    evtele demo [--out DIR]
    evtele replay DIR --html FILE
    evtele plot DIR [--png FILE]
    evtele sweep (--task FILE | --robot NAME) --param KEY --values V1,V2 [--param ...]
                 --runs 50 [--jobs N | --scheduler ADDRESS|local:N] --out DIR
    evtele reproduce [--runs 50] [--out DIR] [--scheduler ADDRESS|local:N]

Every user error is one line on stderr (exit code 2), never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from evtele.errors import EvteleError

__all__ = ["main", "build_parser"]

PAPER_TASK = "two_link_arm/reach.toml"


def _task_from_args(args):
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.task import default_task, load_task

    if args.task and args.robot:
        raise EvteleError("give either --task FILE or --robot NAME, not both")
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
    )


def _transport_from_args(args, task) -> tuple[str, dict]:
    """Transport name and options; the wire's float format defaults to the task's."""
    from evtele.transport import TransportOptions, available_transports

    if args.transport not in available_transports():
        names = ", ".join(available_transports())
        raise EvteleError(f"--transport {args.transport!r} is unknown; available: {names}")
    if args.float_format is None:
        args.float_format = task.float_format
    opts = TransportOptions.from_args(args).kwargs()
    opts.pop("log_path", None)  # run_episode puts can.log into the output folder
    return args.transport, opts


def _held(ok: bool) -> str:
    return "held" if ok else "VIOLATED"


def _print_summary(s: dict, out: Path | None) -> None:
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
        ("realised cost", f"{s['realized_cost']:.6g}"),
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
    rows.append(("rejected messages", s.get("rejected", 0)))
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
    if out is not None:
        print(f"  results in {out}/ (episode.npz, summary.json)")


def cmd_run(args) -> int:
    from evtele.sim.episode import GUARANTEE_VIOLATED_EXIT, run_episode
    from evtele.transport.config import guarantees_held, with_link_flags

    task = _task_from_args(args)
    name, opts = _transport_from_args(args, task)
    task = with_link_flags(args, task, name)
    out = Path(args.out) if args.out else None
    on_step = None
    viewer = None
    if args.viz:
        from evtele.viz import LiveViewer

        robot = task.load_robot()
        import numpy as np

        viewer = LiveViewer(robot, np.asarray(task.x_goal), realtime=True)
        print(f"meshcat viewer at {viewer.url}", file=sys.stderr)

        def on_step(k, x_true, p_hat, p_check, est_sent, ctrl_sent):
            viewer.update(k, x_true, p_hat.mean, p_check.mean, est_sent, ctrl_sent)

    try:
        res = run_episode(
            task, args.seed, transport=name, transport_options=opts, out_dir=out, on_step=on_step
        )
    finally:
        if viewer is not None:
            viewer.close()
    _print_summary(res.summary, out)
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


def cmd_demo(args) -> int:
    """The paper's scenario end to end: one episode, what it saved against periodic
    communication, its plot and replay, and where they are."""
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.episode import run_episode
    from evtele.sim.task import load_task

    out = Path(args.out)
    task = load_task(SHIPPED_ROBOTS_DIR / PAPER_TASK)
    print(f"evtele demo: {task.description}")
    res = run_episode(task, args.seed, out_dir=out)
    s = res.summary
    _print_summary(s, out)
    periodic = run_episode(task.with_overrides(delta_est=0.0, delta_ctrl=0.0), args.seed)
    p = periodic.summary
    print("  against periodic communication (delta_est = delta_ctrl = 0, same seed):")
    print(f"    estimates {s['n_est']} vs {p['n_est']}, policies {s['n_ctrl']} vs {p['n_ctrl']}")
    total, total_p = s["bytes_est"] + s["bytes_ctrl"], p["bytes_est"] + p["bytes_ctrl"]
    print(
        f"    bytes {total} vs {total_p} ({100 * (1 - total / total_p):.1f} % saved); "
        f"final error {s['final_error']:.4g} vs {p['final_error']:.4g}"
    )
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
    from evtele.robot import available_robots, robot_scope
    from evtele.sim.task import find_tasks

    tasks = find_tasks()
    print("Task files (evtele run --task robots/<robot>/<task>.toml):")
    for robot, files in tasks.items():
        for f in files:
            print(f"  {robot}/{f.name}")
    print("Robots (evtele run --robot NAME; in scope: fixed base, revolute/prismatic joints):")
    for name, src in available_robots().items():
        if not args.check:
            print(f"  {name:<28} {src}")
            continue
        # Loading is the only sure test of scope, and takes up to seconds per robot:
        # print each line as soon as it is known.
        why = robot_scope([name])[name]
        print(f"  {name:<28} {src:<20} {'in scope' if why is None else 'out: ' + why}", flush=True)
    if not args.check:
        print("(evtele robots --check loads each robot and marks it in or out of scope; ~1 min)")
    return 0


def cmd_replay(args) -> int:
    from evtele.viz import write_replay_html

    path = write_replay_html(Path(args.dir), Path(args.html))
    print(f"wrote {path}")
    return 0


def cmd_plot(args) -> int:
    from evtele.viz import plot_episode

    d = Path(args.dir)
    path = plot_episode(d, Path(args.png) if args.png else d / "episode.png")
    print(f"wrote {path}")
    return 0


def cmd_sweep(args) -> int:
    from evtele.experiments.sweep import sweep_main

    return sweep_main(args)


def cmd_reproduce(args) -> int:
    from evtele.experiments.reproduce import reproduce_main

    return reproduce_main(args)


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", help="task file (TOML), e.g. robots/two_link_arm/reach.toml")
    p.add_argument("--robot", help="robot name or URDF path; uses its reach.toml or a default task")
    p.add_argument(
        "--default-task", action="store_true", help="with --robot: ignore shipped task files"
    )
    p.add_argument("--delta-est", type=float, help="estimation threshold (12); 0 = periodic")
    p.add_argument("--delta-ctrl", type=float, help="control threshold (16); 0 = periodic")
    p.add_argument("--seed", type=int, default=0, help="seed of the episode's random generator")
    p.add_argument("--control-law", choices=["predicted", "estimated"], help="(19) or (20)")
    p.add_argument("--duration", type=float, help="override the task duration, s")


def _add_scheduler_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scheduler",
        help="run on Dask: a scheduler address (tcp://host:8786) or local:N for N local "
        "worker processes on 127.0.0.1 (default: a local process pool)",
    )


def build_parser() -> argparse.ArgumentParser:
    from evtele.transport.config import add_link_arguments, add_transport_arguments

    ap = argparse.ArgumentParser(prog="evtele", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("run", help="run one episode and print a summary")
    _add_run_options(p)
    p.add_argument("--out", help="output folder for episode.npz and summary.json")
    add_transport_arguments(p)
    add_link_arguments(p)
    p.set_defaults(float_format=None)  # None: the task file's [wire] float_format
    p.add_argument("--viz", action="store_true", help="show the episode live in meshcat")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="the paper's scenario end to end")
    p.add_argument("--out", default="out/demo")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("robots", help="list robots and task files")
    p.add_argument("--check", action="store_true", help="load each robot: in or out of scope, why")
    p.set_defaults(func=cmd_robots)

    p = sub.add_parser("replay", help="write a self-contained HTML replay of an episode")
    p.add_argument("dir")
    p.add_argument("--html", required=True)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("plot", help="plot an episode in the layout of the paper's Fig. 5")
    p.add_argument("dir")
    p.add_argument("--png")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("sweep", help="Monte-Carlo sweep over a grid of task keys")
    p.add_argument("--task", help="task file (TOML), e.g. robots/two_link_arm/reach.toml")
    p.add_argument("--robot", help="robot name; uses its reach.toml or a default task")
    p.add_argument(
        "--param",
        action="append",
        help="task key to sweep, dotted (triggers.delta_est, noise.measurement_std, ...); "
        "repeat --param KEY --values ... for a grid",
    )
    p.add_argument(
        "--values",
        action="append",
        help="comma-separated values of the --param before it (TOML values: 0.01, kl, [1, 2])",
    )
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--jobs", type=int, default=0, help="parallel processes (0 = all cores)")
    p.add_argument("--out", required=True)
    p.add_argument("--duration", type=float, help="override the task duration, s")
    p.add_argument("--seed0", type=int, default=0, help="first seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_link_arguments(p)
    _add_scheduler_option(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("reproduce", help="the paper's Sec. IV: Figs. 5-8 and a report")
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--out", default="out/reproduce")
    p.add_argument("--jobs", type=int, default=0)
    p.add_argument("--duration", type=float, help="shorter episodes for a quick check, s")
    p.add_argument("--seed0", type=int, default=0, help="first seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_link_arguments(p)
    _add_scheduler_option(p)
    p.set_defaults(func=cmd_reproduce)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except EvteleError as err:
        print(f"evtele: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("evtele: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
