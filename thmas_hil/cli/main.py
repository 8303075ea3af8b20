"""Entry point of ``thmas-hil``: dispatches to the subcommand modules."""

import argparse
import logging
import os
import sys
import traceback
from collections.abc import Sequence

from thmas_hil import __version__
from thmas_hil.apps.hygiene import bound_malloc_arenas
from thmas_hil.cli import (
    check,
    compare,
    dbc,
    gateway,
    modules,
    record,
    router,
    run,
    simulate,
    supervisor,
)
from thmas_hil.errors import StoppedError, ThmasError

SUBCOMMANDS = (run, simulate, compare, gateway, modules, supervisor, record, router, check, dbc)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the subcommand named in ``argv`` gets its full arguments (python-can's
    bus arguments cost an import of python-can: ``dbc --help`` does not pay for it)."""
    words = list(sys.argv[1:] if argv is None else argv)
    chosen = next((w for w in words if not w.startswith("-")), None)
    parser = argparse.ArgumentParser(
        prog="thmas-hil",
        description="HIL gateway for consensus of hierarchical multi-agent systems with a "
        "time-varying set of active agents.",
    )
    parser.add_argument("--version", action="version", version=f"thmas-hil {__version__}")
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="say more on stderr, through each module's logger (-v info, -vv debug)",
    )
    parser.add_argument(
        "-d", "--debug", action="store_true", help="print the traceback of an error"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_parser(sub, full=module.__name__.rsplit(".", 1)[-1] == chosen)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser(argv).parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
    )
    bound_malloc_arenas()  # before the apps start their threads (see apps/hygiene.py)
    try:
        code: int = args.run(args)
    except StoppedError as e:  # Ctrl-C / SIGTERM while it was starting: exit 130, one line
        print(f"thmas-hil {args.command}: stopped: {e}", file=sys.stderr)
        return 130
    except ThmasError as e:
        if args.debug:
            traceback.print_exc()
        print(f"thmas-hil {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file the user named that cannot be written or read
        if isinstance(e, BrokenPipeError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - silence the flush at exit
            return 141
        if args.debug:
            traceback.print_exc()
        where = f"{e.filename}: " if e.filename else ""
        print(f"thmas-hil {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before the command took Ctrl-C for itself (StopFlag)
        print(f"thmas-hil {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
