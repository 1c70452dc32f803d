"""The `lift3d` command line (docs/cli.md), a module per command group: `scenes` (plan, synth, generate), `runs`
(lift, evaluate, compare), `folders` (render, view, export), `page` (app), `upkeep` (workspace verify, doctor) and
`bench`. Each command parses its arguments, calls one function of flows/ or lift_core/ and prints. Every `--json`
output is one JSON object on the last line of stdout; logs go to stderr; a wrong argument exits with 2 and a message
naming it."""

from __future__ import annotations

import argparse
import gc
import os
import sys

# A first run creates and migrates Prefect's local database before its temporary server answers, which takes longer
# than Prefect's 20 s default on a small machine; a user's own setting wins.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")

from flows.cli import bench, folders, page, runs, scenes, upkeep
from flows.cli.common import UsageError
from lift_core.config import ConfigError

__all__ = ["UsageError", "build_parser", "main", "run"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lift3d", description="LiftImage3D as a workflow: one image to 3D Gaussians.")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (scenes, runs, folders, page, upkeep, bench):
        group.add_parsers(sub)
    return parser


def run() -> None:
    """The `lift3d` command as a process: `main` on sys.argv, then exit with its code. The objects alive then are
    frozen first (`gc.freeze`), so that the interpreter's last garbage collection, which would walk torch's and
    Prefect's millions of objects only to free memory the exit frees anyway, is skipped: 0.5 to 0.9 s a command.
    Exit handlers still run."""
    code = main()
    gc.freeze()
    sys.exit(code)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, UsageError, FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"lift3d {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:                 # a second Ctrl-C: stopped at once
        print(f"lift3d {args.command}: interrupted; finished stages are kept", file=sys.stderr)
        return 130
