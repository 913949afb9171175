"""Command-line transport options mapped to :func:`~evtele.transport.create_transport` arguments.

The CLI owns its parser; this module only says what the transport options
are and how they become keyword arguments::

    parser = argparse.ArgumentParser()
    add_transport_arguments(parser)
    args = parser.parse_args(["--transport", "can", "--can-fd", "--bitrate", "1M"])
    options = TransportOptions.from_args(args)
    transport = create_transport(options.name, **options.kwargs(out_dir))
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from evtele.errors import ConfigError

__all__ = [
    "TransportOptions",
    "add_transport_arguments",
    "add_link_arguments",
    "link_from_args",
    "with_link_flags",
    "guarantees_held",
    "parse_bitrate",
]

_SUFFIX = {"k": 1_000, "m": 1_000_000}


def parse_bitrate(text: str) -> int:
    """``"500000"``, ``"500k"`` or ``"2M"`` -> bit/s."""
    raw = text.strip().lower().removesuffix("bit/s").removesuffix("bps")
    factor = _SUFFIX.get(raw[-1:], 1)
    number = raw[:-1] if raw[-1:] in _SUFFIX else raw
    try:
        value = float(number) * factor
    except ValueError:
        raise ConfigError(f"bit rate {text!r} is not a number like 500000, 500k or 2M") from None
    if value <= 0 or value != int(value):
        raise ConfigError(f"bit rate {text!r} must be a positive whole number of bit/s")
    return int(value)


def _bitrate_arg(text: str) -> int:
    try:
        return parse_bitrate(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


@dataclass(frozen=True)
class TransportOptions:
    """The transport a run asks for.

    ``interface=None`` means: socketcan if a ``channel`` is named, else the
    in-process virtual bus. For the memory transport the bus options only
    describe the modelled bus its accounting reports.
    """

    name: str = "memory"
    fd: bool = False
    bitrate: int = 500_000
    data_bitrate: int = 2_000_000
    interface: Literal["virtual", "socketcan"] | None = None
    channel: str | None = None
    float_format: Literal["float32", "float64"] = "float32"

    def __post_init__(self) -> None:
        if self.name != "can" and (self.interface is not None or self.channel is not None):
            raise ConfigError("--can-interface/--can-channel need --transport can")
        if self.interface == "socketcan" and not self.channel:
            raise ConfigError("--can-interface socketcan needs --can-channel, e.g. vcan0 or can0")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> TransportOptions:
        """From a namespace parsed with :func:`add_transport_arguments`."""
        return cls(
            name=args.transport,
            fd=args.can_fd,
            bitrate=args.bitrate,
            data_bitrate=args.data_bitrate,
            interface=args.can_interface,
            channel=args.can_channel,
            float_format=args.float_format,
        )

    def kwargs(self, out_dir: str | Path | None = None) -> dict[str, Any]:
        """Keyword arguments for ``create_transport(self.name, ...)``.

        With ``out_dir``, the CAN transport logs live into ``out_dir/can.log``.
        """
        options: dict[str, Any] = {
            "fd": self.fd,
            "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate,
            "float_format": self.float_format,
        }
        if self.name == "can":
            options["interface"] = self.interface
            options["channel"] = self.channel
            options["log_path"] = None if out_dir is None else Path(out_dir) / "can.log"
        return options


def add_transport_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--transport``, ``--can-fd``, ``--bitrate``, ``--data-bitrate``,
    ``--can-interface``, ``--can-channel`` and ``--float-format`` to ``parser``."""
    group = parser.add_argument_group("transport")
    group.add_argument("--transport", default="memory", help="memory (default) or can")
    group.add_argument(
        "--can-fd", action="store_true", help="CAN FD frames (64 bytes) instead of classic"
    )
    group.add_argument(
        "--bitrate",
        type=_bitrate_arg,
        default=500_000,
        help="nominal bit rate, e.g. 500k (default), 1M",
    )
    group.add_argument(
        "--data-bitrate",
        type=_bitrate_arg,
        default=2_000_000,
        help="CAN FD data-phase bit rate (default 2M)",
    )
    group.add_argument(
        "--can-interface",
        choices=("virtual", "socketcan"),
        help="virtual (in-process, default) or socketcan",
    )
    group.add_argument("--can-channel", help="e.g. vcan0 or can0 (implies socketcan)")
    group.add_argument(
        "--float-format",
        choices=("float32", "float64"),
        default="float32",
        help="numbers on the wire",
    )


_LINK_FLAGS = {
    "link": "kind",
    "latency": "latency_s",
    "jitter": "jitter_s",
    "loss": "loss",
    "burst_length": "burst_length",
    "link_seed": "seed",
    "segment_steps": "segment_steps",
}


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--link``, ``--latency``, ``--jitter``, ``--loss``, ``--burst-length`` and
    ``--link-seed`` (each overrides the task's ``[link]`` key of the same meaning)."""
    group = parser.add_argument_group("link (when messages arrive; task section [link])")
    group.add_argument(
        "--link",
        choices=("ideal", "timed"),
        help="ideal: lockstep, as the paper; timed: bus time, latency, jitter, loss "
        "(default: the task's [link] model, else ideal on memory and timed on CAN)",
    )
    group.add_argument("--latency", type=float, help="fixed latency, s (timed)")
    group.add_argument("--jitter", type=float, help="uniform jitter 0..S, s")
    group.add_argument("--loss", type=float, help="frame loss probability in [0, 1)")
    group.add_argument(
        "--burst-length",
        type=float,
        help="mean burst length in frames (Gilbert-Elliott); 1 = independent loss",
    )
    group.add_argument("--link-seed", type=int, help="seed of the link's draws")
    group.add_argument(
        "--segment-steps",
        type=int,
        help="send policies in segments of N steps (0: whole; default: whole on a lossless "
        "link, else the longest segment a lossy link delivers at least every other time)",
    )


def link_from_args(args: argparse.Namespace, base: Any, transport: str) -> Any:
    """The :class:`~evtele.transport.link.LinkSettings` of the flags over ``base`` (the task's,
    or ``None``); ``None`` if neither names anything. Bad values name their flag."""
    from dataclasses import replace

    from evtele.transport.link import LinkSettings

    given = {
        field: getattr(args, flag)
        for flag, field in _LINK_FLAGS.items()
        if getattr(args, flag, None) is not None
    }
    if not given:
        return base
    if base is None:
        # a flag only a timed link has makes it timed (--link, if given, replaces the guess)
        timed = transport == "can" or any(k not in ("seed", "segment_steps") for k in given)
        base = LinkSettings(kind="timed" if timed else "ideal")
    try:
        return replace(base, **given)
    except ConfigError as err:
        flags = ", ".join(
            "--" + f.replace("_", "-")
            for f in _LINK_FLAGS
            if f in vars(args) and getattr(args, f) is not None
        )
        raise ConfigError(f"{flags}: {err}") from None


def with_link_flags(args: argparse.Namespace, task: Any, transport: str = "memory") -> Any:
    """``task`` with its ``[link]`` section overridden by ``--link``, ``--loss``, ..."""
    link = link_from_args(args, task.link, transport)
    return task if link is None else task.with_overrides(link=link)


def guarantees_held(s: Any) -> bool:
    """Fact 1 at every settled step, Fact 2 at every decision, and no desync the nodes
    did not find: what an episode summary (or a sweep point's aggregate) must show."""
    return bool(s.get("fact1_settled_ok", s["fact1_ok"]) and s["fact2_ok"]) and bool(
        s.get("predictors_agree", True)
    )
