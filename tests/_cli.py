"""The in-process command-line runner the CLI tests share (a module, so tests import it
like ``_configs``; ``conftest.py`` wraps it as the ``cli`` fixture)."""

from __future__ import annotations

import pytest


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``tuner.cli.main(argv)`` -> (exit code, stdout, stderr); argparse's ``SystemExit``
    (``--help``, a bad flag) becomes its code."""
    from tuner.cli import main

    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err
