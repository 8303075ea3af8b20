"""``thmas-hil router``: the Zenoh router of a deployment. Gateways, supervisor and recorder
connect to it as clients (``zenoh.router``); it checks every account's password and applies
the roles' deny-by-default access control to all it routes."""

import argparse
import sys
import time
from typing import Any

from thmas_hil.cli.stopping import StopFlag


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "router", help="run the Zenoh router the apps connect to", description=__doc__
    )
    p.add_argument("--config", required=True, help="system YAML (zenoh.router, credentials)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.transport.zenoh_roles import router_spec
    from thmas_hil.transport.zenoh_session import open_session

    cfg = config.load(args.config)
    spec = router_spec(cfg)
    if spec.access_control is None:
        print(
            "router: WARNING: no zenoh.credentials: anyone who reaches "
            f"{cfg.zenoh.router} can publish and command",
            file=sys.stderr,
        )
    stop = StopFlag().install()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    with open_session(spec):
        print(f"router: routing {cfg.system.name} on {cfg.zenoh.router}", file=sys.stderr)
        while not stop and (deadline is None or time.monotonic() < deadline):
            time.sleep(0.1)
    return 130 if stop else 0
