"""``thmas-hil simulate CONFIG``: the closed loop in numpy, no bus."""

import argparse
import sys
from contextlib import ExitStack
from typing import TYPE_CHECKING, Any

from thmas_hil.cli.common import add_force, output, positive_int
from thmas_hil.cli.progress import ProgressBar

if TYPE_CHECKING:
    from thmas_hil.config import Config
    from thmas_hil.transport.files import Output


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser("simulate", help="simulate the closed loop (no bus)", description=__doc__)
    p.add_argument("config", help="YAML config, e.g. config/mmc.yaml")
    p.add_argument("--out", help="write the run to this .npz file")
    p.add_argument("--rrd", help="also write a Rerun recording of the run to this file")
    p.add_argument("--steps", type=positive_int, help="override system.steps (K)")
    p.add_argument(
        "--kernel",
        choices=["compiled", "numpy"],
        default="compiled",
        help="the compiled closed loop (default) or the numpy reference (equal bit for bit)",
    )
    add_force(p)
    p.add_argument("--scheduler", help="override control.scheduler (paper, rotating, sorted, ...)")
    p.add_argument(
        "--frames",
        choices=["float64", "float32"],
        default="float64",
        help="precision agents hear each other with (float32 = as on the CAN bus)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config

    cfg = config.load(args.config)
    with ExitStack() as stack:  # the outputs made before the run (none half-written after)
        npz = None
        if args.out:
            name = args.out if args.out.endswith(".npz") else f"{args.out}.npz"
            npz = stack.enter_context(output(name, args.force, "trajectory"))
        rrd = (
            None if not args.rrd else stack.enter_context(output(args.rrd, args.force, "recording"))
        )
        return _simulate(args, cfg, npz, rrd)


def _simulate(
    args: argparse.Namespace, cfg: "Config", npz: "Output | None", rrd: "Output | None"
) -> int:
    from thmas_hil.simulation.simulator import measure
    from thmas_hil.system import resolve

    system = resolve(cfg, args.steps)
    for w in system.warnings:
        print(w, file=sys.stderr)
    keep = bool(args.out or args.rrd)  # else no K x N arrays: the metrics, taken on the fly
    bar = ProgressBar(enabled=system.steps >= 200_000 or sys.stderr.isatty())
    traj, got = measure(
        system,
        keep_trajectory=keep,
        tolerance=cfg.metrics.tolerance,
        scheduler_name=args.scheduler,
        heard=args.frames,
        kernel=args.kernel,
        progress=bar,
    )
    sched = args.scheduler or cfg.control.scheduler
    print(
        f"{cfg.system.name}: N = {system.N}, K = {system.steps}, scheduler {sched}, "
        f"{'quantised' if cfg.control.quantised else 'continuous'} inputs, "
        f"w = {system.w_max:g}, k_fb = {cfg.control.k_fb:g}"
    )
    print(got.table(cfg.model_dump(mode="json")))
    if npz is not None:
        assert traj is not None
        traj.save(npz.file)
        print(f"wrote {npz.path}")
    if rrd is not None:
        from thmas_hil.results.rerun_recorder import RerunRecorder, open_stream  # 0.4 s: when asked

        assert traj is not None
        stream = open_stream(rrd, n_modules=cfg.system.N)
        RerunRecorder(stream, cfg.system.N, cfg.system.Ts).log_trajectory(traj)
        stream.disconnect()
        print(f"wrote {rrd.path} (open it with: rerun {rrd.path})")
    return 0
