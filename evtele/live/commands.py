"""The command line of live operation: ``evtele robot|operator|live|bus``.

Kept apart from :mod:`evtele.cli`, which only registers these commands.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from evtele.errors import ConfigError

__all__ = ["add_live_commands", "DEFAULT_RT_PRIORITY"]

#: SCHED_FIFO priority of the nodes' loops unless told otherwise (as low as a real-time
#: priority goes in practice: above every normal process, below the kernel's threads)
DEFAULT_RT_PRIORITY = 10

# flags of _add_run_options that pick and change the task: forwarded to both nodes
_TASK_FLAGS = {
    "task": "--task",
    "robot": "--robot",
    "delta_est": "--delta-est",
    "delta_ctrl": "--delta-ctrl",
    "seed": "--seed",
    "control_law": "--control-law",
    "duration": "--duration",
    "policy_encoding": "--policy-encoding",
    "latency": "--latency",
    "bitrate": "--bitrate",
    "data_bitrate": "--data-bitrate",
}


def _node_flags(args: argparse.Namespace) -> list[str]:
    out: list[str] = []
    for dest, flag in _TASK_FLAGS.items():
        v = getattr(args, dest, None)
        if v is not None:
            out += [flag, str(v)]
    if getattr(args, "default_task", False):
        out.append("--default-task")
    if getattr(args, "classic_can", False):
        out.append("--classic-can")
    return out


def _bus_options(args: argparse.Namespace):
    from evtele.live.common import BusOptions

    if args.bus is not None and not args.bus.startswith(("ws://", "wss://")):
        raise ConfigError(f"--bus {args.bus!r}: give the bridge's url, e.g. ws://127.0.0.1:54701/")
    if args.bus is None and args.can_channel is None:
        raise ConfigError(
            "give the bus: --bus ws://127.0.0.1:PORT/ (start one with 'evtele bus') or "
            "--can-channel vcan0 (SocketCAN)"
        )
    return BusOptions(
        url=args.bus,
        channel=args.can_channel,
        fd=not args.classic_can,
        bitrate=args.bitrate,
        data_bitrate=args.data_bitrate,
    )


def _add_bus_args(p: argparse.ArgumentParser, *, live: bool = False) -> None:
    from evtele.transport.config import _bitrate_arg

    if not live:
        p.add_argument(
            "--bus",
            help="bridge url from 'evtele bus', e.g. ws://127.0.0.1:54701/ (default: none; "
            "give it or --can-channel)",
        )
    p.add_argument(
        "--can-channel",
        help="a SocketCAN interface, e.g. vcan0 or can0 (default: none; "
        + ("a python-can-remote bridge on 127.0.0.1)" if live else "give it or --bus)"),
    )
    p.add_argument(
        "--classic-can", action="store_true", help="classic CAN frames (default: CAN FD)"
    )
    p.add_argument("--bitrate", type=_bitrate_arg, default=500_000, help="nominal bit rate")
    p.add_argument(
        "--data-bitrate", type=_bitrate_arg, default=2_000_000, help="CAN FD data bit rate"
    )
    p.add_argument(
        "--latency",
        type=float,
        help="latency the nodes' lead times assume, s (default: the task's [link], else 0.02)",
    )


def _add_start_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--start-at",
        type=float,
        help="Unix time of step 0 (both nodes the same; clocks synchronised, e.g. by NTP) "
        "(default: one second after the node is ready)",
    )
    p.add_argument(
        "--wait-start", action="store_true", help="read the start time from stdin (evtele live)"
    )
    _add_rt(p)


def _add_rt(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        choices=range(0, 100),
        metavar="N",
        help="run the node's loop under SCHED_FIFO at priority N, 1..99; 0: the normal "
        "scheduler. Needs CAP_SYS_NICE; replanning stays at the normal priority "
        f"(default: {DEFAULT_RT_PRIORITY} where allowed, else the normal scheduler)",
    )


def _rt(args) -> int:
    """The priority to ask for: negative means the default, where the system allows it."""
    return -DEFAULT_RT_PRIORITY if args.rt_priority is None else int(args.rt_priority)


def _task(args, task_from_args: Callable):
    task = task_from_args(args)
    if getattr(args, "latency", None) is not None and not (0 <= args.latency < 10):
        raise ConfigError(f"--latency {args.latency}: give a time in seconds in [0, 10)")
    return task


def add_live_commands(sub: Any, fmt: dict, add_run_options: Callable, task_from_args: Callable):
    """Register ``robot``, ``operator``, ``live`` and ``bus`` on the subparsers ``sub``."""

    def _out(text: str):
        from evtele.outpaths import check_output_dir

        return check_output_dir(text, "--out")

    def cmd_robot(args) -> int:
        from evtele.live.robot import run_robot

        task = _task(args, task_from_args)
        bus = _bus_options(args)
        if args.watchdog_silence is not None and not args.watchdog_silence > 0:
            raise ConfigError(f"--watchdog-silence {args.watchdog_silence}: give a time > 0 s")
        return run_robot(
            task,
            args.seed,
            bus,
            _out(args.out),
            start_at=args.start_at,
            wait_stdin=args.wait_start,
            watchdog_silence_s=args.watchdog_silence,
            latency_s=args.latency,
            rt_priority=_rt(args),
        )

    def cmd_operator(args) -> int:
        from evtele.live.operator import run_operator

        task = _task(args, task_from_args)
        bus = _bus_options(args)
        if args.replan_budget is not None and not args.replan_budget > 0:
            raise ConfigError(f"--replan-budget {args.replan_budget}: give a time > 0 s")
        return run_operator(
            task,
            args.seed,
            bus,
            _out(args.out),
            start_at=args.start_at,
            wait_stdin=args.wait_start,
            latency_s=args.latency,
            replan_budget_s=args.replan_budget,
            rt_priority=_rt(args),
        )

    def cmd_live(args) -> int:
        from evtele.live.launch import run_live
        from evtele.sim.episode import GUARANTEE_VIOLATED_EXIT

        task = _task(args, task_from_args)
        out = _out(args.out)
        robot_args: list[str] = []
        if args.watchdog_silence is not None:
            robot_args = ["--watchdog-silence", str(args.watchdog_silence)]
        operator_args: list[str] = []
        if args.replan_budget is not None:
            operator_args = ["--replan-budget", str(args.replan_budget)]
        codes, res = run_live(
            task,
            out,
            _node_flags(args),
            can_channel=args.can_channel,
            fd=not args.classic_can,
            rt_priority=_rt(args),
            robot_args=robot_args,
            operator_args=operator_args,
        )
        if res is None:
            print(
                f"evtele: live: a node failed, exit codes {codes}; logs in {out}", file=sys.stderr
            )
            return 1
        s = res.summary
        keys = (
            "wall_time_s",
            "n_est",
            "n_ctrl",
            "fact1_settled_ok",
            "fact2_ok",
            "predictors_agree",
            "missed_deadlines_robot",
            "missed_deadlines_operator",
            "step_compute_p99_s_robot",
            "step_compute_p99_s_operator",
            "late_policies_operator",
            "watchdog_steps",
            "final_error",
        )
        print(json.dumps({k: s.get(k) for k in keys}, indent=1))
        print(f"wrote {out}/episode.npz and summary.json (evtele plot {out})")
        ok = s["fact1_settled_ok"] and s["fact2_ok"] and s["predictors_agree"]
        return 0 if ok else GUARANTEE_VIOLATED_EXIT

    def cmd_live_merge(args) -> int:
        from evtele.live.merge import merge_logs

        task = _task(args, task_from_args)
        dirs = []
        for flag, text in (("ROBOT_DIR", args.robot_dir), ("OPERATOR_DIR", args.operator_dir)):
            d = Path(text)
            if not d.is_dir():
                raise ConfigError(f"{flag} {text!r} is not a folder; give an --out of that node")
            dirs.append(d)
        out = _out(args.out)
        s = merge_logs(task, dirs[0], dirs[1], out).summary
        print(f"wrote {out}/episode.npz and summary.json")
        ok = s["fact1_settled_ok"] and s["fact2_ok"] and s["predictors_agree"]
        from evtele.sim.episode import GUARANTEE_VIOLATED_EXIT

        return 0 if ok else GUARANTEE_VIOLATED_EXIT

    def cmd_bus(args) -> int:
        from evtele.live.bus import BRIDGE_HOST, _free_port, bridge_url

        port = args.port or _free_port()
        if not 0 < port < 65536:
            raise ConfigError(f"--port {args.port}: give a TCP port 1..65535 (0: a free one)")
        cmd = [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", args.channel]
        cmd += ["-H", BRIDGE_HOST, "-p", str(port)]
        if not args.classic_can:
            cmd.append("--fd")
        print(f"evtele bus: {bridge_url(port)} (a virtual CAN bus on {BRIDGE_HOST} only)")
        print(f"  nodes: evtele robot --bus {bridge_url(port)} ... / evtele operator --bus ...")
        sys.stdout.flush()
        os.execv(sys.executable, cmd)
        return 0  # pragma: no cover

    p = sub.add_parser(
        "robot", help="run the robot node alone on a shared bus, in real time", **fmt
    )
    add_run_options(p)
    _add_bus_args(p)
    _add_start_args(p)
    p.add_argument("--out", default="out/live/robot", help="folder for robot.npz/robot.json")
    p.add_argument(
        "--watchdog-silence",
        type=float,
        help="engage the watchdog after this long without a valid message, s "
        "(default: the task's [security] watchdog_silence_s, else never)",
    )
    p.set_defaults(func=cmd_robot)

    p = sub.add_parser("operator", help="run the operator node alone on a shared bus", **fmt)
    add_run_options(p)
    _add_bus_args(p)
    _add_start_args(p)
    p.add_argument("--out", default="out/live/operator", help="folder for operator.npz/.json")
    p.add_argument(
        "--replan-budget",
        type=float,
        help="a policy not ready this long after its decision step is late, s "
        "(default: min(0.5, replanning period / 2))",
    )
    p.set_defaults(func=cmd_operator)

    p = sub.add_parser(
        "live", help="bridge, robot and operator as processes in real time; one episode", **fmt
    )
    add_run_options(p)
    _add_bus_args(p, live=True)
    p.add_argument("--out", default="out/live", help="episode folder (merged logs)")
    p.add_argument(
        "--watchdog-silence",
        type=float,
        help="passed to the robot node, s (default: the task's, else never)",
    )
    p.add_argument(
        "--replan-budget",
        type=float,
        help="passed to the operator node, s (default: min(0.5, replanning period / 2))",
    )
    _add_rt(p)
    p.set_defaults(func=cmd_live)

    p = sub.add_parser(
        "live-merge", help="merge a robot's and an operator's live logs into one episode", **fmt
    )
    add_run_options(p)
    p.add_argument("robot_dir", metavar="ROBOT_DIR", help="the robot node's --out folder")
    p.add_argument("operator_dir", metavar="OPERATOR_DIR", help="the operator node's --out")
    p.add_argument("--out", default="out/live", help="episode folder")
    p.set_defaults(func=cmd_live_merge)

    p = sub.add_parser("bus", help="a virtual CAN bus for processes: python-can-remote", **fmt)
    p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (0: a free one)")
    p.add_argument("--channel", default="evtele-live", help="name of the virtual channel")
    p.add_argument("--classic-can", action="store_true", help="classic CAN (default: CAN FD)")
    p.set_defaults(func=cmd_bus)
