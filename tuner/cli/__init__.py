"""The ``cltune`` command line: :func:`main` and :func:`build_parser`.

One module per command group (``tune``, ``simulate``, ``study``, ``analysis``, ``hardware``,
``handoff``),
each with ``add_commands(subparsers)``; what they share is in :mod:`tuner.cli._common`.
Every error the user can cause ends the program with exit code 2 and one line on stderr
naming the flag or field and the rule; outputs are written atomically.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from plant.errors import CltuneError
from tuner.cli import analysis, handoff, hardware, simulate, study, tune
from tuner.cli._common import ExitCode, Parser, exit_codes_help

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``cltune``."""
    parser = Parser(
        prog="cltune",
        description="Optimisation-based tuning of the Controlled-Lagrangian "
        "controller of a flexible link (Quanser SRV02 + flexible link). "
        "COMMAND --help describes a command and its flags.",
        epilog=exit_codes_help(),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for group in (tune, simulate, study, analysis, hardware, handoff):
        group.add_commands(sub)
    return parser


def _fail(command: str, message: str) -> ExitCode:
    print(f"cltune {command}: error: {message}", file=sys.stderr)
    return ExitCode.ERROR


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cltune`` console script; returns the exit code (also for
    ``--help`` and a usage error, which argparse reports before any command runs)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # Parser.exit: 0 after --help, ExitCode.ERROR after its message
        return ExitCode(exc.code or 0)
    try:
        return ExitCode(args.run(args))
    except CltuneError as exc:  # a library message names fields: show the command's flags
        return _fail(args.command, args.field_flags.translate(str(exc)))
    except OSError as exc:  # a file system refusal we did not foresee: still one line
        return _fail(args.command, str(exc))
    except KeyboardInterrupt:
        print(f"cltune {args.command}: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED
