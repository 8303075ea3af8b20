"""The one place that wires the system: bus, codec, rack of boards and gateway
(:func:`hil_rig`), each arm's bus (:func:`arm_buses`), and a deployment on loopback Zenoh with
fresh credentials (:func:`loopback_deployment`), built from a resolved config.

``thmas-hil run`` (:mod:`thmas_hil.runner`), ``gateway``, ``modules``, the fault campaign and
the tests all build their rigs here (and only here does :mod:`thmas_hil` import
:mod:`firmware_model`, the boards).
"""

import secrets
import socket
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from typing import Any, Literal

import can

from firmware_model.cboard import socketcan_command
from firmware_model.rack import (
    ModuleRack,
    module_rack,
    native_process,
    parse_ids,
    rack_spec,
    rack_thread,
    rig_boards,
)
from thmas_hil.algorithm.plant import Plant
from thmas_hil.apps.clock import period_of
from thmas_hil.apps.commands import CommandSource
from thmas_hil.apps.gateway import Gateway
from thmas_hil.apps.pacing import sync_wait
from thmas_hil.apps.realtime import below
from thmas_hil.config import BusSpec, Config
from thmas_hil.errors import BusError, ConfigError
from thmas_hil.protocol.bustime import BitRates
from thmas_hil.protocol.codec import Codec
from thmas_hil.system import GATEWAY, ResolvedSystem, codec_for
from thmas_hil.transport.canbus import Trace, fd_options, kernel_filters, open_bus
from thmas_hil.transport.evidence import BoardsEvidence
from thmas_hil.transport.files import Folder, Output
from thmas_hil.transport.loopback import zenoh_endpoint
from thmas_hil.transport.pairbus import PairBus, pair
from thmas_hil.transport.zenoh_roles import (
    ROLES,
)

__all__ = [
    "GATEWAY",
    "ModuleRack",
    "Rig",
    "codec_for",
    "hil_rig",
    "loopback_deployment",
    "module_rack",
    "native_boards",
    "parse_ids",
    "rack_spec",
    "rack_thread",
]


def native_boards(
    cfg: Config,
    plant: Plant,
    bus: BusSpec,
    ids: list[int],
    impl: str | None,
    duration: float | None,
) -> list[str] | None:
    """The command that runs boards ``ids`` as the standalone C program, when the C core is
    asked for on SocketCAN (``None`` otherwise: the boards run in this process)."""
    if (impl or cfg.modules.impl) != "c" or bus.interface != "socketcan" or not bus.channel:
        return None
    cmd = socketcan_command(cfg, plant, ids, iface=bus.channel)
    return cmd + (["--duration", repr(duration)] if duration is not None else [])


@dataclass
class Rig:
    """A gateway and (optionally) the emulated boards on one bus."""

    system: ResolvedSystem
    gateway: Gateway
    #: the boards when they run in a thread of this process
    rack: ModuleRack | None
    bus: BusSpec
    #: the boards' process when they run in one of their own
    boards_pid: int | None = None

    @property
    def codec(self) -> Codec:
        """The system's codec (the gateway's; the boards make theirs from their own settings,
        as boards on a bus do)."""
        return self.system.codec


#: buses without wire time (nothing to check a real-time period against)
UNTIMED = {"virtual"}


@contextmanager
def hil_rig(
    system: ResolvedSystem,
    bus: BusSpec,
    *,
    modules: bool = True,
    boards: Literal["thread", "process"] | None = None,
    wrap: Callable[[can.BusABC], can.BusABC] | None = None,
    filtered: bool = True,
    source: CommandSource | None = None,
    mode: Literal["lockstep", "realtime"] | None = None,
    log: Output | None = None,
    linked: bool = True,
    stop: Callable[[], bool] = lambda: False,
    **bus_kwargs: Any,
) -> Iterator[Rig]:
    """Gateway (the caller's thread) and, with ``modules``, every emulated board on ``bus``;
    ``wrap`` wraps the gateway's bus handle, ``source`` replaces the config's profile, ``log``
    is a trace file of every frame on the bus (``can.Logger``, format by suffix).

    The boards run in a thread, or with ``boards="process"`` (the default in real time,
    ``gateway.realtime.boards``) in a process of their own: on a virtual bus they then reach
    the gateway through a socket pair. ``linked`` (the default): the boards and the gateway
    tell each other their progress, so that a busy host never makes either look late
    (:mod:`thmas_hil.apps.clock`, :mod:`firmware_model.rack`); unlinked boards keep time as
    real boards do. Everything is shut down when the block ends."""
    cfg = system.config
    mode = mode or cfg.gateway.mode
    if boards is None:
        boards = cfg.gateway.realtime.boards if mode == "realtime" else "thread"
    untimed = bus.interface in UNTIMED
    paired = modules and boards == "process" and untimed
    # C boards without faults on a pair: their own C program (nothing of Python between
    # their frames)
    native = paired and cfg.modules.impl == "c" and not cfg.modules.faults
    # boards in real time just below the loop's own priority (they stand for hardware)
    rt = cfg.gateway.realtime
    priority = below(rt.priority, 1) if mode == "realtime" else None
    # ... spinning for each SYNC when it is due, as the gateway's pacer for each step (in
    # lockstep at once after their answers)
    sync = sync_wait(period_of(cfg) if mode == "realtime" else None)
    if log is not None and paired:
        raise BusError(
            "--log with the boards in a process of their own on a virtual bus: the trace "
            "cannot hear their socket pair (gateway.realtime.boards: thread, or a SocketCAN bus)"
        )
    with ExitStack() as stack:
        handle, rack, pid, evidence = _attach_boards(
            stack, system, bus, modules=modules and boards, paired=paired, native=native,
            log=log, priority=priority, sync=sync, linked=linked, stop=stop,
            filtered=filtered, bus_kwargs=bus_kwargs,
        )  # fmt: skip
        if wrap is not None:
            handle = wrap(handle)
            stack.callback(handle.shutdown)
        rates = None if untimed else BitRates.of(bus_kwargs, cfg.can.bitrate, cfg.can.data_bitrate)
        gateway = Gateway(system, handle, source, mode=mode, rates=rates, boards=evidence)
        yield Rig(system, gateway, rack, bus, pid)


def _attach_boards(
    stack: ExitStack,
    system: ResolvedSystem,
    bus: BusSpec,
    *,
    modules: Literal["thread", "process", False],
    paired: bool,
    native: bool,
    log: Output | None,
    priority: int | None,
    sync: tuple[float, float],
    linked: bool,
    stop: Callable[[], bool],
    filtered: bool,
    bus_kwargs: dict[str, Any],
) -> tuple[can.BusABC, ModuleRack | None, int | None, BoardsEvidence | None]:
    """The gateway's bus handle, the trace (``log``) and the emulated boards (``modules``: in
    a thread, in a process, or none): on a virtual bus a process reaches the gateway through a
    socket pair, and ``native`` C boards there are their own program (spinning for each SYNC
    of ``sync``: the period, 0 in lockstep, and the spin). Returns the handle, the
    boards' rack (in a thread), their process and their evidence. (The boards set their handle
    up for CAN FD from their own settings.)"""
    codec = system.codec
    options = fd_options(codec.fd, bus_kwargs)
    handle: can.BusABC
    reach: socket.socket | BusSpec
    if paired:
        mine, reach = pair()
        handle = PairBus(mine, str(bus), can_filters=kernel_filters(codec.gateway_ids()))
    else:
        reach = bus
        # only the gateway's frames wake it (unfiltered: error frames pass too, which
        # python-can otherwise filters out in software)
        handle = open_bus(bus, filters=codec.gateway_ids() if filtered else None, **options)
    stack.callback(handle.shutdown)
    if log is not None:  # (a handle of its own: it hears both directions, as candump does)
        stack.callback(Trace(bus, log, **options).close)
    if not modules:
        return handle, None, None, None
    if native:
        assert isinstance(reach, socket.socket)
        program = native_process(system.config, system.plant, reach, priority, linked=linked,
                                 sync=sync)  # fmt: skip
        pid, evidence = stack.enter_context(program)
        stack.callback(mine.shutdown, socket.SHUT_WR)  # (the boards end with it)
        return handle, None, pid, evidence
    boards = rack_spec(system.config, range(1, system.N + 1), system.plant)
    racked = stack.enter_context(
        rig_boards(boards, reach, process=modules == "process", priority=priority,
                   linked=linked, stop=stop, **bus_kwargs)
    )  # fmt: skip
    if paired:  # after the gateway's last command (its end shut for writing), the boards end
        stack.callback(mine.shutdown, socket.SHUT_WR)
    return handle, racked.rack, racked.pid, racked.evidence


def arm_buses(bus: BusSpec, systems: dict[str, ResolvedSystem]) -> dict[str, BusSpec]:
    """Each arm's bus: its own ``arms[i].bus``, else on the run's virtual default a channel of
    its own (``<bus>-<arm>``), else the run's bus, shared. Arms sharing a bus must use ID
    ranges apart (``arms[i].id_offset``): refused, naming both, when they would not."""
    out: dict[str, BusSpec] = {}
    for name, system in systems.items():
        arm = system.arm
        if arm is not None and arm.bus is not None:  # (the arm's system has it as can.*)
            out[name] = BusSpec(system.config.can.interface, system.config.can.channel)
        elif len(systems) > 1 and bus.interface == "virtual":
            out[name] = BusSpec(bus.interface, f"{bus.channel}-{name}")
        else:
            out[name] = bus
    used: dict[BusSpec, dict[int, str]] = {}
    for i, (name, system) in enumerate(systems.items()):
        ids = set(system.codec.own_ids())
        taken = used.setdefault(out[name], {})
        clash = sorted(ids & taken.keys())
        if clash:
            raise ConfigError(
                f"arms {taken[clash[0]]} and {name} share bus {out[name]} and frame ID "
                f"0x{clash[0]:03X}: give them id_offsets apart (arms[{i}].id_offset) or buses "
                "of their own",
                key=f"arms[{i}].id_offset",
            )
        taken.update(dict.fromkeys(ids, name))
    return out


CREDENTIALS = "zenoh-users"


def loopback_deployment(cfg: Config, folder: Folder) -> Config:
    """``cfg`` with fresh loopback endpoints and fresh credentials in ``folder`` (a 0600 file
    from its first byte, in a 0700 folder of this user's; the sessions read it through the
    folder's descriptor, so renaming the folder changes nothing): one gateway, or with
    ``arms`` one per arm and a Zenoh router they all go through."""
    folder.write(CREDENTIALS, "".join(f"{u}:{secrets.token_urlsafe(18)}\n" for u in ROLES))
    names = [arm.name for arm in cfg.arms] or [GATEWAY]
    update: dict[str, Any] = {
        "gateways": {name: zenoh_endpoint() for name in names},
        "credentials": folder.fd_path(CREDENTIALS),
    }
    if cfg.arms:
        update["router"] = zenoh_endpoint()
    return cfg.derive(zenoh=update)
