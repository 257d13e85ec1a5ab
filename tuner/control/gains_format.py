"""The gains file's format, version 2: what a controller needs to run the law (numpy only).

A version-2 ``gains.json`` describes itself (docs/design.md section 5): besides the gains and
K it states the error state e (order, definition, units), the units of K, the loop rate and
hold, the derivative filters (continuous form, cut-off, damping, Tustin coefficients, initial
state), the sensor calibration (encoder counts per revolution, gauge volts per inch), the sign
conventions, the clamp and the validation the gains passed. This module holds

- :func:`describe`: the blocks that make a document self-describing, built from the loop
  (rate, filters, delay) and the link length;
- :func:`migrate`: a version-1 document as version 2 (the loop from its validation record,
  or the defaults of the rig, which version 1 assumed);
- :func:`read_format`: every check that needs no CasADi (structure, finiteness, the blocks
  agree with one another and with the rate, inequalities (40), K equal to the closed form of
  the CL law, the recorded validation and its binding), returning a :class:`GainsFormat`.
  :func:`tuner.control.gains_file.load_gains_file` adds the checks that need the design model
  (K against the law built in CasADi, a stable nominal loop);
- :func:`bind_validation` / :func:`binding_problem`: the digest ``validation.bound`` over
  :func:`bound_definition` in :func:`canonical_json` that binds a validation record to the
  gains, K, clamp, loop, filters and sensors it validated;
- :data:`SCHEMA_PATH`: the JSON Schema of version 2, shipped in the package.

Nothing here imports CasADi, scipy, cvxpy or matplotlib: the runtime controller
(:mod:`tuner.controller`) is built on it.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from copy import deepcopy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import decode_text, read_bytes
from plant.errors import ConfigError, GainsError, GainsFileError
from plant.parameters import INCH, PARAM_NAMES, PLAUSIBLE_RANGES, FlexibleLinkParams, voltage_limit
from plant.sensors import (
    COUNTS_PER_REV_MAX,
    ENCODER_COUNTS_PER_REV,
    FILTER_CUTOFF_RAD_S,
    FILTER_DAMPING,
    GAUGE_V_PER_INCH,
    LOOP_RATE_HZ,
)
from plant.validation import is_real, positive, real, shown, whole
from tuner.control.cl_closed_form import cl_gain_row
from tuner.control.cl_gains import GAIN_MAX, GAIN_NAMES, CLGains
from tuner.control.linear_law import FRICTION_MODES
from tuner.control.sampled_law import DerivativeFilter

__all__ = [
    "CONTROLLER",
    "ERROR_STATE_DEFINITION",
    "ERROR_STATE_UNITS",
    "K_UNITS",
    "LAW_TEXT",
    "SCHEMA_PATH",
    "SCHEMA_VERSION",
    "SIGN_CONVENTIONS",
    "GainsFormat",
    "bind_validation",
    "binding_problem",
    "bound_definition",
    "canonical_json",
    "check_K",
    "describe",
    "disk_guarantee",
    "margins_text",
    "migrate",
    "parse_bytes",
    "parse_json",
    "read_format",
    "recorded_margins",
    "validation_problem",
]

SCHEMA_VERSION = 2
"""The version this cltune writes; it reads 1 (migrated on reading, :func:`migrate`) and 2."""
READABLE_VERSIONS = (1, 2)
CONTROLLER = "controlled_lagrangian"
LAW_TEXT = "V = clip(K . e, -voltage_limit_V, voltage_limit_V)"
SCHEMA_PATH = Path(__file__).with_name("gains.schema.json")
"""The JSON Schema (draft 2020-12) of a version-2 gains file (a copy is docs/gains.schema.json)."""

ERROR_STATE_ORDER = ("alpha", "theta_error", "alpha_dot", "theta_dot")
ERROR_STATE_UNITS = ("rad", "rad", "rad/s", "rad/s")
K_UNITS = ("V/rad", "V/rad", "V s/rad", "V s/rad")
ERROR_STATE_DEFINITION = {
    "alpha": "tip deflection angle as the strain gauge reads it, "
    "alpha = rad_per_V * gauge volts (sensors.strain_gauge) [rad]",
    "theta_error": "theta - theta_d: the hub angle from the encoder (zeroed at the start of "
    "the run) minus the set-point theta_d [rad]",
    "alpha_dot": "the derivative filter's estimate of d(alpha)/dt from the sampled alpha "
    "(derivative_filter) [rad/s]",
    "theta_dot": "the derivative filter's estimate of d(theta)/dt from the sampled theta "
    "(derivative_filter) [rad/s]",
}
SIGN_CONVENTIONS = {
    "voltage": "a positive motor voltage drives the hub in the positive theta direction",
    "theta": "hub angle, positive in the direction a positive voltage turns the hub",
    "alpha": "tip deflection relative to the hub, positive in the positive theta direction; "
    "the tip angle is theta + alpha, so a positive hub acceleration first makes alpha "
    "negative (the tip lags)",
    "wiring": "if the encoder or the gauge reads the other way, negate it before the law "
    "(cltune rig: encoder_sign / gauge_sign; cltune identify refuses a reversed sign)",
}
FILTER_TEXT = "H(s) = s wc^2 / (s^2 + 2 zeta wc s + wc^2)"
DISCRETE_TEXT = (
    "Tustin (bilinear) s = (2/Ts) (1 - z^-1) / (1 + z^-1), no pre-warping; "
    "H(z) = (num[0] + num[1] z^-1 + num[2] z^-2) / (den[0] + den[1] z^-1 + den[2] z^-2)"
)
REALISATION_TEXT = (
    "transposed direct form II: y = num[0] u + s1; s1 <- num[1] u - den[1] y + s2; "
    "s2 <- num[2] u - den[2] y"
)
INITIAL_STATE_TEXT = (
    "at rest at the first sample u0 of the run: s = (I - A)^-1 B u0, so the first output is 0 "
    "(A = [[-den[1], 1], [-den[2], 0]], B = [num[1] - den[1] num[0], num[2] - den[2] num[0]])"
)
HOLD_TEXT = (
    "zero-order hold: the voltage computed from the sample at t_k is applied from t_k "
    "(delay_samples 0) or from t_(k+1) (delay_samples 1) until the next one"
)
COEFF_RTOL = 1e-12
"""Relative tolerance of the filter coefficients against the ones the rate, cut-off and damping
give (JSON round-trips floats exactly; the slack is for files written by other tools)."""

VALIDATION_VERDICTS: tuple[str, ...] = ("pass", "fail")


@dataclass(frozen=True)
class GainsFormat:
    """What a controller needs from a gains file, checked by :func:`read_format`.

    Attributes
    ----------
    K : ndarray, (4,)
        Gain row on e = [alpha, theta - theta_d, alpha_dot, theta_dot] [V/rad, V s/rad].
    voltage_limit_V : float
        The clamp [V].
    rate_hz : float
        Loop rate [Hz].
    delay_samples : int
        0 or 1 (see ``sampling.hold``).
    filter_cutoff : float
        Derivative-filter cut-off wc [rad/s].
    filter_damping : float
        Derivative-filter damping ratio zeta [-].
    counts_per_rev : int
        Encoder counts per revolution (quadrature).
    gauge_v_per_inch : float
        Strain-gauge calibration [V per inch of tip deflection].
    gauge_rad_per_V : float
        alpha per gauge volt [rad/V].
    validation : dict or None
        The recorded validation on the loop that runs.
    unvalidated : str
        Why the file counts as not validated ('' when it records a passed validation bound
        to this loop, :func:`validation_problem`, :func:`binding_problem`).
    gains : CLGains
        The five CL gains (inequalities (40) hold).
    friction : str
        ``compensate`` or ``keep``.
    params : FlexibleLinkParams
        The nominal parameters the law was computed for.
    migrated_from : int or None
        1 when the file was version 1 (read through :func:`migrate`), else None.
    document : dict
        The document, version 2.
    """

    K: np.ndarray
    voltage_limit_V: float
    rate_hz: float
    delay_samples: int
    filter_cutoff: float
    filter_damping: float
    counts_per_rev: int
    gauge_v_per_inch: float
    gauge_rad_per_V: float
    validation: dict[str, Any] | None
    unvalidated: str
    gains: CLGains
    friction: str
    params: FlexibleLinkParams
    migrated_from: int | None
    document: dict[str, Any]

    @property
    def period(self) -> float:
        """Sample period Ts = 1 / rate_hz [s]."""
        return 1.0 / self.rate_hz

    @property
    def validated(self) -> bool:
        """The file records a passed validation bound to the loop it states."""
        return not self.unvalidated


def describe(
    *,
    L_link: float,
    rate_hz: float = LOOP_RATE_HZ,
    filter_cutoff_hz: float = FILTER_CUTOFF_RAD_S / (2.0 * math.pi),
    filter_damping: float = FILTER_DAMPING,
    delay_samples: int = 0,
    counts_per_rev: int = ENCODER_COUNTS_PER_REV,
    gauge_v_per_inch: float = GAUGE_V_PER_INCH,
) -> dict[str, Any]:
    """The self-describing blocks of a version-2 document: ``sampling``,
    ``derivative_filter``, ``sensors``, ``signs`` (``state_feedback`` gains its
    ``definition``, ``units`` and ``K_units`` in :func:`state_feedback`).

    Parameters
    ----------
    L_link : float
        Link length [m] (the L of the gauge's alpha = 0.0254 V / L, Appendix A).
    rate_hz, filter_cutoff_hz, filter_damping, delay_samples
        The loop the gains run in (the validation's loop).
    counts_per_rev, gauge_v_per_inch
        Sensor calibration.
    """
    dt = 1.0 / float(rate_hz)
    filt = DerivativeFilter(dt, 2.0 * math.pi * float(filter_cutoff_hz), float(filter_damping))
    return {
        "sampling": {
            "rate_hz": float(rate_hz),
            "period_s": dt,
            "delay_samples": int(delay_samples),
            "hold": HOLD_TEXT,
        },
        "derivative_filter": {
            "applies_to": ["theta", "alpha"],
            "continuous": FILTER_TEXT,
            "cutoff_hz": float(filter_cutoff_hz),
            "cutoff_rad_s": filt.cutoff,
            "damping": filt.damping,
            "discretisation": "tustin",
            "discrete": DISCRETE_TEXT,
            "num": filt.b.tolist(),
            "den": filt.a.tolist(),
            "realisation": REALISATION_TEXT,
            "initial_state": INITIAL_STATE_TEXT,
        },
        "sensors": {
            "encoder": {
                "counts_per_rev": int(counts_per_rev),
                "rad_per_count": 2.0 * math.pi / counts_per_rev,
                "zero": "the hub angle when the run starts",
            },
            "strain_gauge": {
                "V_per_inch": float(gauge_v_per_inch),
                "L_link_m": float(L_link),
                "rad_per_V": INCH / (float(gauge_v_per_inch) * float(L_link)),
                "reading": "alpha = 0.0254 * volts / (V_per_inch * L_link) (Appendix A: the "
                "tip deflection in inches over the link length)",
            },
        },
        "signs": dict(SIGN_CONVENTIONS),
    }


LOOP_KEYS = ("rate_hz", "filter_cutoff_hz", "filter_damping", "delay_samples")
"""The fields of a loop record (``validation.loop``, ``LoopModel.to_dict()``) the file states."""


def describe_loop(L_link: float, loop: dict[str, Any] | None) -> dict[str, Any]:
    """:func:`describe` of the loop record ``loop`` (its :data:`LOOP_KEYS`; the rig's
    defaults for the ones it lacks, all of them for None)."""
    return describe(L_link=L_link, **{k: loop[k] for k in LOOP_KEYS if k in (loop or {})})


_MIGRATED_LOOP: dict[str, Any] = {
    "rate_hz": positive,
    "filter_cutoff_hz": positive,
    "filter_damping": positive,
    "delay_samples": lambda field, value: whole(field, value, lo=0, hi=1),
}
"""The check of each :data:`LOOP_KEYS` field of a version-1 loop record (the version-2 rules:
the filter's Nyquist rule is :class:`DerivativeFilter`'s)."""


def loop_keys(loop: dict[str, Any]) -> list[str]:
    """The :data:`LOOP_KEYS` that the loop record ``loop`` holds."""
    return [k for k in LOOP_KEYS if k in loop]


def state_feedback(K: np.ndarray) -> dict[str, Any]:
    """The ``state_feedback`` block of gain row ``K`` (order, definition, units, K, law)."""
    return {
        "order": list(ERROR_STATE_ORDER),
        "definition": dict(ERROR_STATE_DEFINITION),
        "units": list(ERROR_STATE_UNITS),
        "K": [float(k) for k in K],
        "K_units": list(K_UNITS),
        "law": LAW_TEXT,
    }


def migrate(doc: dict[str, Any], where: str = "") -> dict[str, Any]:
    """A version-1 document as version 2 (a new dict; a version-2 one is returned as is but
    for the old metric names of its ``metrics`` block, :data:`OLD_METRIC_NAMES`, renamed).

    Version 1 stated no loop: its gains ran at the rig's defaults (1 kHz, 50 Hz filters with
    damping 0.9, no delay), and a validation record names the loop it was checked on, which
    then decides. The sensors are the SRV02's (4096 counts per revolution, 1 V per inch).
    The fields the new blocks are computed from (``nominal_parameters.L_link``, the loop
    record's :data:`LOOP_KEYS`) are checked first as version 2 checks them, so a bad one is
    a :class:`GainsFileError` naming it (``where``, the file, starts the message).
    """
    if doc.get("schema_version") != 1:
        return _renamed_metrics(doc)
    where = f"{where}: " if where else ""
    new = deepcopy(doc)
    validation = doc.get("validation")
    loop = validation.get("loop") if isinstance(validation, dict) else None
    loop = loop if isinstance(loop, dict) else {}
    params = doc.get("nominal_parameters")
    if not isinstance(params, dict) or "L_link" not in params:
        raise GainsFileError(f"{where}nominal_parameters.L_link: missing; cannot migrate the file")
    try:  # the fields the new blocks are computed from, checked before any arithmetic
        lo, hi = PLAUSIBLE_RANGES["L_link"]
        L_link = real("nominal_parameters.L_link", params["L_link"], lo=lo, hi=hi)
        checked = {k: _MIGRATED_LOOP[k](f"validation.loop.{k}", loop[k]) for k in loop_keys(loop)}
        try:
            blocks = describe_loop(L_link, checked)
        except ConfigError as exc:  # the filter's Nyquist rule
            raise ConfigError(f"validation.loop: {exc}") from None
    except ConfigError as exc:
        raise GainsFileError(f"{where}{exc}; cannot migrate the file") from None
    sf = new.get("state_feedback")
    if isinstance(sf, dict):  # version 1 held order, K and law; the rest is the definition
        full = state_feedback(np.zeros(4))
        kept = {k: sf[k] for k in ("order", "K", "law") if k in sf}
        new["state_feedback"] = {**full, **kept, **{k: v for k, v in sf.items() if k not in full}}
    new.update(blocks)
    new["schema_version"] = SCHEMA_VERSION
    return _ordered(_renamed_metrics(new))


OLD_METRIC_NAMES: dict[str, str] = {"peak_alpha_deg": "peak_tip_deflection_deg"}
"""Metric names of older files -> the name cltune uses (docs/design.md section 3)."""


def _renamed_metrics(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` with the old metric names (:data:`OLD_METRIC_NAMES`) of its ``metrics`` block
    renamed, at any depth (a new dict when one is renamed, else ``doc`` itself). The block is
    a report, outside the validation's binding, so renaming it leaves the binding intact."""

    def rename(value: Any) -> Any:
        if isinstance(value, dict):
            return {OLD_METRIC_NAMES.get(k, k): rename(v) for k, v in value.items()}
        if isinstance(value, list):
            return [rename(v) for v in value]
        return value

    metrics = doc.get("metrics")
    if not isinstance(metrics, dict):
        return doc
    renamed = rename(metrics)
    return doc if renamed == metrics else {**doc, "metrics": renamed}


_ORDER = (
    "schema_version",
    "controller",
    "gains",
    "friction",
    "voltage_limit_V",
    "state_feedback",
    "sampling",
    "derivative_filter",
    "sensors",
    "signs",
    "nominal_parameters",
    "validation",
    "metrics",
    "provenance",
)


def _ordered(doc: dict[str, Any]) -> dict[str, Any]:
    """The document with its keys in the documented order (unknown keys last)."""
    known = {k: doc[k] for k in _ORDER if k in doc}
    return {**known, **{k: v for k, v in doc.items() if k not in known}}


def parse_json(text: str, where: str) -> Any:
    """``json.loads`` with the errors a gains file can raise as one-line
    :class:`GainsFileError`."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise GainsFileError(f"{where}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise GainsFileError(
            f"{where}: not valid JSON for a gains file (nested too deeply)"
        ) from None
    except ValueError:  # json reads no integer of more than sys.get_int_max_str_digits()
        raise GainsFileError(
            f"{where}: not valid JSON for a gains file (an integer of more than "
            f"{sys.get_int_max_str_digits()} digits)"
        ) from None


def read_file(path: str | Path) -> Any:
    """The JSON document of a gains file (not yet checked), errors naming the file."""
    return parse_bytes(read_bytes(Path(path), "gains file", error=GainsFileError), path)


def parse_bytes(data: bytes, path: str | Path) -> Any:
    """The JSON document in the bytes ``data`` of the gains file ``path`` (not yet checked)."""
    return parse_json(decode_text(data, path, "gains file", error=GainsFileError), str(path))


def validation_problem(validation: Any) -> str:
    """Why a recorded validation does not allow the gains to run ('' when it does).

    A file may drive a rig only if ``validation.verdict`` is ``"pass"``: the gains were
    found stable on the sampled N-mode loop (both alpha readings) for every hold-out
    scenario and box corner when they were written (docs/design.md, "Which model decides").
    """
    if validation is None:
        return (
            "the file records no validation on the loop that runs (written by an older "
            f"cltune or by hand); {REVALIDATE}"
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


REVALIDATE = (
    "re-validate it (`cltune tune`, or `cltune simulate FILE` writes the gains with a "
    "fresh check on the default loop), or pass --accept-unvalidated to use it anyway"
)
"""What a refusal of an unvalidated file tells to do (`cltune validate` writes no file)."""


def disk_guarantee(alpha: float) -> tuple[float, float]:
    """(gain [dB], phase [deg]): the simultaneous +- gain and phase changes a balanced disk
    margin ``alpha`` guarantees, 20 log10((2 + alpha) / (2 - alpha)) (inf for alpha >= 2)
    and 2 atan(alpha / 2)."""
    gain_db = 20 * math.log10((2 + alpha) / (2 - alpha)) if alpha < 2 else math.inf
    return gain_db, math.degrees(2 * math.atan(alpha / 2))


def recorded_margins(validation: Any) -> dict[str, float] | None:
    """The worst margins a validation record states (``validation.margins``, written by
    ``cltune tune``): ``{"disk": alpha, "delay_s": seconds}`` over its readings (a delay
    margin beyond the scan, recorded as null, is inf); None when it records none."""
    rec = validation.get("margins") if isinstance(validation, dict) else None
    worst = rec.get("worst") if isinstance(rec, dict) else None
    if not isinstance(worst, dict):
        return None
    out = {"disk": math.inf, "delay_s": math.inf}
    for by_metric in worst.values():
        for metric in out:
            entry = by_metric.get(metric) if isinstance(by_metric, dict) else None
            v = entry.get("value") if isinstance(entry, dict) else None
            if is_real(v):
                out[metric] = min(out[metric], float(v))
    return out


def margins_text(validation: Any, period_s: float) -> str:
    """One line with the recorded worst disk and delay margins and where they were checked
    (``period_s``: the loop period, for the delay in samples), or why there are none."""
    m = recorded_margins(validation)
    if m is None:
        return "not recorded (the file records no stability margins)"
    a, d = m["disk"], m["delay_s"]
    disk = f"disk {a:.3f}"
    if a < 2:
        db, deg = disk_guarantee(a)
        disk += f" (+-{db:.2f} dB, +-{deg:.1f} deg)"
    delay = (
        f"delay {d * 1e3:.3f} ms ({d / period_s:.2f} samples)"
        if math.isfinite(d)
        else "delay beyond the scan"
    )
    rec = validation["margins"]
    sets = rec.get("sets") if isinstance(rec.get("sets"), dict) else {}
    where = ", ".join(f"{k} {v}" for k, v in sets.items())
    if rec.get("worst_case_search"):
        where += ", worst-case search"
    return f"worst {disk}, {delay}" + (f" over {where}" if where else "")


BOUND_SKIP = "bound"
"""The key of the validation record that holds its binding (not itself bound)."""


def _as_floats(value: Any) -> Any:
    """``value`` with every number (not bool) a float, for :func:`canonical_json`."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int | float):
        try:
            return float(value)
        except OverflowError:  # an integer beyond float range stays as written
            return value
    if isinstance(value, dict):
        return {str(k): _as_floats(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_as_floats(v) for v in value]
    return repr(value)


def canonical_json(value: Any) -> str:
    """The canonical text of a JSON value (docs/design.md section 5): every number as a
    float (its ``repr``, the shortest text that round-trips), keys sorted, no spaces,
    ASCII only (``json.dumps(..., sort_keys=True, separators=(",", ":"))``)."""
    return json.dumps(_as_floats(value), sort_keys=True, separators=(",", ":"))


def digest(value: Any) -> str:
    """sha256 (hex) of :func:`canonical_json` of ``value``."""
    return hashlib.sha256(canonical_json(value).encode("ascii")).hexdigest()


def _pick(block: Any, keys: tuple[str, ...]) -> Any:
    return {k: block.get(k) for k in keys} if isinstance(block, dict) else block


def bound_definition(doc: dict[str, Any]) -> dict[str, Any]:
    """The definition of the validated loop in a version-2 ``doc``, field by field: what
    the validation record's digest covers (docs/design.md section 5)."""
    sf = doc.get("state_feedback")
    sensors = doc.get("sensors") if isinstance(doc.get("sensors"), dict) else {}
    validation = doc.get("validation")
    if isinstance(validation, dict):
        validation = {k: v for k, v in validation.items() if k != BOUND_SKIP}
    return {
        "gains": doc.get("gains"),
        "friction": doc.get("friction"),
        "state_feedback": _pick(sf, ("K",)),
        "voltage_limit_V": doc.get("voltage_limit_V"),
        "sampling": _pick(doc.get("sampling"), ("rate_hz", "period_s", "delay_samples")),
        "derivative_filter": _pick(
            doc.get("derivative_filter"), ("cutoff_hz", "cutoff_rad_s", "damping", "num", "den")
        ),
        "sensors": {
            "encoder": _pick(sensors.get("encoder"), ("counts_per_rev", "rad_per_count")),
            "strain_gauge": _pick(
                sensors.get("strain_gauge"), ("V_per_inch", "L_link_m", "rad_per_V")
            ),
        },
        "nominal_parameters": doc.get("nominal_parameters"),
        "validation": validation,
    }


def _field_digests(definition: dict[str, Any]) -> dict[str, str]:
    """``{field: digest}``, one level into each block (``gains.a1``, ``sampling.delay_samples``,
    ``validation.verdict``; ``friction``, ``voltage_limit_V``)."""
    out: dict[str, str] = {}
    for key, value in definition.items():
        if isinstance(value, dict) and value:
            out.update({f"{key}.{k}": digest(v) for k, v in value.items()})
        else:
            out[key] = digest(value)
    return out


def bind_validation(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` (version 2, a new dict) with its validation record bound to it:
    ``validation.bound`` = {"sha256": digest of :func:`bound_definition`, "fields":
    {field: digest}}. A document without a validation record is returned as is."""
    if not isinstance(doc.get("validation"), dict):
        return doc
    definition = bound_definition(doc)
    bound = {"sha256": digest(definition), "fields": _field_digests(definition)}
    validation = {k: v for k, v in doc["validation"].items() if k != BOUND_SKIP}
    return {**doc, "validation": {**validation, BOUND_SKIP: bound}}


def binding_problem(doc: dict[str, Any], *, version1: bool = False) -> str:
    """Why the validation record of ``doc`` (version 2; ``version1``: migrated from 1) does
    not vouch for the loop the file states ('' when its digest matches; '' too when it has
    no record)."""
    validation = doc.get("validation")
    if not isinstance(validation, dict):
        return ""
    bound = validation.get(BOUND_SKIP)
    if bound is None and version1:
        return (
            "its validation record (version 1) is not bound to the gains, K and loop beside "
            "it; `cltune migrate FILE` runs the check again and binds it, or pass "
            "--accept-unvalidated to use it anyway"
        )
    if bound is None:
        return (
            "its validation record is not bound to the gains, K and loop beside it (written "
            f"by a cltune before validation.bound); {REVALIDATE}"
        )
    fields = bound.get("fields") if isinstance(bound, dict) else None
    if not (
        isinstance(bound, dict)
        and isinstance(bound.get("sha256"), str)
        and isinstance(fields, dict)
        and all(isinstance(v, str) for v in fields.values())
    ):
        return f"validation.bound must be {{sha256, fields}} of hex digests; {REVALIDATE}"
    definition = bound_definition(doc)
    if digest(definition) == bound["sha256"]:
        return ""
    now = _field_digests(definition)
    changed = sorted(k for k in set(now) | set(fields) if now.get(k) != fields.get(k))
    what = ", ".join(changed) if changed else "validation.bound"
    return f"edited after validation: {what}; {REVALIDATE}"


def check_K(K: np.ndarray, K_law: np.ndarray, where: str) -> np.ndarray:
    """The file's K (4 finite numbers) must be the K of the CL law, entry by entry to
    :data:`K_RTOL` (plus :data:`K_ATOL_REL` of the largest entry); returns ``K_law``."""
    # JSON round-trips floats exactly, so only round-off of the law differs. The absolute
    # part scales with the largest entry (a norm could overflow to inf).
    atol = K_ATOL_REL * float(np.max(np.abs(K_law)))
    with np.errstate(over="ignore", invalid="ignore"):
        agrees = bool(np.all(np.abs(K - K_law) <= atol + K_RTOL * np.abs(K_law)))
    if not agrees:
        raise GainsFileError(
            f"{where}: state_feedback.K {K.tolist()} disagrees with the CL law of the gains, "
            f"friction and nominal_parameters ({K_law.tolist()}); the file was edited or "
            "corrupted"
        )
    return K_law


K_RTOL = 1e-9
"""Relative tolerance, entry by entry, for K to count as agreeing with the gains."""
K_ATOL_REL = 1e-12
"""Absolute tolerance of each entry of K, relative to the largest entry of the law's K."""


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
    """The nominal plant parameters the law was built for: every one of
    :data:`plant.parameters.PARAM_NAMES`, each in its plausible range
    (:data:`plant.parameters.PLAUSIBLE_RANGES`)."""
    nominal = _field(doc, "nominal_parameters", where)
    if not isinstance(nominal, dict):
        raise GainsFileError(
            f"{where}: nominal_parameters must be an object (name: value), got "
            f"{shown(nominal)} ({type(nominal).__name__})"
        )
    try:
        params = FlexibleLinkParams.from_mapping(nominal, where="nominal_parameters")
    except ConfigError as exc:
        raise GainsFileError(f"{where}: {exc}") from None
    missing = [name for name in PARAM_NAMES if name not in nominal]
    if missing:  # Table 1 in their place would be a plant the law was not computed for
        raise GainsFileError(
            f"{where}: nominal_parameters: missing {', '.join(missing)} (a gains file states "
            "every parameter the law was computed for)"
        )
    return params


def _read_law(doc: dict[str, Any], K: np.ndarray, where: str) -> tuple[CLGains, str, Any]:
    """The gains, friction and nominal parameters; K must be their CL law (closed form,
    :func:`tuner.control.cl_closed_form.cl_gain_row`)."""
    gains = _read_gains(doc, where)
    friction = _field(doc, "friction", where)
    if friction not in FRICTION_MODES:
        raise GainsFileError(
            f"{where}: friction must be one of {', '.join(FRICTION_MODES)}, got {shown(friction)}"
        )
    params = _read_params(doc, where)
    with np.errstate(all="ignore"):
        K_law = cl_gain_row(gains, params, friction)
    if not np.all(np.isfinite(K_law)):
        raise GainsFileError(
            f"{where}: gains: the CL law of these gains and nominal_parameters has no finite K"
        )
    check_K(K, K_law, where)
    return gains, friction, params


def _field(doc: dict[str, Any], key: str, where: str) -> Any:
    if key not in doc:
        raise GainsFileError(f"{where}: missing field '{key}'")
    return doc[key]


def _block(doc: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    block = _field(doc, key, where)
    if not isinstance(block, dict):
        raise GainsFileError(f"{where}: {key} must be an object, got {shown(block)}")
    return block


def _number(block: dict[str, Any], name: str, where: str) -> float:
    """The finite number at the dotted field ``name`` (its last part is the key in ``block``)."""
    key = name.rsplit(".", 1)[-1]
    if key not in block:
        raise GainsFileError(f"{where}: missing field '{name}'")
    value = block[key]
    if not is_real(value) or not math.isfinite(float(value)):
        raise GainsFileError(f"{where}: {name} must be a finite number, got {shown(value)}")
    return float(value)


def _same(name: str, got: Any, want: Any, where: str) -> None:
    if got != want:
        raise GainsFileError(f"{where}: {name} must be {shown(want)}, got {shown(got)}")


def _text(name: str, got: Any, where: str) -> None:
    """A sentence for people (its wording may change within a schema version; its meaning
    is the version's): any non-empty string."""
    if not (isinstance(got, str) and got.strip()):
        raise GainsFileError(f"{where}: {name} must be a non-empty text, got {shown(got)}")


def _close(name: str, got: float, want: float, where: str, hint: str) -> None:
    if not abs(got - want) <= COEFF_RTOL * max(abs(want), 1e-300):
        raise GainsFileError(f"{where}: {name} is {got!r} but {hint} gives {want!r}")


def read_format(
    doc: Any, *, where: str = "gains file", require_validation: bool = False
) -> GainsFormat:
    """Check everything a controller uses that needs no plant model; raise
    :class:`GainsFileError` naming the field.

    A version-1 document is read through :func:`migrate`. Checked: the header, the error
    state (order, units, K units and law exactly; a definition text per entry), K (4 finite
    numbers), the clamp, the
    sampling block (a rate the filters' Nyquist rule allows, period = 1 / rate), the filter
    coefficients equal to the Tustin discretisation of the stated cut-off and damping at that
    rate, the sensor calibration (rad per count and per volt from the stated counts, volts per
    inch and link length), the signs (a text per convention), and that a recorded validation
    names the same loop; the gains (inequalities (40)), friction and nominal parameters, and
    K equal to their CL law (:func:`check_K` against the closed form). The sentences for
    people (definitions, hold, the filter's forms, signs) may be reworded within a schema
    version; their meaning is the version's. A validation record counts only if its
    ``bound`` digest matches (:func:`binding_problem`; else ``GainsFormat.unvalidated`` says
    why). With ``require_validation`` the file must record a passed, bound validation
    (:func:`validation_problem`, :func:`binding_problem`).
    """
    if not isinstance(doc, dict):
        raise GainsFileError(f"{where}: expected a JSON object at the top level")
    version = _field(doc, "schema_version", where)
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise GainsFileError(
            f"{where}: schema_version {shown(version)} is not known (this cltune reads "
            f"{', '.join(map(str, READABLE_VERSIONS))}); upgrade cltune or re-export the file"
        )
    migrated_from = 1 if version == 1 else None
    doc = migrate(doc, where)
    _same("controller", _field(doc, "controller", where), CONTROLLER, where)
    K = _read_state_feedback(doc, where)
    try:
        vlim = voltage_limit("voltage_limit_V", _field(doc, "voltage_limit_V", where))
    except ConfigError as exc:
        raise GainsFileError(f"{where}: {exc}") from None
    rate, delay = _read_sampling(doc, where)
    cutoff, damping = _read_filter(doc, where, rate)
    cpr, v_per_inch, rad_per_V = _read_sensors(doc, where)
    signs = _block(doc, "signs", where)
    _same("signs", set(signs), set(SIGN_CONVENTIONS), where)
    for key in SIGN_CONVENTIONS:
        _text(f"signs.{key}", signs[key], where)
    validation = doc.get("validation")
    if validation is not None and not isinstance(validation, dict):
        raise GainsFileError(f"{where}: validation must be an object")
    _check_validation_loop(validation, rate, cutoff, damping, delay, where)
    gains, friction, params = _read_law(doc, K, where)
    unvalidated = validation_problem(validation) or binding_problem(
        doc, version1=migrated_from == 1
    )
    if require_validation and unvalidated:
        raise GainsFileError(f"{where}: refused: {unvalidated}")
    return GainsFormat(
        K=K,
        voltage_limit_V=vlim,
        rate_hz=rate,
        delay_samples=delay,
        filter_cutoff=cutoff,
        filter_damping=damping,
        counts_per_rev=cpr,
        gauge_v_per_inch=v_per_inch,
        gauge_rad_per_V=rad_per_V,
        validation=validation,
        unvalidated=unvalidated,
        gains=gains,
        friction=friction,
        params=params,
        migrated_from=migrated_from,
        document=doc,
    )


def _read_state_feedback(doc: dict[str, Any], where: str) -> np.ndarray:
    sf = _block(doc, "state_feedback", where)
    for key, want in (
        ("order", list(ERROR_STATE_ORDER)),
        ("units", list(ERROR_STATE_UNITS)),
        ("K_units", list(K_UNITS)),
        ("law", LAW_TEXT),
    ):
        _same(f"state_feedback.{key}", sf.get(key), want, where)
    definition = sf.get("definition")
    if not (isinstance(definition, dict) and set(definition) == set(ERROR_STATE_ORDER)):
        raise GainsFileError(
            f"{where}: state_feedback.definition must define {', '.join(ERROR_STATE_ORDER)}"
        )
    for key in ERROR_STATE_ORDER:
        _text(f"state_feedback.definition.{key}", definition[key], where)
    K = sf.get("K")
    if not (isinstance(K, list) and len(K) == 4 and all(is_real(k) for k in K)):
        raise GainsFileError(f"{where}: state_feedback.K must be 4 numbers, got {shown(K)}")
    K = np.array(K, dtype=float)
    if not np.all(np.isfinite(K)):
        raise GainsFileError(
            f"{where}: state_feedback.K must be 4 finite numbers, got {shown(K.tolist())}"
        )
    return K


def _read_sampling(doc: dict[str, Any], where: str) -> tuple[float, int]:
    s = _block(doc, "sampling", where)
    rate = _number(s, "sampling.rate_hz", where)
    if not rate > 0:
        raise GainsFileError(f"{where}: sampling.rate_hz must be > 0, got {rate:g}")
    _close(
        "sampling.period_s",
        _number(s, "sampling.period_s", where),
        1.0 / rate,
        where,
        "1 / sampling.rate_hz",
    )
    delay = s.get("delay_samples")
    if isinstance(delay, bool) or delay not in (0, 1):
        raise GainsFileError(f"{where}: sampling.delay_samples must be 0 or 1, got {shown(delay)}")
    _text("sampling.hold", s.get("hold"), where)
    return rate, int(delay)


def _read_filter(doc: dict[str, Any], where: str, rate: float) -> tuple[float, float]:
    f = _block(doc, "derivative_filter", where)
    for key, want in (("applies_to", ["theta", "alpha"]), ("discretisation", "tustin")):
        _same(f"derivative_filter.{key}", f.get(key), want, where)
    for key in ("continuous", "discrete", "realisation", "initial_state"):
        _text(f"derivative_filter.{key}", f.get(key), where)
    fc = _number(f, "derivative_filter.cutoff_hz", where)
    damping = _number(f, "derivative_filter.damping", where)
    try:
        filt = DerivativeFilter(1.0 / rate, 2.0 * math.pi * fc, damping)
    except ConfigError as exc:
        raise GainsFileError(f"{where}: derivative_filter: {exc}") from None
    _close(
        "derivative_filter.cutoff_rad_s",
        _number(f, "derivative_filter.cutoff_rad_s", where),
        filt.cutoff,
        where,
        "2 pi cutoff_hz",
    )
    for key, want in (("num", filt.b), ("den", filt.a)):
        got = f.get(key)
        if not (isinstance(got, list) and len(got) == 3 and all(is_real(v) for v in got)):
            raise GainsFileError(
                f"{where}: derivative_filter.{key} must be 3 numbers, got {shown(got)}"
            )
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            if not (w == 0.0 and g == 0.0):
                _close(
                    f"derivative_filter.{key}[{i}]",
                    float(g),
                    float(w),
                    where,
                    "the Tustin discretisation of the stated cut-off and damping at the rate",
                )
    return filt.cutoff, filt.damping


def _read_sensors(doc: dict[str, Any], where: str) -> tuple[int, float, float]:
    s = _block(doc, "sensors", where)
    enc = _block(s, "encoder", f"{where}: sensors")
    cpr = enc.get("counts_per_rev")
    if isinstance(cpr, bool) or not isinstance(cpr, int) or not 1 <= cpr <= COUNTS_PER_REV_MAX:
        raise GainsFileError(
            f"{where}: sensors.encoder.counts_per_rev must be a whole number in [1, "
            f"2^32], got {shown(cpr)}"
        )
    _close(
        "sensors.encoder.rad_per_count",
        _number(enc, "sensors.encoder.rad_per_count", where),
        2.0 * math.pi / cpr,
        where,
        "2 pi / counts_per_rev",
    )
    gauge = _block(s, "strain_gauge", f"{where}: sensors")
    v_per_inch = _number(gauge, "sensors.strain_gauge.V_per_inch", where)
    L = _number(gauge, "sensors.strain_gauge.L_link_m", where)
    if not (v_per_inch > 0 and L > 0):
        raise GainsFileError(f"{where}: sensors.strain_gauge: V_per_inch and L_link_m must be > 0")
    params = doc.get("nominal_parameters")
    if isinstance(params, dict) and is_real(params.get("L_link")) and params["L_link"] != L:
        raise GainsFileError(
            f"{where}: sensors.strain_gauge.L_link_m {L!r} is not nominal_parameters.L_link "
            f"{params['L_link']!r}"
        )
    rad_per_V = INCH / (v_per_inch * L)
    _close(
        "sensors.strain_gauge.rad_per_V",
        _number(gauge, "sensors.strain_gauge.rad_per_V", where),
        rad_per_V,
        where,
        "0.0254 / (V_per_inch L_link_m)",
    )
    return cpr, v_per_inch, rad_per_V


def _check_validation_loop(
    validation: dict[str, Any] | None,
    rate: float,
    cutoff: float,
    damping: float,
    delay: int,
    where: str,
) -> None:
    """A validation record's loop must be the file's sampling and filters."""
    loop = validation.get("loop") if isinstance(validation, dict) else None
    if not isinstance(loop, dict):
        return
    stated = {
        "rate_hz": rate,
        "filter_cutoff_hz": cutoff / (2.0 * math.pi),
        "filter_damping": damping,
        "delay_samples": delay,
    }
    for key, value in stated.items():
        if key in loop and not (
            is_real(loop[key]) and math.isclose(loop[key], value, rel_tol=1e-12)
        ):
            raise GainsFileError(
                f"{where}: validation.loop.{key} {shown(loop[key])} is not the file's "
                f"{value!r} (sampling / derivative_filter): the validation was on another loop"
            )
