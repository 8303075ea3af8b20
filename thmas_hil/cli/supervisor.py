"""``thmas-hil supervisor``: the higher layer (sigma(m), the reference) for the gateways of a
system, over Zenoh."""

import argparse
import sys
import time
from typing import TYPE_CHECKING, Any

from thmas_hil.cli.progress import StatusLine
from thmas_hil.cli.stopping import StopFlag

if TYPE_CHECKING:
    from thmas_hil.apps.supervisor import GatewayView


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser("supervisor", help="steer the gateways over Zenoh", description=__doc__)
    p.add_argument("--config", required=True, help="system YAML (supervisor.*, zenoh.*)")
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
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.apps.supervisor import Supervisor
    from thmas_hil.apps.zenoh_roles import SUPERVISOR_USER, client_spec, gateway_names
    from thmas_hil.transport.zenoh_session import open_session

    cfg = config.load(args.config)
    names = args.gateways.split(",") if args.gateways else gateway_names(cfg)
    stop = StopFlag().install()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    with open_session(client_spec(cfg, SUPERVISOR_USER, names)) as session:
        status = StatusLine(enabled=sys.stderr.isatty())
        sup = Supervisor(session, cfg, names, report=status.say)
        seen: set[str] = set()
        print(
            f"supervisor of {cfg.system.name}: waiting for gateways {', '.join(names)} ...",
            file=sys.stderr,
        )

        def ended(v: "GatewayView") -> bool:
            since = v.gone_since
            return not v.alive and (
                v.ended or (since is not None and time.monotonic() - since > args.gone_after)
            )

        def done() -> bool:
            seen.update(g for g, v in sup.view.items() if v.alive)
            if status.due():
                status.show("  ".join(_state(g, v) for g, v in sorted(sup.view.items())))
            gone = (
                args.until_gone and seen == set(names) and all(ended(v) for v in sup.view.values())
            )
            return bool(stop) or gone or (deadline is not None and time.monotonic() > deadline)

        try:
            sup.run(done)
        finally:
            sup.close()
            status.end()
    for g, v in sup.view.items():
        print(
            f"gateway {g}: {v.samples} telemetry samples, {v.applied}/{v.acked} commands "
            f"applied, {len(v.events)} events",
            file=sys.stderr,
        )
    return 0


def _state(name: str, view: "GatewayView") -> str:
    t = view.latest
    if not view.alive or t is None:
        return f"{name}: {'gone' if t is not None else 'waiting'}"
    return f"{name}: k {t.k} sigma {t.sigma} error {t.error:.3g}"
