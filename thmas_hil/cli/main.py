"""Entry point of ``thmas-hil``: dispatches to the subcommand modules."""

import argparse
import sys
from collections.abc import Sequence

from thmas_hil import __version__
from thmas_hil.apps.hygiene import bound_malloc_arenas
from thmas_hil.cli import dbc, gateway, modules, record, router, run, simulate, supervisor
from thmas_hil.errors import ThmasError

SUBCOMMANDS = (run, simulate, gateway, modules, supervisor, record, router, dbc)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="thmas-hil",
        description="HIL gateway for consensus of hierarchical multi-agent systems with a "
        "time-varying set of active agents.",
    )
    parser.add_argument("--version", action="version", version=f"thmas-hil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    bound_malloc_arenas()  # before the apps start their threads (see apps/hygiene.py)
    try:
        code: int = args.run(args)
    except ThmasError as e:
        print(f"thmas-hil {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
