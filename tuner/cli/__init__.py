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
import contextlib
import io
import os
import signal
import sys
import tempfile
import traceback
from collections.abc import Iterator, Sequence
from typing import Any, NoReturn

from plant.errors import CltuneError

# _blas first: it sets one BLAS thread before anything imports numpy (tuner/cli/_blas.py)
from tuner.cli import _blas, analysis, handoff, hardware, simulate, study, tune  # noqa: F401
from tuner.cli._common import ExitCode, Parser, drop_stream, exit_codes_help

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


class Terminated(KeyboardInterrupt):
    """A stop signal (:data:`STOP_SIGNALS`), raised where the program is, like Ctrl-C."""


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[None]:
    """The :data:`STOP_SIGNALS` raise :class:`Terminated` (main thread only)."""
    from tuner.hardware.signals import STOP_SIGNALS, handling_signals

    def handler(signum: int, frame: Any) -> None:
        raise Terminated(signal.Signals(signum).name)

    with handling_signals(STOP_SIGNALS, handler):
        yield


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cltune`` console script; returns the exit code (also for
    ``--help`` and a usage error, which argparse reports before any command runs)."""
    _safe_streams()
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # Parser.exit: 0 after --help, ExitCode.ERROR after its message
        return ExitCode(exc.code or 0)
    try:
        with _stop_on_signals():
            return ExitCode(args.run(args))
    except CltuneError as exc:  # a library message names fields: show the command's flags
        return _fail(args.command, args.field_flags.translate(str(exc)))
    except BrokenPipeError:  # the reader of stdout went away before the command was done
        drop_stream(sys.stdout)
        return _fail(args.command, "stdout was closed before the result was written")
    except OSError as exc:  # a file system refusal we did not foresee: still one line
        return _fail(args.command, str(exc))
    except KeyboardInterrupt as exc:
        why = f" ({exc})" if str(exc) else ""
        with contextlib.suppress(OSError):
            print(f"cltune {args.command}: interrupted{why}", file=sys.stderr)
        if isinstance(exc, Terminated):
            _exit_now(ExitCode.INTERRUPTED)
        return ExitCode.INTERRUPTED
    except Exception as exc:  # the last resort: every foreseen error is refused above
        return _internal_error(args.command, exc)


def _exit_now(code: int) -> NoReturn:
    """End the process after a stop signal: the JIT folder is removed and the output
    flushed, but neither the ``atexit`` functions nor the interpreter's teardown run, which
    after a tune take from half a second to seconds (CasADi's objects; multiprocessing
    joining its queues' threads, which can hang once the workers were stopped) - a signal
    must end the command within 100 ms. Every file was written atomically, so none is
    half-written."""
    native = sys.modules.get("tuner.sim.native")  # not imported: no JIT folder was made
    if native is not None:
        native.remove_scratch_dirs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)
