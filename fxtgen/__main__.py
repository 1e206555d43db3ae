"""`python -m fxtgen`: the `fxtgen` command."""

from fxtgen.cli.main import run

run()
