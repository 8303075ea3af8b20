"""``thmas-hil record``: subscribe to the gateways' telemetry over Zenoh and record it to Rerun
(may run on another host than the gateways)."""

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from thmas_hil.cli.common import add_force, output
from thmas_hil.cli.stopping import StopFlag


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "record", help="record gateways' telemetry (Zenoh) to Rerun", description=__doc__
    )
    p.add_argument("--config", required=True, help="system YAML (zenoh.*)")
    p.add_argument(
        "--gateways",
        help="comma-separated gateway names (default all: the arms, or zenoh.gateways)",
    )
    p.add_argument("--out", default="recording.rrd", help=".rrd file to write")
    view = p.add_mutually_exclusive_group()
    view.add_argument("--viewer", action="store_true", help="also stream to a viewer on 127.0.0.1")
    view.add_argument("--connect", metavar="URL", help="also stream to a running viewer")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument(
        "--until-gone",
        action="store_true",
        help="stop when every gateway has ended its run and gone (or been gone for "
        "--gone-after s); a gateway gone for a while (link cut, router restart) is waited for",
    )
    p.add_argument(
        "--gone-after",
        type=float,
        default=60.0,
        metavar="S",
        help="with --until-gone: a gateway gone this long without ending its run counts as "
        "ended (60)",
    )
    add_force(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from thmas_hil import config
    from thmas_hil.apps.viewer import spawn_viewer
    from thmas_hil.apps.zenoh_roles import client_spec, gateway_names
    from thmas_hil.assembly import log_currents
    from thmas_hil.link.keys import SystemKeys
    from thmas_hil.results.link_recorder import LinkRecorder
    from thmas_hil.results.rerun_recorder import open_stream
    from thmas_hil.transport.zenoh_session import open_session

    cfg = config.load(args.config)
    output(args.out, args.force, "recording")
    names = args.gateways.split(",") if args.gateways else gateway_names(cfg)
    connect = args.connect
    if args.viewer:
        _, connect = spawn_viewer()
    stop = StopFlag().install()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    # several gateways (the arms of a converter): side by side, as run records them
    stream = open_stream(
        Path(args.out),
        connect=connect,
        n_modules=cfg.system.N,
        groups=names if len(names) > 1 else None,
    )
    log_currents(stream, cfg)
    try:
        with open_session(client_spec(cfg, "recorder", names)) as session:
            link = LinkRecorder(
                session, cfg.system.name, names, stream, cfg.system.N, cfg.system.Ts
            )
            link.start()
            tokens = session.liveliness().declare_subscriber(
                SystemKeys(cfg.system.name).gateways_alive,
                zenoh.handlers.FifoChannel(1000),
                history=True,
            )
            now: set[str] = set()
            seen: set[str] = set()
            gone_at: dict[str, float] = {}
            print(f"recording {', '.join(names)}: waiting for telemetry ...", file=sys.stderr)
            while not stop and (deadline is None or time.monotonic() < deadline):
                time.sleep(0.05)
                while (sample := tokens.try_recv()) is not None:
                    g = SystemKeys.gateway_of(str(sample.key_expr))
                    if g not in names:
                        continue
                    if sample.kind == zenoh.SampleKind.PUT:
                        now.add(g)
                        seen.add(g)
                        link.ended.discard(g)
                        print(f"gateway {g} alive: recording", file=sys.stderr)
                    else:
                        now.discard(g)
                        gone_at[g] = time.monotonic()
                        print(f"gateway {g} gone", file=sys.stderr)
                finished = {
                    g
                    for g in seen - now
                    if g in link.ended or time.monotonic() - gone_at[g] > args.gone_after
                }
                if args.until_gone and seen and finished == seen:
                    print(f"gateways {', '.join(sorted(seen))} gone: stopping", file=sys.stderr)
                    break
            tokens.undeclare()  # type: ignore[no-untyped-call]
            link.close()
    finally:
        stream.disconnect()
    for g, rec in link.recorders.items():
        print(
            f"gateway {g}: {rec.logged} steps recorded, {rec.lost} lost on the way", file=sys.stderr
        )
    print(f"wrote {args.out}")
    return 0
