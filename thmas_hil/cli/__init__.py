"""The ``thmas-hil`` command line: one module per subcommand."""

import sys


def entry_point() -> int:
    """The console script: :func:`thmas_hil.cli.main.main`, with a Ctrl-C that comes while the
    command line is still being imported or parsed an exit 130 like any other (no traceback)."""
    try:
        from thmas_hil.cli.main import main as command_line

        return command_line()
    except KeyboardInterrupt:
        print("thmas-hil: interrupted", file=sys.stderr)
        return 130
