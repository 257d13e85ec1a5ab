"""A checked gains file as code for another controller: MATLAB, .mat, C, standalone Python.

``cltune export`` (:mod:`tuner.cli.handoff`) writes one of

- ``cltune_gains.m`` (:func:`render_matlab`): a MATLAB script defining the struct
  ``cltune_gains`` (K, V_max, Ts, the derivative filter's discrete transfer function in
  z^-1 for Simulink's Discrete Transfer Fcn block, the sensor calibration, provenance);
- ``cltune_gains.mat`` (:func:`render_mat`): the same struct (``scipy.io.savemat``);
- ``cltune_gains.h`` (:func:`render_c`): a C99 header with the constants and
  ``cltune_reset`` / ``cltune_step``, the sampled law of
  :class:`tuner.control.sampled_law.SampledController` in the same floating-point order;
- ``cltune_gains.py`` (:func:`render_python`): a module with no imports beyond the standard
  library, the constants and a ``Controller`` class in the same arithmetic.

Every number is the gains file's (the file's K, clamp, period, filter coefficients and
calibration, as :func:`tuner.control.gains_format.read_format` checked them), printed with
``%.17g`` so it round-trips exactly, and every export carries its provenance
(:class:`ExportSource`): the source path, the sha256 of the file's bytes, the schema
version, the cltune version and git commit of the export, its time, the validation verdict
and model, the loop. numpy only; scipy is imported inside :func:`render_mat`.
"""

from __future__ import annotations

import hashlib
import inspect
import io
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import read_bytes
from plant.errors import GainsFileError
from tuner.control.gains_file import LoadedGains, provenance, validate_gains_document
from tuner.control.gains_format import margins_text, parse_bytes
from tuner.control.sampled_law import ALPHA_MAX_RAD, THETA_MAX_RAD, sample_in_range

__all__ = [
    "FILE_NAMES",
    "TARGETS",
    "ExportSource",
    "export_source",
    "read_for_export",
    "render",
    "render_c",
    "render_mat",
    "render_matlab",
    "render_python",
]

FILE_NAMES: dict[str, str] = {
    "matlab": "cltune_gains.m",
    "mat": "cltune_gains.mat",
    "c": "cltune_gains.h",
    "python": "cltune_gains.py",
}
"""The file each ``--to`` target writes in the output folder."""
TARGETS: tuple[str, ...] = tuple(FILE_NAMES)

ORDER_TEXT = "e = [alpha, theta - theta_d, alpha_dot, theta_dot]"
SIGNS_TEXT = (
    "a positive voltage turns the hub to positive theta; alpha (the gauge's tip deflection) is "
    "positive in the positive theta direction, the tip angle is theta + alpha, so a positive "
    "hub acceleration first makes alpha negative; negate a sensor that reads the other way "
    "before the law"
)
FIRST_SAMPLE_TEXT = (
    "the first sample after a reset puts both derivative filters at rest at the measured "
    "angles, s = (I - A)^-1 B u0, so the first velocity estimates are 0"
)
PROVENANCE_KEYS = (
    "source",
    "sha256",
    "schema_version",
    "exported_by",
    "cltune_version",
    "git_commit",
    "created",
    "validation_verdict",
    "validation_model",
    "validation_margins",
    "loop",
    "gains_cltune_version",
    "gains_git_commit",
    "gains_created",
)
"""The provenance entries of every export, in the order each target writes them: the gains file
read (path, digest, schema), the export (tool, version, commit, time), the file's validation
and loop, and the cltune that wrote the file."""


@dataclass(frozen=True)
class ExportSource:
    """What an export holds: the law's numbers, as the gains file states them, and provenance.

    Attributes
    ----------
    K : tuple of 4 float
        Gain row on e = [alpha, theta - theta_d, alpha_dot, theta_dot] [V/rad, V s/rad].
    v_max : float
        Clamp V_max [V].
    Ts : float
        Sample period [s] (``sampling.period_s``).
    rate_hz : float
        Loop rate [Hz].
    delay_samples : int
        0 or 1 (the voltage from the sample at t_k is applied from t_k, or from t_(k+1)).
    filter_num, filter_den : tuple of 3 float
        Derivative filter H(z) coefficients of z^0, z^-1, z^-2 (den[0] = 1) [1/s, -].
    filter_cutoff_hz, filter_cutoff_rad_s, filter_damping : float
        The filter's continuous cut-off [Hz, rad/s] and damping ratio [-].
    counts_per_rev : int
        Encoder counts per revolution.
    rad_per_count : float
        Hub angle per encoder count [rad].
    gauge_V_per_inch : float
        Strain-gauge calibration [V per inch of tip deflection].
    L_link_m : float
        Link length of the gauge's reading [m].
    rad_per_V : float
        alpha per gauge volt [rad/V].
    provenance : dict of str
        The keys of :data:`PROVENANCE_KEYS`, every value a string.
    """

    K: tuple[float, float, float, float]
    v_max: float
    Ts: float
    rate_hz: float
    delay_samples: int
    filter_num: tuple[float, float, float]
    filter_den: tuple[float, float, float]
    filter_cutoff_hz: float
    filter_cutoff_rad_s: float
    filter_damping: float
    counts_per_rev: int
    rad_per_count: float
    gauge_V_per_inch: float
    L_link_m: float
    rad_per_V: float
    provenance: dict[str, str]


def read_for_export(
    path: str | Path, *, require_validation: bool = True
) -> tuple[LoadedGains, bytes]:
    """The checked gains file at ``path`` and the bytes it was read from.

    The bytes are read once; the loader's checks on the document they hold decide (its
    message is the refusal, as :func:`tuner.control.gains_file.load_gains_file` gives it),
    so the sha256 of the provenance is the file that was checked.

    Raises
    ------
    GainsFileError
        The loader's refusal.
    """
    data = read_bytes(path, "gains file", error=GainsFileError)
    doc = parse_bytes(data, path)
    return validate_gains_document(
        doc, where=str(path), require_validation=require_validation
    ), data


def export_source(
    loaded: LoadedGains, data: bytes, *, source: str, target: str = ""
) -> ExportSource:
    """The numbers and provenance of an export of ``loaded`` (read from the bytes ``data`` of
    the file ``source``; ``target`` names the ``--to`` for the provenance)."""
    doc = loaded.document
    fmt = loaded.format
    filt = doc["derivative_filter"]
    enc = doc["sensors"]["encoder"]
    gauge = doc["sensors"]["strain_gauge"]
    validation = loaded.validation
    if validation is None:
        verdict, model = "none: the file records no validation (exported unvalidated)", ""
    else:
        verdict = str(validation.get("verdict"))
        if verdict != "pass":
            verdict += f": {validation.get('reason') or 'no reason recorded'}"
        elif not fmt.validated:  # a pass that does not vouch for this file (validation.bound)
            verdict = f"none: {fmt.unvalidated.split(';')[0]} (exported unvalidated)"
        model = str(validation.get("model", ""))
    gains_prov = doc.get("provenance") if isinstance(doc.get("provenance"), dict) else {}
    now = provenance()
    version = "2" if fmt.migrated_from is None else "1 (read as 2 through migrate)"
    loop = (
        f"{fmt.rate_hz:g} Hz, zero-order hold, delay {fmt.delay_samples} sample(s); "
        f"derivative filters {filt['cutoff_hz']:g} Hz, damping {filt['damping']:g}, Tustin"
    )
    prov = {
        "source": str(Path(source).resolve()),
        "sha256": hashlib.sha256(data).hexdigest(),
        "schema_version": version,
        "exported_by": f"cltune export --to {target}" if target else "tuner.control.export",
        "cltune_version": str(now["cltune_version"]),
        "git_commit": str(now["git_commit"]) or "unknown",
        "created": str(now["created"]),
        "validation_verdict": verdict,
        "validation_model": model,
        "validation_margins": margins_text(validation, fmt.period)
        if validation is not None
        else "not recorded",
        "loop": loop,
        "gains_cltune_version": str(gains_prov.get("cltune_version", "")),
        "gains_git_commit": str(gains_prov.get("git_commit", "")),
        "gains_created": str(gains_prov.get("created", "")),
    }
    K = tuple(float(k) for k in doc["state_feedback"]["K"])
    return ExportSource(
        K=(K[0], K[1], K[2], K[3]),
        v_max=float(doc["voltage_limit_V"]),
        Ts=float(doc["sampling"]["period_s"]),
        rate_hz=float(doc["sampling"]["rate_hz"]),
        delay_samples=int(doc["sampling"]["delay_samples"]),
        filter_num=_three(filt["num"]),
        filter_den=_three(filt["den"]),
        filter_cutoff_hz=float(filt["cutoff_hz"]),
        filter_cutoff_rad_s=float(filt["cutoff_rad_s"]),
        filter_damping=float(filt["damping"]),
        counts_per_rev=int(enc["counts_per_rev"]),
        rad_per_count=float(enc["rad_per_count"]),
        gauge_V_per_inch=float(gauge["V_per_inch"]),
        L_link_m=float(gauge["L_link_m"]),
        rad_per_V=float(gauge["rad_per_V"]),
        provenance=prov,
    )


def _three(values: list[Any]) -> tuple[float, float, float]:
    a, b, c = (float(v) for v in values)
    return a, b, c


def render(target: str, src: ExportSource) -> bytes:
    """The bytes of the export ``target`` (one of :data:`TARGETS`) of ``src``."""
    if target == "mat":
        return render_mat(src)
    renderers = {"matlab": render_matlab, "c": render_c, "python": render_python}
    if target not in renderers:
        raise GainsFileError(f"to: must be one of {', '.join(TARGETS)}, got {target!r}")
    return renderers[target](src).encode("utf-8")


# --------------------------------------------------------------------------- text helpers
def _num(x: float) -> str:
    """``x`` as ``%.17g`` (round-trips exactly), always with a '.' or an exponent."""
    text = f"{float(x):.17g}"
    return text if any(c in text for c in ".enN") else text + ".0"


def _printable(text: str) -> str:
    """``text`` on one line: control characters (a path may hold a newline) as ``\\uXXXX``
    escapes, everything else as it is (the files are UTF-8)."""
    return "".join(c if c.isprintable() else f"\\u{ord(c):04x}" for c in text)


def _utf8(text: str) -> str:
    """``text`` with what UTF-8 cannot encode (a lone surrogate, as JSON's ``"\\udcff"``
    gives) as a ``\\udcff`` escape; every other character as it is."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _wrapped(text: str, prefix: str, width: int = 92) -> list[str]:
    """``text`` in lines of at most ``width`` characters, each starting with ``prefix``."""
    return [prefix + line for line in textwrap.wrap(text, width - len(prefix))]


def _provenance_lines(src: ExportSource) -> list[str]:
    width = max(len(k) for k in PROVENANCE_KEYS)
    return [f"{k:<{width}} : {_printable(src.provenance[k])}" for k in PROVENANCE_KEYS]


def _matlab_struct(src: ExportSource) -> list[tuple[str, Any, str]]:
    """(field, value, comment) of the ``cltune_gains`` struct (numbers, rows or strings)."""
    return [
        ("K", list(src.K), "gain row on " + ORDER_TEXT + " [V/rad V/rad V*s/rad V*s/rad]"),
        ("V_max", src.v_max, "clamp: V = min(max(K*e, -V_max), V_max) [V]"),
        ("Ts", src.Ts, "sample period [s]: fixed-step solver and every discrete block"),
        ("rate_hz", src.rate_hz, "loop rate 1/Ts [Hz]"),
        ("delay_samples", float(src.delay_samples), "0: V from the sample at t_k applied at t_k"),
        ("filter_num", list(src.filter_num), "derivative filter numerator in z^-1 [1/s]"),
        ("filter_den", list(src.filter_den), "derivative filter denominator in z^-1 [-]"),
        ("filter_cutoff_hz", src.filter_cutoff_hz, "filter cut-off wc / (2 pi) [Hz]"),
        ("filter_cutoff_rad_s", src.filter_cutoff_rad_s, "filter cut-off wc [rad/s]"),
        ("filter_damping", src.filter_damping, "filter damping ratio zeta [-]"),
        ("counts_per_rev", float(src.counts_per_rev), "encoder counts per revolution"),
        ("rad_per_count", src.rad_per_count, "theta = rad_per_count * encoder counts [rad]"),
        ("gauge_V_per_inch", src.gauge_V_per_inch, "strain gauge [V per inch of deflection]"),
        ("L_link_m", src.L_link_m, "link length of the gauge's reading [m]"),
        ("rad_per_V", src.rad_per_V, "alpha = rad_per_V * gauge volts [rad]"),
        ("state_order", ORDER_TEXT, "the entries of e, in the order of K"),
    ]


def _matlab_value(value: Any) -> str:
    if isinstance(value, str):
        return "'" + _printable(value).replace("'", "''") + "'"
    if isinstance(value, list):
        return "[" + ", ".join(_num(v) for v in value) + "]"
    return _num(value)


def render_matlab(src: ExportSource) -> str:
    """``cltune_gains.m``: a script that defines the struct ``cltune_gains``."""
    lines = [
        "% cltune_gains.m: the tuned controlled-Lagrangian law of a cltune gains file.",
        "% Generated by `cltune export --to matlab`; do not edit (export again instead).",
        "% Run it (e.g. in a Simulink model's InitFcn callback) to define the struct",
        "% cltune_gains; docs/handoff.md says where each value goes in a QUARC model.",
        "%",
        "% Law, once per Ts: e = [alpha; theta - theta_d; alpha_dot; theta_dot],",
        "%   V = min(max(K * e, -V_max), V_max), alpha_dot and theta_dot from the",
        "%   derivative filter H(z) = (filter_num(1) + filter_num(2) z^-1 + filter_num(3) z^-2)",
        "%   / (filter_den(1) + filter_den(2) z^-1 + filter_den(3) z^-2) on alpha and theta",
        "%   (Tustin of s wc^2 / (s^2 + 2 zeta wc s + wc^2); Simulink: Discrete Transfer Fcn,",
        "%   sample time Ts).",
        *_wrapped(f"First sample: {FIRST_SAMPLE_TEXT}.", "% "),
        *_wrapped(f"Signs: {SIGNS_TEXT}.", "% "),
        "%",
        "% Provenance:",
        *(f"%   {line}" for line in _provenance_lines(src)),
        "",
        "cltune_gains = struct();",
    ]
    for name, value, comment in _matlab_struct(src):
        lines.append(f"cltune_gains.{name} = {_matlab_value(value)};  % {comment}")
    lines.append("cltune_gains.provenance = struct();")
    for key in PROVENANCE_KEYS:
        lines.append(f"cltune_gains.provenance.{key} = {_matlab_value(src.provenance[key])};")
    return "\n".join(lines) + "\n"


def render_mat(src: ExportSource) -> bytes:
    """``cltune_gains.mat``: the struct ``cltune_gains`` of :func:`render_matlab`
    (numbers as double, rows 1 x n, strings as char), MATLAB 5 format."""
    from scipy.io import savemat

    struct: dict[str, Any] = {}
    for name, value, _ in _matlab_struct(src):
        if isinstance(value, str):
            struct[name] = _utf8(value)
        else:
            struct[name] = np.atleast_2d(np.asarray(value, dtype=float))
    struct["provenance"] = {k: _utf8(src.provenance[k]) for k in PROVENANCE_KEYS}
    buf = io.BytesIO()
    savemat(buf, {"cltune_gains": struct}, do_compression=False, oned_as="row")
    return buf.getvalue()


def _c_comment(text: str) -> str:
    """``text`` inside a C block comment: neither ``*/`` (it would end the comment) nor
    ``/*`` (``-Wcomment``: a comment opened inside one) nor ``??`` (a trigraph in C99:
    ``??/`` at the end of a line splices it, ``-Wtrigraphs``) survives."""
    text = _printable(text).replace("*/", "* /").replace("/*", "/ *")
    return text.replace("??", "? ?").replace("??", "? ?")  # "???" needs the second pass


C_TEMPLATE = """\
/* cltune_gains.h: the tuned controlled-Lagrangian law of a cltune gains file (C99, header-only).
 * Generated by `cltune export --to c`; do not edit (export again instead).
 *
 * Use: include it in one or more files; per run call cltune_reset(&st) once, then every
 * CLTUNE_TS seconds V = cltune_step(&st, theta, alpha, theta_d) and apply V (write 0 V when
 * the loop stops). theta: hub angle from the encoder, zeroed at the start of the run
 * (cltune_theta_from_counts); alpha: tip deflection from the strain gauge
 * (cltune_alpha_from_gauge_volts); theta_d: set-point; all in rad.
 *
 * Law, per sample: alpha_dot and theta_dot from the derivative filter H(z) =
 * (NUM[0] + NUM[1] z^-1 + NUM[2] z^-2) / (DEN[0] + DEN[1] z^-1 + DEN[2] z^-2), the Tustin
 * discretisation of s wc^2 / (s^2 + 2 zeta wc s + wc^2), one on each angle, in transposed
 * direct form II (y = NUM[0] u + s1; s1 <- NUM[1] u - DEN[1] y + s2; s2 <- NUM[2] u - DEN[2] y);
 * {order}; V = clip(K . e, -V_MAX, V_MAX).
{first}
{signs}
 * Sensor fault: a sample with theta, alpha or theta_d not finite (NaN, inf) or out of range
 * (|alpha| > CLTUNE_ALPHA_MAX_RAD, |theta| or |theta_d| > CLTUNE_THETA_MAX_RAD) sets
 * st->fault; from it on cltune_step returns 0 V and no sample reaches the filters, until
 * cltune_reset. The clamp (cltune_clamp) returns 0 V for a NaN command.
 * The arithmetic is that of cltune's SampledController (tuner.controller), operation for
 * operation; numpy's BLAS may fuse or reorder a product and LAPACK solves the rest state by
 * LU, so the two agree to round-off (cltune's tests: within 1e-12 V on 1000 random runs).
 *
 * Provenance:
{provenance}
 */
#ifndef CLTUNE_GAINS_H
#define CLTUNE_GAINS_H

/* Gain row on e = [alpha, theta - theta_d, alpha_dot, theta_dot]
 * [V/rad, V/rad, V s/rad, V s/rad]. */
static const double CLTUNE_K[4] = {{{K}}};
/* Clamp [V]. */
static const double CLTUNE_V_MAX = {v_max};
/* Sample period [s] and rate [Hz]. */
static const double CLTUNE_TS = {Ts};
static const double CLTUNE_RATE_HZ = {rate_hz};
/* 0: the voltage from the sample at t_k is applied from t_k; 1: from t_(k+1). */
static const int CLTUNE_DELAY_SAMPLES = {delay};
/* Derivative filter: coefficients of z^0, z^-1, z^-2 [1/s] and [-]; cut-off [Hz], damping [-]. */
static const double CLTUNE_FILTER_NUM[3] = {{{num}}};
static const double CLTUNE_FILTER_DEN[3] = {{{den}}};
static const double CLTUNE_FILTER_CUTOFF_HZ = {cutoff_hz};
static const double CLTUNE_FILTER_DAMPING = {damping};
/* Sensors: encoder counts per revolution, hub angle per count [rad], alpha per gauge volt
 * [rad/V]. */
static const long CLTUNE_COUNTS_PER_REV = {cpr}L;
static const double CLTUNE_RAD_PER_COUNT = {rad_per_count};
static const double CLTUNE_RAD_PER_V = {rad_per_V};
/* sha256 of the gains file these numbers come from. */
static const char CLTUNE_GAINS_SHA256[] = "{sha256}";
/* The range of a sample [rad]: |alpha| (90 deg) and |theta|, |theta_d| (100 revolutions). */
static const double CLTUNE_ALPHA_MAX_RAD = {alpha_max};
static const double CLTUNE_THETA_MAX_RAD = {theta_max};

/* The law's state: the two transposed-direct-form-II states of each angle's filter. */
typedef struct {{
    double s_theta[2];
    double s_alpha[2];
    int started; /* 0 until the first cltune_step after cltune_reset */
    int fault;   /* 1 after a sample out of range or not finite: 0 V until cltune_reset */
}} cltune_state;

/* Start a run: the next cltune_step puts the filters at rest at its angles; clears fault. */
static inline void cltune_reset(cltune_state *st)
{{
    st->s_theta[0] = 0.0;
    st->s_theta[1] = 0.0;
    st->s_alpha[0] = 0.0;
    st->s_alpha[1] = 0.0;
    st->started = 0;
    st->fault = 0;
}}

/* The filter at rest with constant input u0: s = (I - A)^-1 B u0, with
 * A = [[-DEN[1], 1], [-DEN[2], 0]] and B = [NUM[1] - DEN[1] NUM[0], NUM[2] - DEN[2] NUM[0]]. */
static inline void cltune_filter_rest(double s[2], double u0)
{{
    const double b0 = CLTUNE_FILTER_NUM[0];
    const double a1 = CLTUNE_FILTER_DEN[1];
    const double a2 = CLTUNE_FILTER_DEN[2];
    const double r0 = (CLTUNE_FILTER_NUM[1] - a1 * b0) * u0;
    const double r1 = (CLTUNE_FILTER_NUM[2] - a2 * b0) * u0;
    const double m00 = 1.0 + a1; /* I - A = [[1 + a1, -1], [a2, 1]] */
    const double det = m00 + a2;
    s[0] = (r0 + r1) / det;
    s[1] = (m00 * r1 - a2 * r0) / det;
}}

/* One filter sample: y = s[0] + NUM[0] u; s <- A s + B u. Returns y [unit of u per second]. */
static inline double cltune_filter_step(double s[2], double u)
{{
    const double b0 = CLTUNE_FILTER_NUM[0];
    const double a1 = CLTUNE_FILTER_DEN[1];
    const double a2 = CLTUNE_FILTER_DEN[2];
    const double y = s[0] + b0 * u;
    const double n0 = (-a1 * s[0] + s[1]) + (CLTUNE_FILTER_NUM[1] - a1 * b0) * u;
    const double n1 = -a2 * s[0] + (CLTUNE_FILTER_NUM[2] - a2 * b0) * u;
    s[0] = n0;
    s[1] = n1;
    return y;
}}

/* The voltage applied for a command v: clip(v, -V_MAX, V_MAX) [V]; 0 V for a NaN v. */
static inline double cltune_clamp(double v)
{{
    if (v > CLTUNE_V_MAX) {{
        return CLTUNE_V_MAX;
    }}
    if (v < -CLTUNE_V_MAX) {{
        return -CLTUNE_V_MAX;
    }}
    return v == v ? v : 0.0; /* NaN is not equal to itself */
}}

/* One sample of the law: the voltage to apply until the next sample [V]. */
static inline double cltune_step(cltune_state *st, double theta, double alpha, double theta_d)
{{
    double theta_dot, alpha_dot, v;
    /* every comparison with NaN is false: a NaN or inf sample is out of range */
    if (!(theta >= -CLTUNE_THETA_MAX_RAD && theta <= CLTUNE_THETA_MAX_RAD
          && alpha >= -CLTUNE_ALPHA_MAX_RAD && alpha <= CLTUNE_ALPHA_MAX_RAD
          && theta_d >= -CLTUNE_THETA_MAX_RAD && theta_d <= CLTUNE_THETA_MAX_RAD)) {{
        st->fault = 1;
    }}
    if (st->fault) {{
        return 0.0;
    }}
    if (!st->started) {{
        cltune_filter_rest(st->s_theta, theta);
        cltune_filter_rest(st->s_alpha, alpha);
        st->started = 1;
    }}
    theta_dot = cltune_filter_step(st->s_theta, theta);
    alpha_dot = cltune_filter_step(st->s_alpha, alpha);
    v = alpha * CLTUNE_K[0] + (theta - theta_d) * CLTUNE_K[1] + alpha_dot * CLTUNE_K[2]
        + theta_dot * CLTUNE_K[3];
    return cltune_clamp(v);
}}

/* Hub angle of an encoder reading [rad] (counts since the start of the run). */
static inline double cltune_theta_from_counts(long counts)
{{
    return (double)counts * CLTUNE_RAD_PER_COUNT;
}}

/* Tip deflection of a strain-gauge reading [rad]. */
static inline double cltune_alpha_from_gauge_volts(double volts)
{{
    return volts * CLTUNE_RAD_PER_V;
}}

#endif /* CLTUNE_GAINS_H */
"""


def _code_numbers(src: ExportSource) -> dict[str, Any]:
    """The numbers of the C and Python templates, each as its exact text (``%.17g``)."""
    return {
        "K": ", ".join(_num(k) for k in src.K),
        "v_max": _num(src.v_max),
        "Ts": _num(src.Ts),
        "rate_hz": _num(src.rate_hz),
        "delay": int(src.delay_samples),
        "num": ", ".join(_num(v) for v in src.filter_num),
        "den": ", ".join(_num(v) for v in src.filter_den),
        "cutoff_hz": _num(src.filter_cutoff_hz),
        "damping": _num(src.filter_damping),
        "cpr": int(src.counts_per_rev),
        "rad_per_count": _num(src.rad_per_count),
        "rad_per_V": _num(src.rad_per_V),
        "alpha_max": _num(ALPHA_MAX_RAD),
        "theta_max": _num(THETA_MAX_RAD),
    }


def render_c(src: ExportSource) -> str:
    """``cltune_gains.h``: the constants, ``cltune_state``, ``cltune_reset`` and
    ``cltune_step`` (C99, header-only)."""
    return C_TEMPLATE.format(
        order=_c_comment(ORDER_TEXT),
        first="\n".join(_wrapped(_c_comment(f"First sample: {FIRST_SAMPLE_TEXT}."), " * ")),
        signs="\n".join(_wrapped(_c_comment(f"Signs: {SIGNS_TEXT}."), " * ")),
        provenance="\n".join(f" *   {_c_comment(line)}" for line in _provenance_lines(src)),
        **_code_numbers(src),
        sha256=src.provenance["sha256"],
    )


PY_TEMPLATE = '''\
"""cltune_gains.py: the tuned controlled-Lagrangian law of a cltune gains file.

Generated by `cltune export --to python`; do not edit (export again instead). Standard
library only::

    from cltune_gains import Controller, theta_from_counts, alpha_from_gauge_volts

    ctl = Controller()
    ctl.reset()
    while running:                                   # every TS seconds
        v = ctl.step(theta_from_counts(counts), alpha_from_gauge_volts(volts), theta_d)
        write_motor_volts(v)
    write_motor_volts(0.0)

Law, per sample: alpha_dot and theta_dot from the derivative filter H(z) = (NUM[0] + NUM[1]
z^-1 + NUM[2] z^-2) / (DEN[0] + DEN[1] z^-1 + DEN[2] z^-2), the Tustin discretisation of
s wc^2 / (s^2 + 2 zeta wc s + wc^2), one on each angle, in transposed direct form II;
{order};
V = clip(K . e, -V_MAX, V_MAX). The arithmetic is that of cltune's SampledController
(tuner.controller), operation for operation; it agrees with it to round-off.

Sensor fault: a sample with theta, alpha or theta_d not finite (NaN, inf) or out of range
(|alpha| > ALPHA_MAX_RAD, |theta| or |theta_d| > THETA_MAX_RAD) sets ctl.fault; from it on
step() returns 0 V and no sample reaches the filters, until reset(). The clamp (clamp())
returns 0 V for a NaN command.

{first}

{signs}
"""

# Provenance:
{provenance}

PROVENANCE = {prov_dict}

K = ({K})
"""Gain row on e = [alpha, theta - theta_d, alpha_dot, theta_dot]
[V/rad, V/rad, V s/rad, V s/rad]."""
V_MAX = {v_max}
"""Clamp [V]."""
TS = {Ts}
"""Sample period [s]."""
RATE_HZ = {rate_hz}
"""Loop rate [Hz]."""
DELAY_SAMPLES = {delay}
"""0: the voltage from the sample at t_k is applied from t_k; 1: from t_(k+1)."""
FILTER_NUM = ({num})
"""Derivative filter numerator, coefficients of z^0, z^-1, z^-2 [1/s]."""
FILTER_DEN = ({den})
"""Derivative filter denominator, coefficients of z^0, z^-1, z^-2 [-]."""
FILTER_CUTOFF_HZ = {cutoff_hz}
FILTER_DAMPING = {damping}
COUNTS_PER_REV = {cpr}
RAD_PER_COUNT = {rad_per_count}
"""Hub angle per encoder count [rad]."""
RAD_PER_V = {rad_per_V}
"""Tip deflection alpha per strain-gauge volt [rad/V]."""
ALPHA_MAX_RAD = {alpha_max}
"""The largest |alpha| of a sample [rad] (90 deg)."""
THETA_MAX_RAD = {theta_max}
"""The largest |theta| and |theta_d| of a sample [rad] (100 revolutions)."""


def theta_from_counts(counts):
    """Hub angle of an encoder reading (counts since the start of the run) [rad]."""
    return float(counts) * RAD_PER_COUNT


def alpha_from_gauge_volts(volts):
    """Tip deflection of a strain-gauge reading [rad]."""
    return float(volts) * RAD_PER_V


def clamp(v):
    """The voltage applied for a command v: clip(v, -V_MAX, V_MAX) [V]; 0 V for a NaN v."""
    if v > V_MAX:
        return V_MAX
    if v < -V_MAX:
        return -V_MAX
    return v if v == v else 0.0  # NaN is not equal to itself


{sample_in_range}

def _rest(u0):
    """The filter's state at rest with constant input u0: s = (I - A)^-1 B u0."""
    b0, a1, a2 = FILTER_NUM[0], FILTER_DEN[1], FILTER_DEN[2]
    r0 = (FILTER_NUM[1] - a1 * b0) * u0
    r1 = (FILTER_NUM[2] - a2 * b0) * u0
    m00 = 1.0 + a1
    det = m00 + a2
    return [(r0 + r1) / det, (m00 * r1 - a2 * r0) / det]


def _filter_step(s, u):
    """One filter sample: y = s[0] + NUM[0] u; s <- A s + B u (in place). Returns y."""
    b0, a1, a2 = FILTER_NUM[0], FILTER_DEN[1], FILTER_DEN[2]
    y = s[0] + b0 * u
    n0 = (-a1 * s[0] + s[1]) + (FILTER_NUM[1] - a1 * b0) * u
    n1 = -a2 * s[0] + (FILTER_NUM[2] - a2 * b0) * u
    s[0] = n0
    s[1] = n1
    return y


class Controller:
    """The sampled law, one sample at a time: reset() once per run, step() every TS."""

    def __init__(self):
        self.v_cmd = 0.0
        self.fault = False
        self._s_theta = [0.0, 0.0]
        self._s_alpha = [0.0, 0.0]
        self._started = False

    def reset(self):
        """Start a run: the next step() puts the filters at rest at its angles; clears
        fault."""
        self.v_cmd = 0.0
        self.fault = False
        self._started = False

    def step(self, theta, alpha, theta_d):
        """The voltage to apply until the next sample [V] (angles in rad; v_cmd holds K . e);
        0 V from a sample out of range or not finite on (fault), until reset()."""
        theta, alpha, theta_d = float(theta), float(alpha), float(theta_d)
        if not sample_in_range(theta, alpha, theta_d):
            self.fault = True
        if self.fault:
            self.v_cmd = 0.0
            return 0.0
        if not self._started:
            self._s_theta = _rest(theta)
            self._s_alpha = _rest(alpha)
            self._started = True
        theta_dot = _filter_step(self._s_theta, theta)
        alpha_dot = _filter_step(self._s_alpha, alpha)
        v = alpha * K[0] + (theta - theta_d) * K[1] + alpha_dot * K[2] + theta_dot * K[3]
        self.v_cmd = v
        return clamp(v)
'''


def render_python(src: ExportSource) -> str:
    """``cltune_gains.py``: the constants and ``Controller`` (standard library only)."""
    # ascii() is a Python literal of the exact string in ASCII (\xe4, \U0001f600, \udcff):
    # a JSON string would write a character outside the BMP as two surrogates
    items = "".join(f"    {k!a}: {src.provenance[k]!a},\n" for k in PROVENANCE_KEYS)
    prov = "{\n" + items + "}"
    return PY_TEMPLATE.format(
        order=ORDER_TEXT,
        first="\n".join(_wrapped(f"First sample: {FIRST_SAMPLE_TEXT}.", "")),
        signs="\n".join(_wrapped(f"Signs: {SIGNS_TEXT}.", "")),
        provenance="\n".join(f"#   {line}" for line in _provenance_lines(src)),
        prov_dict=prov,
        sample_in_range=inspect.getsource(sample_in_range),  # the sampled law's own check
        **_code_numbers(src),
    )
