"""``thmas-hil supervisor``: the higher layer (sigma(m), the reference) for the gateways of a
system, over Zenoh."""

import argparse
import sys
import time
from typing import TYPE_CHECKING, Any

from thmas_hil.cli.common import add_watch_arguments, watched
from thmas_hil.cli.progress import StatusLine
from thmas_hil.cli.stopping import StopFlag

if TYPE_CHECKING:
    from thmas_hil.apps.supervisor import GatewayView


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser("supervisor", help="steer the gateways over Zenoh", description=__doc__)
    p.add_argument("--config", required=True, help="system YAML (supervisor.*, zenoh.*)")
    add_watch_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.apps.supervisor import Supervisor, policy_for
    from thmas_hil.system import resolve_arms
    from thmas_hil.transport.zenoh_roles import SUPERVISOR_USER, client_spec
    from thmas_hil.transport.zenoh_session import open_session

    cfg = config.load(args.config)
    names = watched(args, cfg)
    stop = StopFlag().install()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    with open_session(client_spec(cfg, SUPERVISOR_USER, names)) as session:
        status = StatusLine(enabled=sys.stderr.isatty())
        policy = policy_for(cfg, resolve_arms(cfg))
        sup = Supervisor(session, cfg, names, policy, report=status.say)
        print(
            f"supervisor of {cfg.system.name}: waiting for gateways {', '.join(names)} ...",
            file=sys.stderr,
        )

        def done() -> bool:
            if status.due():
                status.show("  ".join(_state(g, v) for g, v in sorted(sup.view.items())))
            now = time.monotonic()
            gone = args.until_gone and all(
                v.finished(now, args.gone_after) for v in sup.view.values()
            )
            return bool(stop) or gone or (deadline is not None and now > deadline)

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
