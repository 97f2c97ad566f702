"""The ``scenecl`` command: :mod:`~.entry` parses the command line and hands each subcommand to
its own module here (``run``, ``evaluate``, ``report``, ...), imported only when it runs."""

from scenecl.benchmark.cli.entry import main

__all__ = ["main"]
