"""The versioned gains file that the controller package loads (docs/design.md section 5).

:func:`write_gains_file` writes it atomically; :func:`load_gains_file` validates it (schema,
controller, every number finite and plausible, inequalities (40), K consistent with the gains,
the nominal closed loop stable) and returns gains and K.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, read_text
from plant.design_model import linearise
from plant.errors import ConfigError, GainsError, GainsFileError
from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams, voltage_limit
from plant.validation import is_real, real, shown
from tuner.control.cl_gains import GAIN_MAX, GAIN_NAMES, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.linear_law import ERROR_STATE_NAMES, FRICTION_MODES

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

SCHEMA_VERSION = 1
CONTROLLER = "controlled_lagrangian"
LAW_TEXT = "V = clip(K . e, -voltage_limit_V, voltage_limit_V)"
K_RTOL = 1e-9
"""Relative tolerance, entry by entry, for K to count as agreeing with the gains."""
K_ATOL_REL = 1e-12
"""Absolute tolerance of each entry of K, relative to the largest entry of the law's K."""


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
        The whole file as read.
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
    validation: dict[str, Any] | None = None


VALIDATION_VERDICTS: tuple[str, ...] = ("pass", "fail")


def validation_problem(validation: Any) -> str:
    """Why a recorded validation does not allow the gains to run ('' when it does).

    A file may drive a rig only if ``validation.verdict`` is ``"pass"``: the gains were
    found stable on the sampled N-mode loop (both alpha readings) for every hold-out
    scenario and box corner when they were written (docs/design.md, "Which model decides").
    """
    if validation is None:
        return (
            "the file records no validation on the loop that runs (written by an older "
            "cltune or by hand); re-run `cltune tune`, or check it with `cltune validate` "
            "and pass --accept-unvalidated to use it anyway"
        )
    if not isinstance(validation, dict) or validation.get("verdict") not in VALIDATION_VERDICTS:
        return "validation.verdict must be 'pass' or 'fail'; the file was edited or corrupted"
    if validation["verdict"] != "pass":
        reason = validation.get("reason") or "no reason recorded"
        return (
            f"its recorded validation failed on the {validation.get('model', 'loop model')}: "
            f"{reason}; pass --accept-unvalidated to use it anyway"
        )
    return ""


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
) -> dict[str, Any]:
    """The gains file as a dict, with K computed from the CL law for these gains;
    ``validation`` is the record of the check on the loop that runs (omitted if None)."""
    law = cl_law(gains, params, friction)
    extra = {} if validation is None else {"validation": validation}
    return {
        "schema_version": SCHEMA_VERSION,
        "controller": CONTROLLER,
        "gains": gains.to_dict(),
        "friction": friction,
        "voltage_limit_V": float(voltage_limit_V),
        "state_feedback": {"order": list(ERROR_STATE_NAMES), "K": law.K.tolist(), "law": LAW_TEXT},
        "nominal_parameters": params.to_dict(),
        "metrics": metrics if metrics is not None else {"nominal": {}, "robust": {}},
        "provenance": prov if prov is not None else provenance(),
        **extra,
    }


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
    :class:`GainsFileError` naming the field. With ``require_validation`` the file must also
    record a passed validation on the loop that runs (:func:`validation_problem`)."""
    if not isinstance(doc, dict):
        raise GainsFileError(f"{where}: expected a JSON object at the top level")
    _check_header(doc, where)
    gains = _read_gains(doc, where)
    friction = _field(doc, "friction", where)
    if friction not in FRICTION_MODES:
        raise GainsFileError(
            f"{where}: friction must be one of {', '.join(FRICTION_MODES)}, got {shown(friction)}"
        )
    vlim = _field(doc, "voltage_limit_V", where)
    try:
        vlim = voltage_limit("voltage_limit_V", vlim)
    except ConfigError as exc:
        raise GainsFileError(f"{where}: {exc}") from None
    params = _read_params(doc, where)
    K_law = _check_state_feedback(doc, where, _law_K(gains, params, friction, where))
    problem = nominal_loop_problem(K_law, params)
    if problem:
        raise GainsFileError(f"{where}: state_feedback.K: {problem}")
    validation = doc.get("validation")
    if validation is not None and not isinstance(validation, dict):
        raise GainsFileError(f"{where}: validation must be an object")
    if require_validation:
        problem = validation_problem(validation)
        if problem:
            raise GainsFileError(f"{where}: refused: {problem}")
    return LoadedGains(
        gains=gains,
        K=K_law,
        friction=friction,
        voltage_limit_V=vlim,
        params=params,
        document=doc,
        validation=validation,
    )


def _check_header(doc: dict[str, Any], where: str) -> None:
    """schema_version and controller are the ones this cltune reads."""
    version = _field(doc, "schema_version", where)
    if isinstance(version, bool) or version != SCHEMA_VERSION:
        raise GainsFileError(
            f"{where}: schema_version {shown(version)} is not known (this cltune reads "
            f"{SCHEMA_VERSION}); upgrade cltune or re-export the file"
        )
    controller = _field(doc, "controller", where)
    if controller != CONTROLLER:
        raise GainsFileError(f"{where}: controller must be '{CONTROLLER}', got {shown(controller)}")


def _read_gains(doc: dict[str, Any], where: str) -> CLGains:
    """The five CL gains, checked against (40) by :class:`CLGains`."""
    g = _field(doc, "gains", where)
    if not isinstance(g, dict) or set(g) != set(GAIN_NAMES):
        raise GainsFileError(f"{where}: gains must have exactly the keys {', '.join(GAIN_NAMES)}")
    try:
        # the plausibility bound first: (40) squares a2, which overflows for |a2| > 1e154
        values = {n: real(n, g[n], lo=-GAIN_MAX, hi=GAIN_MAX) for n in GAIN_NAMES}
        return CLGains(**values)
    except GainsError as exc:
        raise GainsFileError(f"{where}: gains: {exc}") from None
    except ConfigError as exc:
        raise GainsFileError(f"{where}: gains.{exc}") from None


def _read_params(doc: dict[str, Any], where: str) -> FlexibleLinkParams:
    """The nominal plant parameters the law was built for, each in its plausible range
    (:data:`plant.parameters.PLAUSIBLE_RANGES`)."""
    nominal = _field(doc, "nominal_parameters", where)
    if not isinstance(nominal, dict):
        raise GainsFileError(
            f"{where}: nominal_parameters must be an object (name: value), got "
            f"{shown(nominal)} ({type(nominal).__name__})"
        )
    try:
        return FlexibleLinkParams.from_mapping(nominal, where="nominal_parameters")
    except ConfigError as exc:
        raise GainsFileError(f"{where}: {exc}") from None


def _law_K(gains: CLGains, params: FlexibleLinkParams, friction: str, where: str) -> np.ndarray:
    """K of the CL law of ``gains`` at ``params``; refused when it is not finite."""
    try:
        return cl_law(gains, params, friction).K
    except ConfigError:  # LinearLaw refuses a K that is not 4 finite numbers
        raise GainsFileError(
            f"{where}: gains: the CL law of these gains and nominal_parameters has no finite K"
        ) from None


def _check_state_feedback(doc: dict[str, Any], where: str, K_law: np.ndarray) -> np.ndarray:
    """state_feedback holds the error-state order and the K of the CL law; returns K_law."""
    sf = _field(doc, "state_feedback", where)
    if not isinstance(sf, dict):
        raise GainsFileError(f"{where}: state_feedback must be an object")
    if sf.get("order") != list(ERROR_STATE_NAMES):
        raise GainsFileError(
            f"{where}: state_feedback.order must be {list(ERROR_STATE_NAMES)}, "
            f"got {shown(sf.get('order'))}"
        )
    K = sf.get("K")
    if not (isinstance(K, list) and len(K) == 4 and all(is_real(k) for k in K)):
        raise GainsFileError(f"{where}: state_feedback.K must be 4 numbers, got {shown(K)}")
    K = np.array(K, dtype=float)
    if not np.all(np.isfinite(K)):
        raise GainsFileError(
            f"{where}: state_feedback.K must be 4 finite numbers, got {shown(K.tolist())}"
        )
    # Entry by entry: JSON round-trips floats exactly, so only round-off of the law differs.
    # The absolute part scales with the largest entry (a norm could overflow to inf).
    atol = K_ATOL_REL * float(np.max(np.abs(K_law)))
    with np.errstate(over="ignore"):
        agrees = bool(np.all(np.abs(K - K_law) <= atol + K_RTOL * np.abs(K_law)))
    if not agrees:
        raise GainsFileError(
            f"{where}: state_feedback.K {K.tolist()} disagrees with the CL law of the gains, "
            f"friction and nominal_parameters ({K_law.tolist()}); the file was edited or "
            "corrupted"
        )
    return K_law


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
    path = Path(path)
    text = read_text(path, "gains file", error=GainsFileError)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise GainsFileError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise GainsFileError(
            f"{path}: not valid JSON for a gains file (nested too deeply)"
        ) from None
    except ValueError:  # json reads no integer of more than sys.get_int_max_str_digits()
        raise GainsFileError(
            f"{path}: not valid JSON for a gains file (an integer of more than "
            f"{sys.get_int_max_str_digits()} digits)"
        ) from None
    return validate_gains_document(doc, where=str(path), require_validation=require_validation)
