"""`python -m fxtgen.cli`: the `fxtgen` command."""

from fxtgen.cli.main import run

run()
