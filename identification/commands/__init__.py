"""The ``mecanum-jax`` command line: one module per command.

Each command module defines ``add_parser(subparsers)`` (its options, help and examples) and
``run(args) -> int``, which checks the options and calls the library.  What they share
(reading vehicle files and logs, the precedence of parameter values, writing outputs) is
in :mod:`._common`.

Every mistake a user can make (a missing file, a bad option value, a damaged log) ends in
one readable line on stderr and exit code 2, never a traceback; a mistake in the command
line itself is argparse's usage line and one error line.  Outputs are written atomically
and never over an input.
"""

from __future__ import annotations

import os
import sys

from . import bench, calibrate, design, fit, inspect, montecarlo, sensitivity, simulate, sweep
from ._common import HelpFormatter, Parser, UserError, enable_compilation_cache, enable_float64

__all__ = ["COMMANDS", "UserError", "build_parser", "main"]

#: The commands, in the order ``mecanum-jax --help`` lists them.
COMMANDS = (simulate, inspect, fit, calibrate, sensitivity, sweep, montecarlo, design, bench)

DESCRIPTION = """\
Simulate four-wheel mecanum vehicles (Becker et al. 2014) and identify their mass, inertias,
centre of mass and wheel friction from recorded runs (ROS 2 bags in MCAP or sqlite3, ROS 1
bags).  `mecanum-jax COMMAND --help` describes a command, its options and examples."""

EPILOG = """\
examples:
  mecanum-jax simulate --scenario complex --noise realistic --out run.mcap
  mecanum-jax inspect run.mcap
  mecanum-jax fit run.mcap --out fit.json --plot fit.png

Parameter values, in every command: command line > vehicle file (--vehicle / --params)
> log metadata > built-in (NEXUS) defaults."""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mecanum-jax")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"


def build_parser() -> Parser:
    parser = Parser(prog="mecanum-jax", description=DESCRIPTION, epilog=EPILOG, formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"mecanum-jax {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands", parser_class=Parser)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``mecanum-jax`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    try:
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help, --version, or a usage error (printed already)
            return exc.code if isinstance(exc.code, int) else 2
        # The command as typed, for the commands a suggestion prints (_common.suggest_command).
        args.argv = list(sys.argv[1:] if argv is None else argv)
        handler = getattr(args, "handler", None)
        if handler is None:
            parser.print_help()
            return 2
        if getattr(args, "compilation_cache", True):  # the bench sets its device count first
            enable_compilation_cache()
            enable_float64()
        try:
            return handler(args)
        except UserError as exc:
            # One line, whatever the message: a library's may have been wrapped.
            print(f"mecanum-jax {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
            return 2
    except KeyboardInterrupt:
        print("mecanum-jax: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the output was piped into head or the like, which closed it
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
