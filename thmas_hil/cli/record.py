"""``thmas-hil record``: subscribe to the gateways' telemetry over Zenoh and record it to Rerun
(may run on another host than the gateways)."""

import argparse
import sys
import time
from typing import TYPE_CHECKING, Any

from thmas_hil.cli.common import add_force, add_watch_arguments, output, watched
from thmas_hil.cli.stopping import StopFlag

if TYPE_CHECKING:
    from pathlib import Path

    import zenoh

    from thmas_hil.config import Config
    from thmas_hil.results.link_recorder import LinkRecorder
    from thmas_hil.transport.files import Output


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "record", help="record gateways' telemetry (Zenoh) to Rerun", description=__doc__
    )
    p.add_argument("--config", required=True, help="system YAML (zenoh.*)")
    add_watch_arguments(p)
    p.add_argument("--out", default="recording.rrd", help=".rrd file to write")
    view = p.add_mutually_exclusive_group()
    view.add_argument("--viewer", action="store_true", help="also stream to a viewer on 127.0.0.1")
    view.add_argument("--connect", metavar="URL", help="also stream to a running viewer")
    add_force(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config

    cfg = config.load(args.config)
    with output(args.out, args.force, "recording") as out:
        return _record(args, cfg, out)


def _record(args: argparse.Namespace, cfg: "Config", out: "Output") -> int:
    from thmas_hil.apps.viewer import spawn_viewer
    from thmas_hil.results.link_recorder import LinkRecorder
    from thmas_hil.results.rerun_recorder import Segments, log_currents
    from thmas_hil.system import resolve_arms
    from thmas_hil.transport.files import new_file
    from thmas_hil.transport.zenoh_roles import client_spec
    from thmas_hil.transport.zenoh_session import open_session

    names = watched(args, cfg)
    connect = args.connect
    if args.viewer:
        _, connect = spawn_viewer()
    stop = StopFlag().install()
    # several gateways (the arms of a converter): side by side, as run records them
    # a recording as long as the gateways run: in segments out-2.rrd, ... (bounded memory)
    segments = Segments.open(
        out,
        lambda path: new_file(path, args.force, "recording segment"),
        connect=connect,
        n_modules=cfg.system.N,
        groups=names if len(names) > 1 else None,
    )
    stream = segments.stream
    log_currents(stream, resolve_arms(cfg))
    try:
        with open_session(client_spec(cfg, "recorder", names)) as session:
            link = LinkRecorder(
                session,
                cfg.system.name,
                names,
                stream,
                cfg.system.N,
                cfg.system.Ts,
                live=connect is not None,
                segments=segments,
            )
            link.start()
            _follow(session, link, cfg.system.name, names, args, stop)
            link.close()
    finally:
        stream.disconnect()
    return _report(link, segments.paths)


def _follow(
    session: "zenoh.Session",
    link: "LinkRecorder",
    system: str,
    names: list[str],
    args: argparse.Namespace,
    stop: StopFlag,
) -> None:
    """Record until stopped, ``--duration`` is over or (``--until-gone``) every gateway has
    finished; the gateways' liveliness tokens say who is there."""
    import zenoh

    from thmas_hil.link.keys import SystemKeys

    deadline = None if args.duration is None else time.monotonic() + args.duration
    tokens = session.liveliness().declare_subscriber(
        SystemKeys(system).gateways_alive,
        zenoh.handlers.FifoChannel(1000),
        history=True,
    )
    print(f"recording {', '.join(names)}: waiting for telemetry ...", file=sys.stderr)
    while not stop and (deadline is None or time.monotonic() < deadline):
        time.sleep(0.05)
        while (sample := tokens.try_recv()) is not None:
            g = SystemKeys.gateway_of(str(sample.key_expr))
            if g not in names:
                continue
            alive = sample.kind == zenoh.SampleKind.PUT
            link.presence[g].token(alive, time.monotonic())
            print(f"gateway {g} {'alive: recording' if alive else 'gone'}", file=sys.stderr)
        now = time.monotonic()
        if args.until_gone and all(
            p.finished(now, args.gone_after) for p in link.presence.values()
        ):
            print(f"gateways {', '.join(names)} gone: stopping", file=sys.stderr)
            break
    tokens.undeclare()  # type: ignore[no-untyped-call]


def _report(link: "LinkRecorder", paths: "list[Path]") -> int:
    """What was recorded and lost per gateway; 1 when the recorder stopped on an error."""
    for g, rec in link.recorders.items():
        end = link.ended_at.get(g)
        tail = max(end - link.last_k.get(g, -1), 0) if end is not None else 0
        print(
            f"gateway {g}: {rec.logged} steps recorded, {rec.lost + tail} lost on the way"
            + (f" ({tail} at the end of its run, k = {end})" if tail else ""),
            file=sys.stderr,
        )
    if link.bad or link.events_dropped:
        print(
            f"dropped: {link.bad} bad samples (the first: {link.first_bad}), "
            f"{link.events_dropped} events beyond the rate recorded",
            file=sys.stderr,
        )
    print(f"wrote {' '.join(str(p) for p in paths)}")
    if link.failure is not None:
        print(f"thmas-hil record: error: the recorder stopped: {link.failure}", file=sys.stderr)
        return 1
    return 0
