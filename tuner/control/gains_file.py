"""The versioned gains file that the controller package loads (docs/design.md section 5).

:func:`write_gains_file` writes it atomically (schema version 2, self-describing:
:mod:`tuner.control.gains_format`); :func:`load_gains_file` validates it (the format's checks,
which need no plant model, then every number plausible, inequalities (40), K consistent with
the gains, the nominal closed loop stable) and returns gains and K. A version-1 file is read
through :func:`tuner.control.gains_format.migrate`.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json
from plant.design_model import linearise
from plant.errors import ConfigError, GainsFileError
from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
from tuner.control.cl_gains import GAIN_MAX, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_format import (
    CONTROLLER,
    SCHEMA_VERSION,
    GainsFormat,
    bind_validation,
    check_K,
    describe_loop,
    margins_text,
    read_file,
    read_format,
    recorded_margins,
    state_feedback,
    validation_problem,
)

__all__ = [
    "GAIN_MAX",
    "SCHEMA_VERSION",
    "LoadedGains",
    "gains_document",
    "load_gains_file",
    "nominal_loop_problem",
    "provenance",
    "validate_gains_document",
    "validation_problem",
    "write_gains_document",
    "write_gains_file",
]


@dataclass(frozen=True)
class LoadedGains:
    """A validated gains file.

    Attributes
    ----------
    gains : CLGains
    K : ndarray, (4,)
        Gain row on e = [alpha, theta_error, alpha_dot, theta_dot] [V/rad, V s/rad].
    friction : str
    voltage_limit_V : float
    params : FlexibleLinkParams
        The nominal parameters the law was computed for.
    document : dict
        The whole file as read, as version 2 (:func:`tuner.control.gains_format.migrate`).
    format : GainsFormat
        The loop and sensors the file states (rate, derivative filters, calibration).
    validation : dict or None
        The recorded check on the loop that runs (``None`` when the file has none), see
        :func:`validation_problem`.
    """

    gains: CLGains
    K: np.ndarray
    friction: str
    voltage_limit_V: float
    params: FlexibleLinkParams
    document: dict[str, Any]
    format: GainsFormat
    validation: dict[str, Any] | None = None

    @property
    def margins(self) -> dict[str, float] | None:
        """The worst stability margins the validation records (``{"disk", "delay_s"}``,
        :func:`tuner.control.gains_format.recorded_margins`), None when it records none."""
        return recorded_margins(self.validation)

    @property
    def margins_text(self) -> str:
        """The recorded margins in one line (:func:`tuner.control.gains_format.margins_text`)."""
        return margins_text(self.validation, self.format.period)


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def provenance(
    *, config: dict[str, Any] | None = None, seed: int = 0, solver_status: str = ""
) -> dict[str, Any]:
    """The ``provenance`` block: version, git commit, config, seed, solver status, time."""
    try:
        version = metadata.version("cltune")
    except metadata.PackageNotFoundError:
        version = "unknown"
    return {
        "cltune_version": version,
        "git_commit": _git_commit(),
        "config": config or {},
        "seed": int(seed),
        "solver_status": solver_status,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def gains_document(
    gains: CLGains,
    params: FlexibleLinkParams,
    *,
    friction: str = "compensate",
    voltage_limit_V: float = ACTUATOR_LIMIT_V,
    metrics: dict[str, Any] | None = None,
    prov: dict[str, Any] | None = None,
    validation: dict[str, Any] | None = None,
    loop: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The gains file (version 2) as a dict, with K computed from the CL law for these gains.

    ``validation`` is the record of the check on the loop that runs (omitted if None), bound
    to the gains, K, clamp and loop of the document (``validation.bound``,
    :func:`tuner.control.gains_format.bind_validation`); the
    file's ``sampling`` and ``derivative_filter`` are that record's loop, else ``loop`` (a
    :meth:`tuner.sim.sampled_loop.LoopModel.to_dict`-like mapping: ``rate_hz``,
    ``filter_cutoff_hz``, ``filter_damping``, ``delay_samples``), else the rig's defaults.
    """
    law = cl_law(gains, params, friction)
    if loop is None and validation is not None:
        loop = validation.get("loop")
    described = describe_loop(params.L_link, loop)
    extra = {} if validation is None else {"validation": validation}
    return bind_validation(
        {
            "schema_version": SCHEMA_VERSION,
            "controller": CONTROLLER,
            "gains": gains.to_dict(),
            "friction": friction,
            "voltage_limit_V": float(voltage_limit_V),
            "state_feedback": state_feedback(law.K),
            **described,
            "nominal_parameters": params.to_dict(),
            **extra,
            "metrics": metrics if metrics is not None else {"nominal": {}, "robust": {}},
            "provenance": prov if prov is not None else provenance(),
        }
    )


def write_gains_file(
    path: str | os.PathLike[str], gains: CLGains, params: FlexibleLinkParams, **kwargs: Any
) -> Path:
    """Atomically write a gains file (keyword arguments as :func:`gains_document`).

    The document is validated before anything is written, so an invalid result never
    replaces an existing file.
    """
    return write_gains_document(path, gains_document(gains, params, **kwargs))


def write_gains_document(path: str | os.PathLike[str], doc: dict[str, Any]) -> Path:
    """Atomically write a gains document after :func:`validate_gains_document` (so a file
    the loader would refuse is never written)."""
    validate_gains_document(doc, where=str(path))
    return atomic_write_json(path, doc)


def _field(doc: dict[str, Any], key: str, where: str) -> Any:
    if key not in doc:
        raise GainsFileError(f"{where}: missing field '{key}'")
    return doc[key]


def validate_gains_document(
    doc: Any, *, where: str = "gains file", require_validation: bool = False
) -> LoadedGains:
    """Check a gains document (docs/design.md, "The gains file"); raise
    :class:`GainsFileError` naming the field.

    First the format's checks (:func:`tuner.control.gains_format.read_format`: a version-1
    document is migrated), then the ones that need the CL law. With ``require_validation``
    the file must also record a passed validation on the loop that runs
    (:func:`validation_problem`).
    """
    fmt = read_format(doc, where=where, require_validation=require_validation)
    gains, friction, params = fmt.gains, fmt.friction, fmt.params
    # read_format checked K against the closed form; here against the law built by the method
    K_law = check_K(fmt.K, _law_K(gains, params, friction, where), where)
    problem = nominal_loop_problem(K_law, params)
    if problem:
        raise GainsFileError(f"{where}: state_feedback.K: {problem}")
    return LoadedGains(
        gains=gains,
        K=K_law,
        friction=friction,
        voltage_limit_V=fmt.voltage_limit_V,
        params=params,
        document=fmt.document,
        validation=fmt.validation,
        format=fmt,
    )


def _law_K(gains: CLGains, params: FlexibleLinkParams, friction: str, where: str) -> np.ndarray:
    """K of the CL law of ``gains`` at ``params`` (CasADi, eq. (23)); refused when it is not
    finite."""
    try:
        return cl_law(gains, params, friction).K
    except ConfigError:  # LinearLaw refuses a K that is not 4 finite numbers
        raise GainsFileError(
            f"{where}: gains: the CL law of these gains and nominal_parameters has no finite K"
        ) from None


def nominal_loop_problem(K: np.ndarray, params: FlexibleLinkParams) -> str:
    """Why the nominal closed loop of ``K`` is not stable ('' when it is).

    The loop is the design model at ``params`` (continuous time, :func:`plant.design_model.
    linearise`) under V = K . e without the clamp; it must have every pole in Re s < 0.
    """
    A, B = linearise(params)
    with np.errstate(all="ignore"):
        closed = A + B @ np.asarray(K, dtype=float)[None, :]
    if not np.all(np.isfinite(closed)):
        return "the nominal closed loop A + B K overflows (not finite); K is not plausible"
    worst = float(np.max(np.linalg.eigvals(closed).real))
    if not worst < 0:
        return (
            "the nominal closed loop (design model at nominal_parameters) is not stable: the "
            f"largest real part of its poles is {worst:+.6g} 1/s, must be < 0"
        )
    return ""


def load_gains_file(
    path: str | os.PathLike[str], *, require_validation: bool = True
) -> LoadedGains:
    """Read and validate a gains file; errors name the file and the field.

    By default the file must record a passed validation on the loop that runs
    (:func:`validation_problem`); checks that examine gains (``certify``, ``validate``)
    pass ``require_validation=False``, and so does ``--accept-unvalidated``.
    """
    doc = read_file(path)
    return validate_gains_document(doc, where=str(path), require_validation=require_validation)
