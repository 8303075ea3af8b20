"""``thmas-hil modules``: emulated module boards (firmware_model) on a CAN bus."""

import argparse
import os
import sys
import time
from typing import Any

from thmas_hil.cli.common import add_bus_arguments, resolve_bus
from thmas_hil.cli.stopping import StopFlag


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "modules", help="run emulated module boards on a CAN bus", description=__doc__
    )
    p.add_argument("--config", required=True, help="system YAML (plant, N, initial states)")
    if full:
        add_bus_arguments(p, log=False)
    p.add_argument("--ids", help="module ids to emulate, e.g. 1-12 or 1,3 (default all)")
    p.add_argument(
        "--arm", help="of a three-phase config: the arm whose boards these are (default the first)"
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument(
        "--impl",
        choices=["python", "c"],
        help="the boards' firmware: the Python reference or the C core (override modules.impl)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.assembly import module_rack, native_boards, parse_ids, rack_spec
    from thmas_hil.errors import ConfigError
    from thmas_hil.system import arm_named, plant_for

    whole = config.load(args.config)
    if args.arm is not None and not whole.arms:
        raise ConfigError(f"--arm {args.arm}: {args.config} has no arms")
    cfg = arm_named(whole, args.arm)
    n = cfg.system.N
    try:
        ids = parse_ids(args.ids, n) if args.ids else list(range(1, n + 1))
    except ValueError as e:
        raise config.ConfigError(str(e)) from None
    bus_name, kwargs = resolve_bus(args, cfg, "virtual:thmas")
    plant = plant_for(cfg)
    native = native_boards(cfg, plant, bus_name, ids, args.impl, args.duration)
    if native is not None:  # the C boards on SocketCAN: the standalone program itself
        print(f"modules {ids[0]}..{ids[-1]}: {' '.join(native)}", file=sys.stderr, flush=True)
        os.execv(native[0], native)
    stop = StopFlag().install()
    rack = module_rack(rack_spec(cfg, ids, plant, args.impl), bus_name, **kwargs)
    bus = rack.bus
    deadline = None if args.duration is None else time.monotonic() + args.duration
    print(
        f"modules {ids[0]}..{ids[-1]} ({len(ids)}) of {cfg.system.name} on {bus_name}",
        file=sys.stderr,
    )
    try:
        rack.start()
        rack.run(lambda: bool(stop) or (deadline is not None and time.monotonic() > deadline))
    finally:
        bus.shutdown()
    for board in rack.boards:
        c = board.counters
        print(
            f"module {board.module}: {board.nmt.name.lower()} ({board.impl}), x = {board.x:.6g}, "
            f"steps {c.steps}, active {c.active_steps}, neighbour missing "
            f"{c.neighbour_missing}, watchdog trips {c.watchdog_trips}, frames dropped "
            f"{sum(c.rejected.values())}"
        )
    print(
        f"frames {rack.describe()}; older than the watchdog (dropped, not replayed) "
        f"{rack.stale_frames}"
    )
    return 0
