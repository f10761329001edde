"""Subcommands of the ``monocd`` command line (see ``monocd/cli.py``)."""
