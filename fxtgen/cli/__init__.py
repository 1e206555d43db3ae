"""The `fxtgen` command line: argument parsing and printing only."""

from fxtgen.cli.main import main, run

__all__ = ["main", "run"]
