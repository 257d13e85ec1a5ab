"""The in-process command-line runner the CLI tests share (a module, so tests import it
like ``_configs``; ``conftest.py`` wraps it as the ``cli`` fixture)."""

from __future__ import annotations

import pytest


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``tuner.cli.main(argv)`` -> (exit code, stdout, stderr); ``main`` itself returns
    argparse's code for ``--help`` and a bad flag."""
    from tuner.cli import main

    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err
