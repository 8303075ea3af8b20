"""Helpers for HIL tests: a gateway and emulated boards on one python-can virtual bus."""

import itertools
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import can

from firmware_model.rack import ModuleRack
from thmas_hil.apps.gateway import CommandSource, Gateway
from thmas_hil.config import Config
from thmas_hil.system import ResolvedSystem

_channels = itertools.count()


@dataclass
class Rig:
    gateway: Gateway
    rack: ModuleRack
    stop: threading.Event


@contextmanager
def rig(
    cfg: Config,
    system: ResolvedSystem,
    *,
    source: CommandSource | None = None,
    ids: list[int] | None = None,
    bus: Callable[[str], can.BusABC] | None = None,
) -> Iterator[Rig]:
    """Gateway in the caller's thread, every emulated board in a thread of their own;
    ``bus(channel)`` makes the gateway's bus handle (default: plain virtual)."""
    channel = f"hil-{next(_channels)}"
    gw_bus = bus(channel) if bus else can.Bus(interface="virtual", channel=channel)
    rack_bus = can.Bus(interface="virtual", channel=channel)
    rack = ModuleRack(cfg, ids or list(range(1, cfg.system.N + 1)), rack_bus)
    stop = threading.Event()
    rack.start()
    thread = threading.Thread(target=rack.run, args=(stop.is_set, 0.01), daemon=True)
    thread.start()
    try:
        yield Rig(Gateway(system, gw_bus, source), rack, stop)
    finally:
        stop.set()
        thread.join(5)
        gw_bus.shutdown()
        rack_bus.shutdown()
