"""Handing the gains to a controller: ``cltune migrate`` (a version-1 gains file as version 2)."""

from __future__ import annotations

import argparse
from pathlib import Path

from plant.errors import ConfigError
from tuner.cli._common import ExitCode, add_command, add_gains

__all__ = ["add_commands"]


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``migrate`` to the ``cltune`` subcommands."""
    p = add_command(
        sub,
        "migrate",
        _run_migrate,
        help="rewrite a version-1 gains file as version 2 (self-describing)",
        description="Read a gains file of schema version 1, check it as the loader does, and "
        "write it as version 2: the same gains, K and validation, with the loop rate, the "
        "derivative filters, the sensor calibration and the sign conventions stated "
        "(docs/design.md section 5). Version 1 assumed the rig's defaults; a validation record "
        "names its loop, which then decides.",
    )
    add_gains(p, "the version-1 gains file")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE",
        help="where to write the version-2 file (default: GAINS with the suffix .v2.json)",
    )
    p.add_argument(
        "--force", action="store_true", help="replace an existing --out file (default: keep it)"
    )


def _run_migrate(args: argparse.Namespace) -> ExitCode:
    from tuner.control.gains_file import load_gains_file, write_gains_document

    loaded = load_gains_file(args.gains, require_validation=False)
    if loaded.format is None or loaded.format.migrated_from is None:
        print(f"{args.gains}: already schema version 2; nothing written")
        return ExitCode.OK
    out = args.out if args.out is not None else args.gains.with_suffix(".v2.json")
    if out.exists() and not args.force:
        raise ConfigError(f"--out: {out} exists; pass --force to replace it")
    write_gains_document(out, loaded.document)
    print(f"wrote {out} (schema version 2, from version 1)")
    return ExitCode.OK
