"""``thmas-hil run CONFIG``: gateway, emulated modules, supervisor and recorder in one command,
on embedded defaults (python-can virtual bus, Zenoh peers on loopback, a .rrd file)."""

import argparse
import datetime
import sys
from pathlib import Path
from typing import Any

from thmas_hil.cli.common import add_bus_arguments, add_force, output, positive_int, resolve_bus
from thmas_hil.cli.progress import ProgressBar
from thmas_hil.cli.stopping import StopFlag
from thmas_hil.errors import ThmasError


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "run",
        help="run the whole HIL system (gateway, modules, supervisor, recorder)",
        description=__doc__,
    )
    p.add_argument("config", help="system YAML, e.g. config/mmc.yaml")
    if full:
        add_bus_arguments(p)
    p.add_argument("--steps", type=positive_int, help="override system.steps (K)")
    p.add_argument("--out", help="run folder (default runs/<system>-<time>)")
    add_force(p)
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


def run_folder(name: str, out: str | None, force: bool) -> Path:
    """The run's folder: ``--out`` (refused when it exists, unless ``--force``) or a new
    ``runs/<system>-<time>[-n]`` that no other run shares."""
    if out is not None:
        folder = output(out, force, "run folder")
        folder.mkdir(parents=True, exist_ok=True)
        return folder
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    Path("runs").mkdir(exist_ok=True)
    for n in range(1, 1000):
        folder = Path("runs") / (f"{name}-{stamp}" + (f"-{n}" if n > 1 else ""))
        try:
            folder.mkdir()
            return folder
        except FileExistsError:
            continue
    raise ThmasError(f"runs/{name}-{stamp}: no free run folder name")


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.apps.viewer import spawn_viewer
    from thmas_hil.assembly import run_system
    from thmas_hil.link.messages import Level, StepTelemetry

    cfg = config.load(args.config)
    if args.impl:
        cfg = cfg.model_copy(update={"modules": cfg.modules.model_copy(update={"impl": args.impl})})
    folder = run_folder(cfg.system.name, args.out, args.force)
    bus, bus_kwargs = resolve_bus(args, cfg, f"virtual:run-{folder.name}")
    steps = args.steps or cfg.system.steps
    stop = StopFlag().install()
    connect = args.connect
    if args.viewer:
        _, connect = spawn_viewer()
    bar = ProgressBar(enabled=sys.stderr.isatty())

    def progress(t: StepTelemetry) -> None:
        # the last record is x(K), after the last step
        if t.k < steps and (bar.due() or t.k + 1 == steps):
            bar(t.k + 1, steps, f"sigma {t.sigma}  error {t.error:.4g}")

    print(
        f"{cfg.system.name}: N = {cfg.system.N}, K = {steps}, bus {bus}, run folder {folder}",
        file=sys.stderr,
    )
    results = run_system(
        cfg,
        folder,
        bus=bus,
        bus_kwargs=bus_kwargs,
        log=args.log,
        steps=args.steps,
        connect=connect,
        progress=progress,
        stop=lambda: bool(stop),
        warn=lambda w: print(w, file=sys.stderr),
    )
    failures = []
    for name, result in results.items():
        traj = result.trajectory
        title = f"{cfg.system.name} arm {name}" if cfg.arms else cfg.system.name
        print(
            f"\n{title}: {traj.steps} of {steps} steps"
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
        if result.failure is not None:
            failures.append(f"{title}: {result.failure}")
    first = next(iter(results.values()))
    print(f"recording: {first.recording}  (open it with: rerun {first.recording})")
    for failure in failures:
        print(f"thmas-hil run: error: {failure}", file=sys.stderr)
    if failures:
        return 1
    return 130 if first.stopped else 0
