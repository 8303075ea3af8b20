"""``thmas-hil check TRACE --config C``: a bus trace (this tool's ``--log``, ``candump -L``,
.asc or .blf from a real rig) checked against the protocol and the paper; exit 1 on any
violation. How a board maker proves a board before it joins the loop."""

import argparse
import sys
from typing import Any


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "check", help="check a CAN trace against the protocol and the paper", description=__doc__
    )
    p.add_argument("trace", help="trace file (.log from candump -L or --log, .asc, .blf, ...)")
    p.add_argument("--config", required=True, help="the system YAML the run used")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from thmas_hil import config
    from thmas_hil.errors import ThmasError
    from thmas_hil.protocol.codec import Codec
    from thmas_hil.results.conformance import ConformanceReport, check, read_trace
    from thmas_hil.system import resolve

    cfg = config.load(args.config)
    if not Path(args.trace).is_file():
        raise ThmasError(f"{args.trace}: no such trace file")
    report = ConformanceReport()
    try:
        frames = read_trace(args.trace, Codec(cfg.system.N, cfg.can.id_offset), report)
    except (OSError, ValueError, EOFError) as e:
        raise ThmasError(f"{args.trace}: cannot read the trace: {e}") from None
    result = check(resolve(cfg), frames, report)
    print(f"{args.trace}: {result}")
    if not result.ok:
        print(f"thmas-hil check: {args.trace} does not conform", file=sys.stderr)
        return 1
    return 0
