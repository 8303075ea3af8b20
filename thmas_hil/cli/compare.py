"""``thmas-hil compare CONFIG``: the system over a grid of schedulers, topologies, sigma and
k_fb, each over seeds of random initial states: a table of settling time, limit cycle, RMS
error, duty spread, switching rate and worst module (mean ± spread), a CSV of every run and a
PNG (consensus error over time per case, duty per module per case)."""

import argparse
import sys
from contextlib import ExitStack
from typing import Any

from thmas_hil.cli.common import add_force, output, positive_int
from thmas_hil.cli.progress import ProgressBar


def _list(kind: type) -> Any:
    def parse(text: str) -> list[Any]:
        try:
            return [kind(v) for v in text.split(",") if v]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a comma-separated list, got {text!r}"
            ) from None

    return parse


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "compare",
        help="compare schedulers, topologies, sigma, k_fb over seeds",
        description=__doc__,
    )
    p.add_argument("config", help="system YAML, e.g. config/mmc.yaml")
    p.add_argument(
        "--scheduler", type=_list(str), help="e.g. paper,rotating,sorted (default the config's)"
    )
    p.add_argument("--topology", type=_list(str), help="e.g. ring,bidirectional-ring")
    p.add_argument("--sigma", type=_list(int), help="sigma for every profile entry, e.g. 1,2,3")
    p.add_argument("--k-fb", type=_list(float), help="k_fb for the whole run, e.g. 0.1,0.2")
    p.add_argument(
        "--seeds", type=positive_int, help="initial states per case (default sweep.seeds, 10)"
    )
    p.add_argument("--out", default="compare", help="file stem for STEM.csv and STEM.png")
    p.add_argument(
        "--rrd", help="also record each case's run on the config's own x(0) (seed 0) to this file"
    )
    add_force(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.algorithm.schedulers import SCHEDULERS
    from thmas_hil.algorithm.topology import TOPOLOGIES
    from thmas_hil.errors import ConfigError
    from thmas_hil.simulation.sweep import grid, sweep

    cfg = config.load(args.config)
    grid_of = cfg.sweep  # the config's sweep: section, each list overridden by an option
    schedulers = args.scheduler or grid_of.scheduler or [cfg.control.scheduler]
    topologies = args.topology or grid_of.topology or [cfg.control.topology]
    sigmas = args.sigma or grid_of.sigma or [None]
    gains = args.k_fb or grid_of.k_fb or [None]
    seeds = args.seeds or grid_of.seeds
    choices: list[tuple[list[str], list[str]]] = [
        (schedulers, sorted(SCHEDULERS)),
        (topologies, sorted(TOPOLOGIES)),
    ]
    for names, known in choices:
        for name in names:
            if name not in known:
                raise ConfigError(f"{name!r}: expected one of {', '.join(known)}")
    for s in sigmas:
        if s is not None and not 1 <= s <= cfg.system.N:
            raise ConfigError(f"--sigma {s}: expected 1..N = {cfg.system.N}")
    with ExitStack() as stack:  # made before the runs; none left half-written
        csv = stack.enter_context(output(f"{args.out}.csv", args.force, "table"))
        png = stack.enter_context(output(f"{args.out}.png", args.force, "figure"))
        rrd = None
        if args.rrd is not None:
            rrd = stack.enter_context(output(args.rrd, args.force, "recording"))
        cases = grid(schedulers, topologies, sigmas, gains)
        bar = ProgressBar(enabled=sys.stderr.isatty())
        result = sweep(cfg, cases, seeds, progress=lambda k, n: bar(k, n, "runs"))
        print(f"{cfg.system.name}: {len(cases)} cases x {seeds} seeds, K = {cfg.system.steps}")
        print(result.table())
        result.to_csv(csv.file)
        result.to_png(png.file)
        print(f"wrote {csv.path} and {png.path}")
        if rrd is not None:
            result.to_rrd(cfg, rrd)
            print(f"wrote {rrd.path} (open it with: rerun {rrd.path})")
    return 0
