"""The ``cltune`` command line: :func:`main` and :func:`build_parser`.

One module per command group (``tune``, ``simulate``, ``study``, ``analysis``, ``hardware``,
``handoff``),
each with ``add_commands(subparsers)``; what they share is in :mod:`tuner.cli._common`.
Every error the user can cause ends the program with exit code 2 and one line on stderr
naming the flag or field and the rule; outputs are written atomically. An error no check
foresaw (a bug) still ends in one line, which names the file holding its traceback.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import tempfile
import traceback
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


def _safe_streams() -> None:
    """Print what cannot be encoded (a file name that is not UTF-8, a lone surrogate from a
    file) as backslash escapes instead of raising: stdout is strict in a UTF-8 locale."""
    for stream in (sys.stdout, sys.stderr):
        if isinstance(stream, io.TextIOWrapper):
            stream.reconfigure(errors="backslashreplace")


def _saved_traceback(exc: BaseException) -> str:
    """Write the traceback of ``exc`` to a new file in the temp folder; returns its path
    ('' when even that fails)."""
    try:
        fd, path = tempfile.mkstemp(prefix="cltune-traceback-", suffix=".txt")
        with os.fdopen(fd, "w", encoding="utf-8", errors="backslashreplace") as f:
            f.write("".join(traceback.format_exception(exc)))
    except OSError:
        return ""
    return path


def _internal_error(command: str, exc: Exception) -> ExitCode:
    """The last resort: an error no check foresaw, as one line naming its saved traceback."""
    path = _saved_traceback(exc)
    where = f"traceback in {path}" if path else "no traceback saved"
    text = " ".join(str(exc).split())[:200]
    return _fail(
        command,
        f"internal error {type(exc).__name__}: {text} (a bug in cltune, please report it; {where})",
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cltune`` console script; returns the exit code (also for
    ``--help`` and a usage error, which argparse reports before any command runs)."""
    _safe_streams()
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
    except Exception as exc:  # the last resort: every foreseen error is refused above
        return _internal_error(args.command, exc)
