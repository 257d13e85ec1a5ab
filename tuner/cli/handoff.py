"""Handing the gains to a controller: ``cltune migrate`` (a version-1 gains file as version 2)
and ``cltune export`` (a gains file as MATLAB, .mat, C or standalone Python code,
docs/handoff.md)."""

from __future__ import annotations

import argparse
from typing import Any

from plant.errors import ConfigError
from tuner.cli._common import (
    ExitCode,
    add_command,
    add_gains,
    add_out,
    check_out_file,
    default_out_dir,
    make_out_dir,
    out_folder,
    print_wrote,
    quiet_print,
)

__all__ = ["add_commands"]


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``migrate`` and ``export`` to the ``cltune`` subcommands."""
    p = add_command(sub, "migrate", _run_migrate)
    add_gains(p, "the version-1 gains file")
    add_out(
        p,
        "runs/migrate-<time>/GAINS-NAME.v2.json",
        metavar="FILE",
        what="where to write the version-2 file",
    )
    _add_force(p, "an existing --out file")
    _add_export(sub)


def _add_force(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--force",
        action="store_true",
        help=f"replace {what} (default: keep it and refuse, exit 2)",
    )


def _run_migrate(args: argparse.Namespace) -> ExitCode:
    """rewrite a version-1 gains file as version 2 (self-describing)

    Read a gains file of schema version 1, check it as the loader does, and write it as
    version 2: the same gains and K, with the loop rate, the derivative filters, the sensor
    calibration and the sign conventions stated (docs/design.md section 5). Version 1
    assumed the rig's defaults; a validation record names its loop, which then decides.
    Version 1's validation record is not bound to the gains: when the file has one, migrate
    runs the stability check again on that loop (the default hold-out set and box corners, a
    few seconds) and records the new verdict, bound to the file (validation.bound).
    """
    from tuner.control.gains_file import load_gains_file, write_gains_document

    loaded = load_gains_file(args.gains, require_validation=False)
    if loaded.format.migrated_from is None:
        quiet_print(f"{args.gains}: already schema version 2; nothing written")
        return ExitCode.OK
    out = args.out
    if out is None:
        out = default_out_dir("migrate") / args.gains.with_suffix(".v2.json").name
    check_out_file(out, force=args.force, inputs=(args.gains,))  # no device, FIFO, folder, link
    out_folder(out.parent, "migrate")
    doc, verdict = loaded.document, "no validation recorded: NOT validated"
    if loaded.validation is not None:
        doc, verdict = _revalidated(loaded, str(args.gains))
    make_out_dir(out.parent)
    write_gains_document(out, doc)
    print_wrote(out, f" (schema version 2, from version 1; {verdict})")
    return ExitCode.OK


def _revalidated(loaded: Any, where: str) -> tuple[dict[str, Any], str]:
    """The migrated document with version 1's (unbound) validation record replaced by the
    stability check run again on the loop it names, bound to the document; and the verdict."""
    from tuner.cli.simulate import default_loop_check
    from tuner.control.gains_format import bind_validation
    from tuner.sim.sampled_loop import LoopModel

    block = loaded.validation.get("loop")
    try:
        loop = LoopModel(**block) if isinstance(block, dict) and block else None
    except (TypeError, ConfigError) as exc:
        raise ConfigError(f"{where}: validation.loop: {exc}") from None
    check = default_loop_check(loaded.K, loaded.params, loop)
    doc = bind_validation({**loaded.document, "validation": check.record()})
    verdict = f"stability check run again on {check.model}: " + (
        "pass" if check.passed else f"FAILED, {check.reason}"
    )
    return doc, verdict


EXPORT_TARGETS = ("matlab", "mat", "c", "python")
"""The ``--to`` choices (:data:`tuner.control.export.TARGETS`; kept here so ``cltune --help``
imports no CasADi)."""


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "export", _run_export)
    add_gains(p, "the gains file (schema version 1 or 2)")
    p.add_argument(
        "--to", required=True, choices=EXPORT_TARGETS, help="what to write (one file in --out)"
    )
    add_out(p, "runs/export-<time>/")
    _add_force(p, "an existing export file")
    p.add_argument(
        "--accept-unvalidated",
        action="store_true",
        help="export a file without a passed validation on the loop that runs (default: refuse)",
    )


def _run_export(args: argparse.Namespace) -> ExitCode:
    """write a gains file as MATLAB, .mat, C or standalone Python code

    Check a gains file as a controller's loader does, then write the law for another
    controller: --to matlab (cltune_gains.m, a script defining the struct cltune_gains), mat
    (cltune_gains.mat, the same struct), c (cltune_gains.h, a C99 header with cltune_reset /
    cltune_step) or python (cltune_gains.py, standard library only). Every number is the
    file's, printed so it round-trips exactly; every export states its provenance (source,
    sha256, versions, validation, loop). docs/handoff.md shows each route step by step.
    """
    from plant._io import atomic_write_bytes
    from tuner.control.export import FILE_NAMES, export_source, read_for_export, render

    out = out_folder(args.out, "export")
    target = out / FILE_NAMES[args.to]
    check_out_file(target, force=args.force)  # never a device, FIFO, folder or link
    loaded, data = read_for_export(args.gains, require_validation=not args.accept_unvalidated)
    payload = render(args.to, export_source(loaded, data, source=str(args.gains), target=args.to))
    make_out_dir(out)
    atomic_write_bytes(target, payload)
    verdict = "validated" if loaded.format.validated else "NOT validated"
    if loaded.validation and loaded.validation.get("verdict") != "pass":
        verdict = "validation FAILED"
    print_wrote(target, f" ({args.to}, from {args.gains}, {verdict})")
    return ExitCode.OK
