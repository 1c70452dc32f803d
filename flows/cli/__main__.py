"""`python -m flows.cli`: the `lift3d` command."""

from flows.cli import run

run()
