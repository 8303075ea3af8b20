"""``thmas-hil supervisor``: the higher layer (sigma(m), the reference) for the gateways of a
system, over Zenoh."""

import argparse
import sys
import time
from typing import Any

from thmas_hil.cli.stopping import StopFlag


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser("supervisor", help="steer the gateways over Zenoh", description=__doc__)
    p.add_argument("--config", required=True, help="system YAML (supervisor.*, zenoh.*)")
    p.add_argument("--gateways", help="comma-separated names from zenoh.gateways (default all)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument(
        "--until-gone", action="store_true", help="stop once every gateway has come and gone"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.apps.supervisor import Supervisor
    from thmas_hil.apps.zenoh_roles import SUPERVISOR_USER, client_spec
    from thmas_hil.transport.zenoh_session import open_session

    cfg = config.load(args.config)
    names = args.gateways.split(",") if args.gateways else sorted(cfg.zenoh.gateways)
    stop = StopFlag().install()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    with open_session(client_spec(cfg, SUPERVISOR_USER, names)) as session:
        sup = Supervisor(session, cfg, names, report=lambda s: print(s, flush=True))
        seen: set[str] = set()

        def done() -> bool:
            seen.update(g for g, v in sup.view.items() if v.alive)
            gone = (
                args.until_gone
                and seen == set(names)
                and not any(v.alive for v in sup.view.values())
            )
            return bool(stop) or gone or (deadline is not None and time.monotonic() > deadline)

        try:
            sup.run(done)
        finally:
            sup.close()
    for g, v in sup.view.items():
        print(
            f"gateway {g}: {v.samples} telemetry samples, {v.applied}/{v.acked} commands "
            f"applied, {len(v.events)} events",
            file=sys.stderr,
        )
    return 0
