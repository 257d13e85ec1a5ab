"""``cltune study NAME``: run a study folder (``studies/NAME``: config.toml and README.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tuner.cli import _common

__all__ = ["add_commands"]


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``study`` to the ``cltune`` subcommands."""
    p = _common.add_command(sub, "study", _run_study)
    p.add_argument("name", help="study name under studies/ (e.g. paper_sweeps) or a folder")
    _common.add_out(p, "runs/study-NAME-<time>")


def _run_study(args: argparse.Namespace) -> _common.ExitCode:
    """run a study folder (studies/NAME)

    Run a study: a folder with config.toml and README.md.
    """
    from tuner.analysis.studies import run_study

    out = _common.out_folder(args.out, f"study-{Path(args.name).name}")
    _common.print_result(run_study(args.name, out, progress=_common.reporter(args)), out)
    return _common.ExitCode.OK
