"""``thmas-hil check TRACE --config C``: a bus trace (this tool's ``--log``, ``candump -L``,
.asc or .blf from a real rig) checked against the protocol and the paper; exit 1 on any
violation. How a board maker proves a board before it joins the loop."""

import argparse
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any

from thmas_hil.cli.common import add_force, output, positive_int

if TYPE_CHECKING:
    from thmas_hil.config import Config
    from thmas_hil.protocol.frames import Frame
    from thmas_hil.results.conformance import ConformanceReport
    from thmas_hil.system import ResolvedSystem
    from thmas_hil.transport.files import Output


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "check", help="check a CAN trace against the protocol and the paper", description=__doc__
    )
    p.add_argument("trace", help="trace file (.log from candump -L or --log, .asc, .blf, ...)")
    p.add_argument("--config", required=True, help="the system YAML the run used")
    p.add_argument(
        "--rrd", help="also write the decoded trace as a Rerun recording (the entities of run)"
    )
    p.add_argument("--steps", type=positive_int, help="the run's K, if it overrode system.steps")
    p.add_argument(
        "--partial",
        action="store_true",
        help="check a trace that ends before the run's K steps (else that is a violation)",
    )
    add_force(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.errors import ThmasError

    cfg = config.load(args.config)
    if not Path(args.trace).is_file():
        raise ThmasError(f"{args.trace}: no such trace file")
    with ExitStack() as stack:
        rrd = None
        if args.rrd is not None:
            rrd = stack.enter_context(output(args.rrd, args.force, "recording"))
        return _check(args, cfg, rrd)


def _check(args: argparse.Namespace, cfg: "Config", rrd: "Output | None") -> int:
    from thmas_hil.results.conformance import ConformanceReport, check, read_trace
    from thmas_hil.system import codec_for, resolve

    report = ConformanceReport()
    frames = read_trace(args.trace, codec_for(cfg), report)
    system = resolve(cfg, args.steps)
    if rrd is None:
        result = check(system, frames, report, partial=args.partial)
    else:
        result = _check_recorded(system, frames, report, rrd, args.partial)
    print(f"{args.trace}: {result}")
    if not result.ok:
        print(f"thmas-hil check: {args.trace} does not conform", file=sys.stderr)
        return 1
    return 0


def _check_recorded(
    system: "ResolvedSystem",
    frames: list[tuple[float, "Frame"]],
    report: "ConformanceReport",
    rrd: "Output",
    partial: bool,
) -> "ConformanceReport":
    """``check`` with each step also logged to ``rrd`` under the entities of ``run``."""
    from thmas_hil.results.conformance import check
    from thmas_hil.results.rerun_recorder import RerunRecorder, open_stream

    stream = open_stream(rrd, n_modules=system.N)
    recorder = RerunRecorder(stream, system.N, system.config.system.Ts)
    try:
        result = check(system, frames, report, on_step=recorder.on_telemetry, partial=partial)
        recorder.flush()
    finally:
        stream.disconnect()
    print(f"wrote {rrd.path}  (open it with: rerun {rrd.path})", file=sys.stderr)
    return result
