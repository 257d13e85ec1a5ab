"""``cltune study NAME``: run a study folder (``studies/NAME``: config.toml and README.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tuner.cli._common import (
    ExitCode,
    add_command,
    add_out,
    out_folder,
    print_result,
    reporter,
)

__all__ = ["add_commands"]


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``study`` to the ``cltune`` subcommands."""
    p = add_command(
        sub,
        "study",
        _run_study,
        help="run a study folder (studies/NAME)",
        description="Run a study: a folder with config.toml and README.md.",
    )
    p.add_argument("name", help="study name under studies/ (e.g. paper_sweeps) or a folder")
    add_out(p, "runs/study-NAME-<time>")


def _run_study(args: argparse.Namespace) -> ExitCode:
    from tuner.analysis.studies import run_study

    out = out_folder(args.out, f"study-{Path(args.name).name}")
    print_result(run_study(args.name, out, progress=reporter(args)), out)
    return ExitCode.OK
