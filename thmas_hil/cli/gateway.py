"""``thmas-hil gateway``: the leader scheduler on a CAN bus, driven by the config's profile or,
with ``--zenoh``, by a supervisor."""

import argparse
import sys
import time
from contextlib import ExitStack
from typing import TYPE_CHECKING, Any

from thmas_hil.cli.common import (
    add_boards,
    add_bus_arguments,
    add_force,
    positive_int,
    resolve_bus,
)
from thmas_hil.cli.progress import ProgressBar
from thmas_hil.cli.stopping import StopFlag

if TYPE_CHECKING:
    import zenoh

    from thmas_hil.apps.bridge import GatewayBridge
    from thmas_hil.apps.gateway import Gateway
    from thmas_hil.apps.supervisor import Policy
    from thmas_hil.config import BusSpec, Config
    from thmas_hil.results.trajectory import Trajectory
    from thmas_hil.system import ResolvedSystem


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "gateway", help="run the leader (switching algorithm) on a CAN bus", description=__doc__
    )
    p.add_argument("--config", required=True, help="system YAML")
    if full:
        add_bus_arguments(p)
    p.add_argument("--mode", choices=["lockstep", "realtime"], help="override gateway.mode")
    p.add_argument("--steps", type=positive_int, help="override system.steps (K)")
    p.add_argument(
        "--zenoh",
        action="store_true",
        help="publish telemetry and take commands from the supervisor over Zenoh",
    )
    p.add_argument(
        "--name",
        default=None,
        help="this gateway's name: an arm of a three-phase config, else one of zenoh.gateways "
        "(default: the first)",
    )
    p.add_argument(
        "--wait-supervisor",
        type=float,
        default=0.0,
        metavar="S",
        help="with --zenoh: wait up to S seconds for the supervisor before starting",
    )
    p.add_argument(
        "--wait-recorder",
        type=float,
        default=0.0,
        metavar="S",
        help="with --zenoh: wait up to S seconds for a recorder to take the telemetry before "
        "step 0 (where losing the first steps matters)",
    )
    p.add_argument(
        "--with-modules",
        action="store_true",
        help="also emulate every module (on the same bus; see --boards)",
    )
    add_boards(p)
    add_force(p)
    p.set_defaults(run=run)


def wait_for_supervisor(
    session: "zenoh.Session",
    system_name: str,
    timeout: float,
    bridge: "GatewayBridge",
    policy: "Policy",
    name: str,
    stop: "StopFlag",
) -> bool:
    """Up to ``timeout`` s for the supervisor, then for the decisions its policy sends a
    gateway before its first step (so that each applies at its own boundary); Ctrl-C or
    SIGTERM meanwhile: :class:`StoppedError` within half a second."""
    from thmas_hil.apps.bridge import wait_for
    from thmas_hil.link.keys import SystemKeys

    key = SystemKeys(system_name).supervisor_alive
    began = time.monotonic()
    if not wait_for(
        lambda: any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)),
        timeout,
        lambda: bool(stop),
        "the supervisor",
    ):
        return False
    wanted = policy.pending(name)
    left = timeout - (time.monotonic() - began)
    return wait_for(
        lambda: bridge.poll() >= wanted, left, lambda: bool(stop), "the supervisor's decisions"
    )


def run(args: argparse.Namespace) -> int:
    from thmas_hil.assembly import hil_rig

    cfg, name, own, system = _own_system(args)
    bus, extra = resolve_bus(args, own, "virtual:thmas")
    stop = StopFlag().install()
    with ExitStack() as stack:
        log = None
        if args.log is not None:  # made before anything runs: a bad one is a line
            from thmas_hil.transport.canbus import trace_output

            log = stack.enter_context(trace_output(args.log, args.force))
        rig = stack.enter_context(
            hil_rig(
                system,
                bus,
                modules=args.with_modules,
                boards=args.boards,
                mode=args.mode,
                log=log,
                stop=lambda: bool(stop),
                **extra,
            )
        )
        gateway = rig.gateway
        bar = _progress(gateway, system.steps)
        if args.zenoh:
            _link(args, cfg, name, gateway, stack, stop)
        print(
            f"gateway {name}: {system.steps} steps on {bus} ({gateway.mode})"
            + ("" if args.with_modules else f", waiting for the {system.N} modules' answers")
            + " ...",
            file=sys.stderr,
        )
        traj = gateway.run(system.steps, stop=lambda: bool(stop))
        bar.end()
    print(_report(cfg.system.name, bus, gateway, traj, cfg.metrics.tolerance))
    if (failure := gateway.verdict()) is not None:
        print(f"thmas-hil gateway: error: {failure}", file=sys.stderr)
        return 1
    return 130 if stop else 0


def _own_system(
    args: argparse.Namespace,
) -> tuple["Config", str, "Config", "ResolvedSystem"]:
    """The config, the gateway's name, its own (arm's) config and its system resolved: an
    arm's gateway runs its arm's system (its plant's phase, modulation, bus, ID offset)."""
    from thmas_hil import config
    from thmas_hil.errors import ConfigError
    from thmas_hil.system import arm_named, resolve
    from thmas_hil.transport.zenoh_roles import gateway_names

    cfg = config.load(args.config)
    names = gateway_names(cfg)
    name = args.name or names[0]
    if name not in names:
        raise ConfigError(f"--name {name}: the system's gateways are {', '.join(names)}")
    own = arm_named(cfg, name if cfg.arms else None, args.steps)
    system = resolve(own, args.steps)
    for w in system.warnings:
        print(w, file=sys.stderr)
    return cfg, name, own, system


def _progress(gateway: "Gateway", steps: int) -> ProgressBar:
    """A progress bar on a terminal, fed by the gateway's telemetry, its warnings above it."""
    from thmas_hil.link.messages import Level

    bar = ProgressBar(enabled=sys.stderr.isatty())
    gateway.event_hooks.append(lambda e: bar.say(str(e)) if e.level >= Level.WARNING else None)
    gateway.hooks.append(
        lambda t: (
            bar(t.k + 1, steps, f"sigma {t.sigma}  alive {len(t.alive)}")
            if t.k < steps and bar.due()
            else None
        )
    )
    return bar


def _link(
    args: argparse.Namespace,
    cfg: "Config",
    name: str,
    gateway: "Gateway",
    stack: ExitStack,
    stop: StopFlag,
) -> None:
    """``--zenoh``: the gateway's session, its bridge (telemetry out, commands in), and with
    ``--wait-supervisor`` the wait for the supervisor and the decisions it sends ahead."""
    from thmas_hil.apps.bridge import GatewayBridge
    from thmas_hil.apps.supervisor import policy_for
    from thmas_hil.transport.zenoh_roles import gateway_spec
    from thmas_hil.transport.zenoh_session import open_session

    where = cfg.zenoh.router or cfg.zenoh.gateways.get(name)
    spec = gateway_spec(cfg, name)
    if spec.credentials is None:
        print(
            f"gateway {name}: WARNING: Zenoh authentication is off (no zenoh.credentials / "
            f"THMAS_ZENOH_CREDENTIALS): any peer that reaches {where} can command this gateway",
            file=sys.stderr,
        )
    session = stack.enter_context(open_session(spec))
    lossless = gateway.clock.mode == "lockstep"
    bridge = GatewayBridge.from_config(session, cfg, name, lossless=lossless)
    stack.callback(bridge.close)
    policy = policy_for(cfg, {name: gateway.system})
    bridge.attach(gateway, policy.every_period)
    if args.wait_recorder:
        _wait_recorder(bridge, name, args.wait_recorder, stop)
    if not args.wait_supervisor:
        return
    print(
        f"gateway {name}: waiting up to {args.wait_supervisor} s for the supervisor on {where} ...",
        file=sys.stderr,
    )
    if not wait_for_supervisor(
        session, cfg.system.name, args.wait_supervisor, bridge, policy, name, stop
    ):
        print(
            f"gateway {name}: no supervisor (or not all its decisions) after "
            f"{args.wait_supervisor} s; running on the config's first decisions",
            file=sys.stderr,
        )


def _wait_recorder(bridge: "GatewayBridge", name: str, timeout: float, stop: StopFlag) -> None:
    """Up to ``timeout`` s until a recorder takes this gateway's telemetry (its token and its
    subscriber are here); Ctrl-C or SIGTERM meanwhile: :class:`StoppedError`."""
    from thmas_hil.apps.bridge import wait_for

    print(f"gateway {name}: waiting up to {timeout:g} s for a recorder ...", file=sys.stderr)
    if not wait_for(bridge.subscribed, timeout, lambda: bool(stop), "a recorder"):
        print(f"gateway {name}: no recorder after {timeout:g} s; running", file=sys.stderr)


def _report(
    system: str, bus: "BusSpec", gateway: "Gateway", traj: "Trajectory", tolerance: float | None
) -> str:
    """What ``thmas-hil gateway`` prints at the end."""
    c = gateway.counters
    return "\n".join((
        f"{system}: {traj.steps} steps on {bus} ({gateway.mode}); "
        f"alive {len(gateway.liveness.alive)}/{gateway.N}",
        traj.summary_table(tolerance),
        f"bus: sent {c.tx_frames} (retries {c.tx_retries}, failed {c.tx_failed}), received "
        f"{c.rx_frames}, error frames {c.error_frames}, late steps {c.late_steps}, overruns "
        f"{c.overruns}; frames {gateway.guard.describe()}",
        str(gateway.timing()),
    ))  # fmt: skip
