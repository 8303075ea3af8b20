"""``thmas-hil gateway``: the leader scheduler on a CAN bus, driven by the config's profile."""

import argparse
import sys
from typing import Any

from thmas_hil import config
from thmas_hil.apps.events import Level
from thmas_hil.apps.gateway import Gateway
from thmas_hil.cli.stopping import StopFlag
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import State, Status
from thmas_hil.system import resolve
from thmas_hil.transport.canbus import open_bus


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "gateway", help="run the leader (switching algorithm) on a CAN bus", description=__doc__
    )
    p.add_argument("--config", required=True, help="system YAML")
    p.add_argument(
        "--bus",
        default="virtual:thmas",
        help="INTERFACE:CHANNEL, e.g. socketcan:vcan0 or socketcan:can0; a bare "
        "INTERFACE or nothing uses python-can's config file / CAN_* variables",
    )
    p.add_argument("--bitrate", type=int, help="bit rate for interfaces that set it")
    p.add_argument(
        "--fd", action="store_true", help="open the bus in CAN FD mode (frames stay classic)"
    )
    p.add_argument("--mode", choices=["lockstep", "realtime"], help="override gateway.mode")
    p.add_argument("--steps", type=int, help="override system.steps (K)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    cfg = config.load(args.config)
    system = resolve(cfg, args.steps)
    for w in system.warnings:
        print(w, file=sys.stderr)
    codec = Codec(cfg.system.N, cfg.can.id_offset)
    extra: dict[str, Any] = {}
    if args.bitrate:
        extra["bitrate"] = args.bitrate
    if args.fd:
        extra["fd"] = True
    bus = open_bus(args.bus, filters=codec.ids(State, Status), **extra)
    stop = StopFlag().install()
    gateway = Gateway(system, bus, mode=args.mode)
    gateway.event_hooks.append(
        lambda e: print(e, file=sys.stderr) if e.level >= Level.WARNING else None
    )
    try:
        traj = gateway.run(system.steps, stop=lambda: bool(stop))
    finally:
        bus.shutdown()
    print(
        f"{cfg.system.name}: {traj.steps} steps on {args.bus} ({gateway.mode}); "
        f"alive {len(gateway.liveness.alive)}/{system.N}"
    )
    print(traj.summary_table(cfg.metrics.tolerance))
    c = gateway.counters
    print(
        f"bus: sent {c.tx_frames} (retries {c.tx_retries}, failed {c.tx_failed}), received "
        f"{c.rx_frames}, error frames {c.error_frames}, late steps {c.late_steps}, overruns "
        f"{c.overruns}; frames {gateway.guard.describe()}"
    )
    return 130 if stop else 0
