"""The one shipping path of the two ``cltune tune`` jobs: the reference laws, the stability
gate, the gains file, the figures and the outcome.

Both the weighted job (:mod:`tuner.tuning.job`) and the spec job (:mod:`tuner.tuning.spec_job`)
compare their tuned laws with the same references (:func:`laws`), ship gains only if the loop
that runs is stable for every hold-out scenario and box corner (:func:`stability_gate`), and
write them with :func:`ship`: to ``gains.json``, or to ``gains.new.json`` when the folder
already holds valid, validated gains that the job's own judge finds at least as good
(:func:`existing_is_better`; an existing file that is invalid, not validated or failed is
reported and replaced, whatever the objective); a run with nothing to ship says why and writes
no gains. Their figures name each law by the file that holds it (:func:`figure_laws`,
:func:`write_figures`) and their outcome says whether gains shipped (:func:`outcome`;
``cltune tune`` exits 4 when none did).

A run that ships nothing (exit 4) writes its report, metrics and figures under the names
:func:`run_file` gives them, ``failed-report.md``, ``failed-metrics.json``, ``failed-*.png``, so
that ``report.md`` and ``metrics.json`` always describe the folder's ``gains.json`` (or no
run at all) and an earlier result's files stay untouched; :func:`close_folder` says where the
failed run's report is, and a run that ships removes an earlier failed run's files.

The folder is written as a set (:func:`write_set`): the job writes into a temporary folder
beside ``out`` (holding a copy of the folder's ``gains.json``, which the job compares
against), and only when every file is written are they renamed into ``out``, ``gains.json``
last; a failure on the way (a full disk) removes the temporary folder and leaves the old set
whole. An existing ``gains.json`` without a passed validation bound to it (failed, missing,
or edited after validation) is never kept over a result that passes (:func:`existing_gains`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text, check_target
from plant.errors import ConfigError, GainsFileError
from plant.uncertainty import Scenario
from tuner.control.baselines import lqr_law, pfl_law
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import (
    LoadedGains,
    load_gains_file,
    provenance,
    write_gains_file,
)
from tuner.control.gains_format import REVALIDATE
from tuner.control.linear_law import LinearLaw
from tuner.sim.margins import closed_loop_radius
from tuner.sim.sampled_loop import SampledPlants
from tuner.tuning.config import TuneConfig

if TYPE_CHECKING:
    from tuner.tuning.optimiser import TuneResult

__all__ = [
    "CORNERS_PER_ROUND",
    "FAILED_PREFIX",
    "PAPER_LABEL",
    "RUN_FILES",
    "Candidate",
    "FigureLaws",
    "Shipment",
    "TuneOutcome",
    "check_tune_folder",
    "close_folder",
    "existing_gains",
    "existing_is_better",
    "figure_labels",
    "figure_laws",
    "laws",
    "outcome",
    "run_file",
    "ship",
    "ship_gains",
    "slow_corners",
    "stability_gate",
    "write_figures",
    "write_run",
    "write_set",
]

GAINS_FILE = "gains.json"
NEW_GAINS_FILE = "gains.new.json"
"""Where the new gains go when the existing ``gains.json`` is kept."""

FAILED_PREFIX = "failed-"
"""Prefix of the files of a tune that ships nothing: ``failed-report.md``, ..."""
RUN_FILES = ("report.md", "metrics.json", "response_nominal.png", "envelope.png")
"""The files a tune writes besides the gains (a failed one: with :data:`FAILED_PREFIX`)."""

Progress = Callable[[str], None]

SET_FILES = (
    GAINS_FILE,
    NEW_GAINS_FILE,
    *RUN_FILES,
    *(FAILED_PREFIX + name for name in RUN_FILES),
)
"""Every file a tune writes into its folder: the names that are the tune's own there."""
FOREIGN_FILES = ("log.csv",)
"""A folder holding one of these is another command's (``cltune rig``'s): its metrics.json
is not the tune's to replace."""

PAPER_LABEL = "paper ε=30, c0=0.2 (hand-tuned, reference)"
"""The legend label of the paper's gains in the tune's figures."""

CORNERS_PER_ROUND = 4
"""Box corners a corner-exchange round adds to the stability constraints, per alpha reading."""


def slow_corners(
    K: np.ndarray,
    corners: list[Scenario],
    corner_plants: dict[str, SampledPlants],
    cfg: TuneConfig,
    exclude: list[Scenario],
) -> list[Scenario]:
    """The box corners not in ``exclude`` whose sampled loop decays slower than
    ``cfg.sigma_min`` [1/s] with ``K``: the slowest :data:`CORNERS_PER_ROUND` of each alpha
    reading's plants in ``corner_plants``, in corner order."""
    limit = math.exp(-cfg.sigma_min * cfg.loop.dt)
    slow: list[int] = []
    for plants in corner_plants.values():
        rho = closed_loop_radius(K, plants)
        bad = np.flatnonzero(rho > limit)
        slow += bad[np.argsort(-rho[bad])][:CORNERS_PER_ROUND].tolist()
    return [corners[i] for i in sorted(set(slow)) if corners[i] not in exclude]


@dataclass
class TuneOutcome:
    """What the job produced (also written to the output folder): ``shipped`` is False when
    no gains meet the spec or pass the check on the loop that runs (``cltune tune`` exits 4);
    shipped gains went to ``gains.json`` when ``gains_written``, else to gains.new.json."""

    out: Path
    shipped: bool
    result: TuneResult | None  # None for the spec objective (see metrics.json)
    gains_written: bool
    summary: str


@dataclass(frozen=True)
class Shipment:
    """What a job decided to ship, for its report.

    Built from :func:`stability_gate` and :func:`ship_gains`.

    Attributes
    ----------
    name : str or None
        The result that passes the stability gate (a mode or a friction family); None
        when none does.
    notes : list of str
        The gate's notes (:func:`stability_gate`).
    written : bool
        ``gains.json`` was written (False: no gains ship, or they went to gains.new.json).
    kept : str
        Why the existing ``gains.json`` was kept ('' when it was not).
    """

    name: str | None
    notes: list[str]
    written: bool = False
    kept: str = ""


def stability_gate(
    candidates: list[tuple[str, str]],
    table: dict[str, dict[str, Any]],
    preferred: str | None,
    progress: Progress,
) -> tuple[str | None, list[str]]:
    """The first candidate whose law is stable on the loop that runs, and the gate's notes.

    Parameters
    ----------
    candidates : list of (name, key)
        In order of preference: the result's name (a mode or a friction family) and its
        entry in ``table``, whose ``loop_check`` record decides.
    table : dict
        The job's comparison table.
    preferred : str or None
        The result the job meant to ship (a note says when another one ships instead).
    progress : callable
        Receives each note as ``"tune: <note>"``.

    Returns
    -------
    name : str or None
        The candidate that passes, None when none does.
    notes : list of str
        One line per candidate that fails, and which one ships instead.
    """
    passed: str | None = None
    notes: list[str] = []
    for name, key in candidates:
        check = table[key]["loop_check"]
        if check["verdict"] == "pass":
            passed = name
            break
        notes.append(f"the {name} result fails on the {check['model']}: {check['reason']}")
    if passed is not None and passed != preferred:
        notes.append(f"shipping the {passed} result instead, which passes")
    for line in notes:
        progress(f"tune: {line}")
    return passed, notes


def _bound_record(validation: dict[str, Any], cfg: TuneConfig) -> dict[str, Any]:
    """The validation record with what it vouches for besides the loop, so that the file's
    binding (gains_format.bound) covers it: the box its hold-out set and corners came from
    and, for the spec objective, the specification the gains were tuned and checked to."""
    record = {**validation, "box": cfg.box.to_spec()}
    if cfg.objective == "spec":
        record["spec"] = cfg.specification.to_dict()
    return record


def ship_gains(
    out: Path,
    cfg: TuneConfig,
    gains: CLGains,
    *,
    friction: str,
    metrics: dict[str, Any],
    solver_status: str,
    validation: dict[str, Any],
    keep_existing: tuple[bool, str],
    progress: Progress,
) -> bool:
    """Write the gains file of ``gains`` (the study's nominal plant and clamp, provenance with
    the merged config and the box, ``validation`` with the box it was checked on, so that
    its binding covers the box) into ``out``.

    ``keep_existing`` = (better, note): when the existing ``gains.json`` is at least as
    good, the new gains go to ``gains.new.json`` and ``note`` (why) is reported. Returns
    whether ``gains.json`` was written.
    """
    better, note = keep_existing
    prov = provenance(
        config={"document": cfg.document, "box": cfg.box.to_spec()},
        seed=cfg.seed,
        solver_status=solver_status,
    )
    target = out / (NEW_GAINS_FILE if better else GAINS_FILE)
    write_gains_file(
        target,
        gains,
        cfg.nominal,
        friction=friction,
        voltage_limit_V=cfg.spec.v_max,
        metrics=metrics,
        prov=prov,
        validation=_bound_record(validation, cfg),
    )
    if better:
        progress(f"tune: {note}; the new gains are in {target.name}")
    return not better


# --------------------------------------------------------------------------- laws, shipping
def laws(
    cfg: TuneConfig,
    tuned: Mapping[str, tuple[CLGains, str]],
    *,
    first: Sequence[str] = (),
    last: Sequence[str] = (),
) -> dict[str, LinearLaw]:
    """The job's laws by table key: the references ``first``, the tuned laws (key ->
    (gains, friction mode)), then the references ``last``. References: ``paper eps=20`` and
    ``paper eps=30`` (the start's a1..a3 with that epsilon and c0 = 0.2, the study's
    friction), ``PFL`` and ``LQR``, all designed on the study's nominal plant."""
    p = cfg.nominal

    def reference(name: str) -> LinearLaw:
        if name.startswith("paper eps="):
            eps = float(name.removeprefix("paper eps="))
            return cl_law(cfg.start.replace(epsilon=eps, c0=0.2), p, cfg.friction)
        if name == "PFL":
            return pfl_law(p, friction=cfg.friction)
        if name == "LQR":
            return lqr_law(p)
        raise ConfigError(f"laws: unknown reference {name!r}")

    out = {name: reference(name) for name in first}
    out.update({key: cl_law(g, p, friction) for key, (g, friction) in tuned.items()})
    out.update({name: reference(name) for name in last})
    return out


@dataclass(frozen=True)
class Candidate:
    """The result a job ships unless the folder's gains are at least as good
    (:func:`ship`): its gains and friction mode, the gains file's metrics block, the solver
    status and the validation record (see :func:`ship_gains`)."""

    gains: CLGains
    friction: str
    metrics: dict[str, Any]
    solver_status: str
    validation: dict[str, Any]


Judge = Callable[[LoadedGains], tuple[bool, str]]
"""A job's comparison of the folder's valid, validated gains with its new result: (the
existing file is at least as good, why)."""


def existing_is_better(path: Path, judge: Judge, progress: Progress) -> tuple[bool, str]:
    """Whether ``path`` holds valid, validated gains (:func:`existing_gains`, which reports
    a file it will replace) that ``judge`` finds at least as good as the new result, and
    why."""
    old = existing_gains(path, progress)
    if old is None:
        return False, ""
    return judge(old)


def ship(
    out: Path,
    cfg: TuneConfig,
    candidate: Candidate | None,
    *,
    judge: Judge,
    refusal: str,
    progress: Progress,
) -> tuple[bool, str]:
    """Write the gains file of ``candidate`` into ``out`` (gains.new.json when the existing
    gains.json is at least as good by ``judge``), or, without a candidate, report
    ``refusal`` (why nothing ships) and write no gains. Returns (gains.json written, why the
    existing file was kept, '' when it was not)."""
    if candidate is None:
        progress(f"tune: FAILED: {refusal}; no gains file written")
        return False, ""
    keep = existing_is_better(out / GAINS_FILE, judge, progress)
    written = ship_gains(
        out,
        cfg,
        candidate.gains,
        friction=candidate.friction,
        metrics=candidate.metrics,
        solver_status=candidate.solver_status,
        validation=candidate.validation,
        keep_existing=keep,
        progress=progress,
    )
    return written, keep[1]


def outcome(
    out: Path, shipment: Shipment, summary: str, result: TuneResult | None = None
) -> TuneOutcome:
    """What the job produced: ``shipped`` when gains ship; ``summary``: the job's comparison
    table, or why nothing ships."""
    shipped = shipment.name is not None
    return TuneOutcome(
        out=out,
        shipped=shipped,
        result=result,
        gains_written=shipped and shipment.written,
        summary=summary,
    )


def run_file(out: Path, name: str, *, failed: bool) -> Path:
    """Where a run writes ``name`` (one of :data:`RUN_FILES`): ``out/name``, or
    ``out/failed-name`` for a run that ships nothing, so that it neither overwrites an
    earlier result's files nor can be mistaken for them."""
    return out / (FAILED_PREFIX + name if failed else name)


def write_run(out: Path, *, failed: bool, metrics: dict[str, Any], report: str) -> None:
    """The run's metrics.json and report.md in ``out`` (:func:`run_file`: ``failed-`` in
    front for a run that ships nothing)."""
    atomic_write_json(run_file(out, "metrics.json", failed=failed), metrics)
    atomic_write_text(run_file(out, "report.md", failed=failed), report)


def close_folder(out: Path, *, failed: bool, progress: Progress) -> None:
    """After a run has written its files into ``out``: a failed run says, in one line, where
    its report is (and that the folder's result, if any, is an earlier run's); a run that
    ships removes an earlier failed run's files, which describe an attempt older than it."""
    if not failed:
        for name in RUN_FILES:
            run_file(out, name, failed=True).unlink(missing_ok=True)
        return
    kept = [n for n in (GAINS_FILE, NEW_GAINS_FILE, *RUN_FILES) if (out / n).exists()]
    progress(
        f"tune: the failed run's report is {run_file(out, 'report.md', failed=True)}"
        + (f" ({', '.join(kept)}: an earlier run's, untouched)" if kept else "")
    )


def figure_labels(
    out: Path, key: str, *, shipped: bool, written: bool
) -> tuple[str, tuple[str, np.ndarray] | None]:
    """How the tune's figures name this run's law ``key``, by the file that holds it, and
    the folder's kept ``gains.json`` to draw before it.

    Returns ``(label, kept)``: ``gains.json (shipped)`` when the run wrote it;
    ``gains.new.json (not shipped)`` when the existing ``gains.json`` was kept, with
    ``kept`` = (its label, its K) (None when it cannot be read); ``best candidate, NOT
    shipped`` for a run that ships nothing.
    """
    if not shipped:
        return f"best candidate, NOT shipped (no gains file): {key}", None
    if written:
        return f"gains.json (shipped): this run's {key}", None
    try:
        old = load_gains_file(out / GAINS_FILE, require_validation=False)
    except (GainsFileError, OSError):
        kept = None
    else:
        kept = (f"gains.json (shipped, kept): CL, friction {old.friction}", old.K)
    return f"gains.new.json (not shipped): this run's {key}", kept


@dataclass(frozen=True)
class FigureLaws:
    """What the tune's figures show: legend label -> (table key, or None for gains read
    from the folder's file, gain row K), the title's note, and whether the run failed (the
    ``failed-`` files)."""

    laws: dict[str, tuple[str | None, np.ndarray]]
    note: str
    failed: bool


def figure_laws(
    out: Path,
    key: str | None,
    laws: Mapping[str, LinearLaw],
    shipment: Shipment,
    note: str = "",
) -> FigureLaws:
    """The laws of the figures, labelled by the file that holds them (:func:`figure_labels`):
    this run's law ``key`` (shipped; or gains.new.json, after the folder's kept gains.json;
    for a failed run the best candidate, not shipped; None: no candidate at all, no figures)
    and always the paper's gains. ``note``: the title's note when gains ship (a failed run's
    note says so)."""
    if key is None:
        return FigureLaws({}, "", failed=True)
    shipped = shipment.name is not None
    label, kept = figure_labels(out, key, shipped=shipped, written=shipment.written)
    figs: dict[str, tuple[str | None, np.ndarray]] = {}
    if kept is not None:
        figs[kept[0]] = (None, kept[1])
    figs[label] = (key, laws[key].K)
    figs[PAPER_LABEL] = ("paper eps=30", laws["paper eps=30"].K)
    return FigureLaws(figs, note if shipped else "FAILED run: no gains file written", not shipped)


def write_figures(
    out: Path,
    shown: FigureLaws,
    plot: Callable[..., Any],
    *,
    records: Callable[[str | None, np.ndarray], Any],
    nominal: Callable[[np.ndarray], Any],
    titles: tuple[str, str],
) -> None:
    """envelope.png (``records(key, K)`` of every law shown) and response_nominal.png
    (``nominal(K)``), drawn by ``plot(groups, title=...)`` with ``titles`` = (envelope,
    nominal) and the note; ``failed-`` in front for a failed run; none without a law."""
    from tuner.plots.common import save_figure

    if not shown.laws:
        return
    note = f"\n{shown.note}" if shown.note else ""
    groups = {label: records(key, K) for label, (key, K) in shown.laws.items()}
    save_figure(
        plot(groups, title=titles[0] + note),
        run_file(out, "envelope.png", failed=shown.failed),
    )
    save_figure(
        plot({label: nominal(K) for label, (_, K) in shown.laws.items()}, title=titles[1] + note),
        run_file(out, "response_nominal.png", failed=shown.failed),
    )


# --------------------------------------------------------------------------- the set
def check_tune_folder(out: Path) -> None:
    """Refuse, before any work, a folder the tune cannot write its set into: one of
    :data:`SET_FILES` that is a link or not a regular file (:func:`plant._io.check_target`),
    or another command's folder (:data:`FOREIGN_FILES`)."""
    if out.is_dir():
        for name in FOREIGN_FILES:
            if (out / name).exists() or (out / name).is_symlink():
                raise ConfigError(
                    f"out: {out} holds {name}, another command's record (cltune rig): the tune "
                    "would replace its metrics.json; choose another folder"
                )
    for name in SET_FILES:
        check_target(out / name, "out")


def existing_gains(path: Path, progress: Progress) -> LoadedGains | None:
    """The gains file at ``path`` that a new result may have to keep, or None when there is
    none to keep: missing, invalid, or not validated (no passed validation bound to it: a
    validated result replaces it; a note says so)."""
    if not path.exists():
        return None
    try:
        old = load_gains_file(path, require_validation=False)
    except GainsFileError as exc:
        progress(f"tune: existing {path.name} is invalid and will be replaced ({exc})")
        return None
    verdict = (old.validation or {}).get("verdict")
    if verdict != "pass":
        why = "failed its validation" if verdict else "records no validation"
        progress(f"tune: existing {path.name} {why} and will be replaced")
        return None
    if old.format.unvalidated:  # e.g. edited after validation: rig would refuse it
        why = old.format.unvalidated.removesuffix(f"; {REVALIDATE}")
        progress(f"tune: existing {path.name} is not validated ({why}) and will be replaced")
        return None
    return old


def write_set(out: Path, job: Callable[[Path], TuneOutcome], progress: Progress) -> TuneOutcome:
    """Run ``job`` into a temporary folder beside ``out``, then rename its files into
    ``out``, ``gains.json`` last (see the module docstring); the outcome names ``out``.

    An exception from the job (or from a write of its files, e.g. ``OSError(ENOSPC)``)
    removes the temporary folder, and the folders this call created, and propagates: the
    files in ``out`` are those of before the run.
    """
    created = [p for p in (out, *out.parents) if not p.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    beside = Path(os.path.realpath(out)).parent  # the same file system as out's files
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tune-tmp", dir=beside))
    try:
        old = out / GAINS_FILE
        kept = old.read_bytes() if old.is_file() else None
        if kept is not None:  # the job compares its result with the folder's gains
            (stage / GAINS_FILE).write_bytes(kept)
        outcome = job(stage)
        _rename_set(stage, out, kept)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        for folder in created:  # innermost first; only those left empty
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    shutil.rmtree(stage, ignore_errors=True)
    close_folder(out, failed=not outcome.shipped, progress=progress)
    return dataclasses.replace(outcome, out=out)


def _rename_set(stage: Path, out: Path, kept: bytes | None) -> None:
    """Move the staged files into ``out``: every file but ``gains.json``, then it (unless it
    is the folder's own, unchanged)."""
    out.mkdir(parents=True, exist_ok=True)
    names = sorted(p.name for p in stage.iterdir() if p.name != GAINS_FILE)
    gains = stage / GAINS_FILE
    if gains.exists() and gains.read_bytes() != kept:
        names.append(GAINS_FILE)
    for name in names:
        check_target(out / name, "out")  # planted since the start: refuse, do not replace
    for name in names:
        os.replace(stage / name, out / name)
