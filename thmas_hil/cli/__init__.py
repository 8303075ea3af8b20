"""The ``thmas-hil`` command line: one module per subcommand."""
