"""What the subcommands share: checked numbers, outputs that are never overwritten by
surprise, and the CAN bus arguments every bus-opening subcommand has: python-can's own
(``can.cli.add_bus_arguments``: ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``,
``--fd``, ``--data-bitrate``, ``--timing``, ``--bus-kwargs``), ``--bus INTERFACE:CHANNEL`` as a
shorthand, and ``--log FILE`` (a trace of every frame, through ``can.Logger``).

Which bus, first match wins: the command line, the config's ``can.interface`` /
``can.channel``, python-can's own configuration (its config file and ``CAN_*`` variables),
and otherwise the embedded default, a python-can virtual bus of this process.
"""

import argparse
from typing import TYPE_CHECKING, Any

from thmas_hil.errors import BusError

if TYPE_CHECKING:
    from thmas_hil.config import BusSpec, Config
    from thmas_hil.transport.files import Output


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (``--steps 0`` is a one-line error, not a traceback)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {value}")
    return value


def add_watch_arguments(p: argparse.ArgumentParser) -> None:
    """What the apps that watch gateways (supervisor, record) take: which gateways, for how
    long, and ``--until-gone`` / ``--gone-after`` (:meth:`Presence.finished`)."""
    p.add_argument(
        "--gateways",
        help="comma-separated gateway names (default all: the arms, or zenoh.gateways)",
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument(
        "--until-gone",
        action="store_true",
        help="stop once every gateway has ended its run (or been gone for --gone-after s); "
        "a gateway gone for a while (link cut, router restart) is waited for",
    )
    p.add_argument(
        "--gone-after",
        type=float,
        default=60.0,
        metavar="S",
        help="with --until-gone: a gateway gone this long without ending its run counts as "
        "ended (60)",
    )


def watched(args: argparse.Namespace, cfg: "Config") -> list[str]:
    """The gateways ``--gateways`` names, else all of the system's."""
    from thmas_hil.transport.zenoh_roles import gateway_names

    return args.gateways.split(",") if args.gateways else gateway_names(cfg)


def add_boards(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--boards",
        choices=["thread", "process"],
        help="where the emulated boards run: a thread of this process or a process of their "
        "own (default: gateway.realtime.boards in real time, else a thread)",
    )


def add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="overwrite outputs that exist")


def output(path: str, force: bool, what: str = "output") -> "Output":
    """``path`` created as a new output before anything runs (never through a symlink;
    ``--force`` replaces what is there): a ThmasError in one line otherwise. Use it as a
    context: a command that fails leaves no half-written output."""
    from thmas_hil.transport.files import new_file

    return new_file(path, force, what)


#: the bus options python-can's argument group adds, as the keyword can.Bus takes
_OPTIONS = ("bitrate", "fd", "data_bitrate", "timing")


def add_bus_arguments(p: argparse.ArgumentParser, *, log: bool = True) -> None:
    import can.cli

    can.cli.add_bus_arguments(p, group_title="CAN bus (python-can's arguments)")
    p.add_argument(
        "--bus",
        metavar="INTERFACE:CHANNEL",
        help="shorthand for -i INTERFACE -c CHANNEL, e.g. socketcan:vcan0",
    )
    if log:
        p.add_argument(
            "--log",
            metavar="FILE",
            help="write every frame on the bus (both directions, with timestamps) to FILE, "
            "by suffix: .blf .asc .log (candump -L) .trc .csv .db (.mf4 with asammdf)",
        )


def resolve_bus(
    args: argparse.Namespace, cfg: "Config", default: str
) -> tuple["BusSpec", dict[str, Any]]:
    """``(INTERFACE:CHANNEL, can.Bus keyword arguments)`` for this command, the one place that
    decides it (the command line, the config's ``can.*``, python-can's own configuration, then
    ``default``); raises :class:`BusError` (one line) for an unknown interface or a missing
    channel."""
    import can

    from thmas_hil.config import BusSpec

    interface = getattr(args, "interface", None)  # python-can leaves unset options out
    channel = getattr(args, "channel", None)
    if args.bus:
        shorthand = BusSpec.parse(args.bus)
        if shorthand.interface is None or shorthand.channel is None:
            raise BusError(f"--bus {args.bus!r}: expected INTERFACE:CHANNEL, e.g. socketcan:vcan0")
        interface = interface or shorthand.interface
        channel = channel or shorthand.channel
    interface = interface or cfg.can.interface
    channel = channel or cfg.can.channel
    if interface is None:
        # python-can's config file, then its CAN_* variables (as can.util.load_config)
        found = can.util.load_file_config() | can.util.load_environment_config()
        interface = found.get("interface")
        channel = channel or found.get("channel")
        if interface is not None and interface not in can.VALID_INTERFACES:
            raise BusError(
                f"python-can's configuration (CAN_INTERFACE or ~/.canrc) names interface "
                f"{interface!r}, which python-can does not have"
            )
    if interface is None:
        fallback = BusSpec.parse(default)
        interface, channel = fallback.interface, channel or fallback.channel
    if interface not in can.VALID_INTERFACES:
        raise BusError(
            f"unknown CAN interface {interface!r}; python-can has "
            f"{', '.join(sorted(can.VALID_INTERFACES))}"
        )
    if channel is None or channel == "":
        raise BusError(f"interface {interface}: no channel (-c CHANNEL, or can.channel)")
    kwargs: dict[str, Any] = {k: getattr(args, k) for k in _OPTIONS if getattr(args, k, None)}
    kwargs.update(getattr(args, "bus_kwargs", None) or {})
    if "bitrate" not in kwargs and cfg.can.bitrate and interface != "virtual":
        kwargs["bitrate"] = cfg.can.bitrate
    return BusSpec(interface, channel), kwargs
