"""``thmas-hil run CONFIG``: gateway, emulated modules, supervisor and recorder in one command,
on embedded defaults (python-can virtual bus, Zenoh peers on loopback, a .rrd file)."""

import argparse
import datetime
import sys
from pathlib import Path
from typing import Any

from thmas_hil.cli.progress import ProgressBar
from thmas_hil.cli.stopping import StopFlag


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "run",
        help="run the whole HIL system (gateway, modules, supervisor, recorder)",
        description=__doc__,
    )
    p.add_argument("config", help="system YAML, e.g. config/mmc.yaml")
    p.add_argument(
        "--bus",
        default=None,
        help="INTERFACE:CHANNEL (default a fresh python-can virtual bus), e.g. socketcan:vcan0",
    )
    p.add_argument("--steps", type=int, help="override system.steps (K)")
    p.add_argument("--out", help="run folder (default runs/<system>-<time>)")
    p.add_argument(
        "--impl",
        choices=["python", "c"],
        help="the emulated boards' firmware: the Python reference or the C core "
        "(override modules.impl)",
    )
    view = p.add_mutually_exclusive_group()
    view.add_argument(
        "--viewer", action="store_true", help="also stream to a Rerun viewer it starts on 127.0.0.1"
    )
    view.add_argument(
        "--connect",
        metavar="URL",
        help="also stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.apps.viewer import spawn_viewer
    from thmas_hil.assembly import run_system
    from thmas_hil.link.messages import Level, StepTelemetry

    cfg = config.load(args.config)
    if args.impl:
        cfg = cfg.model_copy(update={"modules": cfg.modules.model_copy(update={"impl": args.impl})})
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    folder = Path(args.out) if args.out else Path("runs") / f"{cfg.system.name}-{stamp}"
    bus = args.bus or f"virtual:run-{cfg.system.name}-{stamp}"
    steps = args.steps or cfg.system.steps
    stop = StopFlag().install()
    connect = args.connect
    if args.viewer:
        _, connect = spawn_viewer()
    bar = ProgressBar(enabled=sys.stderr.isatty())

    def progress(t: StepTelemetry) -> None:
        if t.k < steps:  # the last record is x(K), after the last step
            bar(t.k + 1, steps, f"sigma {t.sigma}  error {t.error:.4g}")

    print(
        f"{cfg.system.name}: N = {cfg.system.N}, K = {steps}, bus {bus}, run folder {folder}",
        file=sys.stderr,
    )
    result = run_system(
        cfg,
        folder,
        bus=bus,
        steps=args.steps,
        connect=connect,
        progress=progress,
        stop=lambda: bool(stop),
        warn=lambda w: print(w, file=sys.stderr),
    )
    traj = result.trajectory
    print(
        f"\n{cfg.system.name}: {traj.steps} of {steps} steps"
        f"{' (stopped: modules in safe state)' if result.stopped else ''}"
    )
    print(traj.summary_table(cfg.metrics.tolerance))
    c = result.counters
    faults = [e for e in result.events if e.level >= Level.WARNING]
    print(
        f"faults and warnings: {len(faults)}; frames rejected {c['rejected']}, send failures "
        f"{c['tx_failed']}, late steps {c['late_steps']}, telemetry dropped "
        f"{c['telemetry_dropped']}, lost by the recorder {result.lost_by_recorder}"
    )
    print(result.timing)
    print(f"recording: {result.recording}  (open it with: rerun {result.recording})")
    if result.failure is not None:
        print(f"thmas-hil run: error: {result.failure}", file=sys.stderr)
        return 1
    return 130 if result.stopped else 0
