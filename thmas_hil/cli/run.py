"""``thmas-hil run CONFIG``: gateway, emulated modules, supervisor and recorder in one command,
on embedded defaults (python-can virtual bus, Zenoh peers on loopback, a .rrd file)."""

import argparse
import sys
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
    from thmas_hil.config import Config
    from thmas_hil.transport.files import Folder, Output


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
    add_boards(p)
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
    from thmas_hil.transport.files import Folder

    cfg = config.load(args.config)
    if args.impl:
        cfg = cfg.derive(modules={"impl": args.impl})
    # every output made before anything runs: a bad one is a line, not a run folder left
    with ExitStack() as stack:
        log = None
        if args.log is not None:
            from thmas_hil.transport.canbus import trace_output

            log = stack.enter_context(trace_output(args.log, args.force))
        folder = stack.enter_context(Folder.for_run(cfg.system.name, args.out, args.force))
        return _run(args, cfg, folder, log)


def _run(args: argparse.Namespace, cfg: "Config", folder: "Folder", log: "Output | None") -> int:
    from thmas_hil.apps.viewer import spawn_viewer
    from thmas_hil.link.messages import StepTelemetry
    from thmas_hil.runner import run_system

    bus, bus_kwargs = resolve_bus(args, cfg, f"virtual:run-{folder.path.name}")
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
        f"{cfg.system.name}: N = {cfg.system.N}, K = {steps}, bus {bus}, run folder {folder.path}",
        file=sys.stderr,
    )
    results = run_system(
        cfg,
        folder,
        bus=bus,
        bus_kwargs=bus_kwargs,
        log=log,
        boards=args.boards,
        steps=args.steps,
        connect=connect,
        progress=progress,
        stop=lambda: bool(stop),
        warn=lambda w: print(w, file=sys.stderr),
    )
    failures = []
    for name, result in results.items():
        title = f"{cfg.system.name} arm {name}" if cfg.arms else cfg.system.name
        print(f"\n{result.report(title, steps, cfg.metrics.tolerance)}")
        if result.failure is not None:
            failures.append(f"{title}: {result.failure}")
    first = next(iter(results.values()))
    files = " ".join(str(p) for p in first.segments)
    print(f"recording: {files}  (open it with: rerun {files})")
    for failure in failures:
        print(f"thmas-hil run: error: {failure}", file=sys.stderr)
    if failures:
        return 1
    return 130 if first.stopped else 0
