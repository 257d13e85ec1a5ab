"""The signals of a rig log as identification uses them, and the sign and channel checks
made before any fit (:mod:`tuner.hardware.identify`; docs/hardware.md section 6)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from plant.design_model import linearise
from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from tuner.hardware.log import RigLog

SIGN_MARGIN = 0.5
"""A sign is accepted when its statistic (a cosine or correlation, see
:func:`_signal_findings`) is >= this margin, reversed when <= -margin; in between the channel
does not carry the signal it should. On simulated pulse and step logs (K_st 1.0-2.4, K_t
0.0065-0.009, B_eq 0.002-0.01, with or without Coulomb friction or a root strain gauge) the
correct signs give +0.61 to +1.0 (and -0.84 to -1.0 for alpha against theta'') with base
values up to 3 x off in K_st, K_t or B_eq; every other sign flip or permutation of theta,
alpha and V_applied is refused."""

DEFLECTION_RATIO_MAX = 1.0
"""Largest rms of alpha / rms of theta below a quarter of the base link frequency: the link
equation gives |alpha / theta| = g (f / f_link)^2 / |1 - (f / f_link)^2| <= 0.26 there even
for a link 3 x softer than the base (measured on the same logs: 0.001-0.15); swapped theta
and alpha give 30 (pulse log) and 208 (step log)."""

_SMOOTH_HZ = 10.0
"""Cut-off of the zero-phase low-pass applied to every signal before differentiating or
fitting [Hz]. The equations are linear and time invariant, so filtering every term with the
same filter leaves their coefficients unchanged; 10 Hz keeps the first link mode (3-6 Hz) and
removes the second (about 21 Hz, which the one-mode equations do not describe) and the
quantisation noise."""


# --------------------------------------------------------------------------- signals
@dataclass(frozen=True)
class _Signals:
    t: np.ndarray
    dt: float
    theta: np.ndarray
    alpha: np.ndarray
    volts: np.ndarray
    phase: np.ndarray


_STILL_LOG = (
    "log: the voltage or the hub motion is identically zero; identification needs a moving hub "
    "(run a step or pulse experiment)"
)

_REST_PREFIX_S = 1.0
"""Rest prepended to the record before filtering [s]: the runner opens the rig at 0 V with the
link at rest, so the true history before the first sample is known, and the zero-phase
filters then treat every signal's start alike (a padded edge would not commute with the
equations, and a step log's strongest excitation is at its start)."""

_END_TRIM_S = 0.3
"""Samples this close to the end are left out of the regressions (filter edge) [s]."""


def _uniform(rlog: RigLog) -> _Signals:
    """The sampled rows on a uniform grid (a real-time log may skip ticks), with a rest
    prefix of :data:`_REST_PREFIX_S` (phase ``prefix``)."""
    t = rlog.column("t")
    if t.size < 200:
        raise ConfigError(
            f"{rlog.path}: only {t.size} samples; identification needs at least 200 "
            "(a log of >= 1 s at the default rate)"
        )
    theta, alpha, volts = rlog.column("theta"), rlog.column("alpha"), rlog.column("V_applied")
    for name, col in (("theta", theta), ("alpha", alpha), ("V_applied", volts)):
        if not np.all(np.isfinite(col)):
            raise ConfigError(f"{rlog.path}: column {name} holds non-finite values")
    dts = np.diff(t)
    if np.any(dts <= 0):
        raise ConfigError(f"{rlog.path}: time stamps must increase")
    dt = float(np.median(dts))
    grid = t[0] + dt * np.arange(round((t[-1] - t[0]) / dt) + 1)
    # Angles are sampled: interpolate. The voltage is held: zero-order hold.
    # (a tolerance of 1e-3 dt, so that rounding in the time stamps never picks the previous
    # sample: the voltage must not shift by one period)
    hold = np.clip(np.searchsorted(t, grid + 1e-3 * dt, side="right") - 1, 0, t.size - 1)
    phase = rlog.phase[rlog.control][hold]
    n_pre = round(_REST_PREFIX_S / dt)
    theta_u, alpha_u = np.interp(grid, t, theta), np.interp(grid, t, alpha)
    return _Signals(
        t=dt * np.arange(n_pre + grid.size),
        dt=dt,
        theta=np.concatenate([np.full(n_pre, theta_u[0]), theta_u]),
        alpha=np.concatenate([np.full(n_pre, alpha_u[0]), alpha_u]),
        volts=np.concatenate([np.zeros(n_pre), volts[hold]]),
        phase=np.concatenate([np.full(n_pre, "prefix"), phase]),
    )


def _smooth_derivatives(
    x: np.ndarray, dt: float, cutoff_hz: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero-phase low-pass (4th-order Butterworth, filtfilt) and its 1st and 2nd derivative.

    The record is extended by its end values (``padtype="constant"``): the start is the rest
    prefix, the end is trimmed from the regressions.
    """
    nyq = 0.5 / dt
    wn = min((cutoff_hz or _SMOOTH_HZ) / nyq, 0.9)
    b, a = scipy.signal.butter(4, wn)
    xs = scipy.signal.filtfilt(b, a, x, padtype="constant", padlen=min(x.size - 1, 3 * b.size))
    d1 = np.gradient(xs, dt)
    d2 = np.gradient(d1, dt)
    return xs, d1, d2


def _lowpass(x: np.ndarray, dt: float) -> np.ndarray:
    return _smooth_derivatives(x, dt)[0]


def _fit_rows(sig: _Signals) -> slice:
    """Rows used by the regressions: all but the last :data:`_END_TRIM_S` (filter edge)."""
    return slice(0, max(10, sig.t.size - round(_END_TRIM_S / sig.dt)))


# --------------------------------------------------------------------------- signs, channels
def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def _nominal_hub_angle(sig: _Signals, base: FlexibleLinkParams) -> np.ndarray:
    """theta of the design model with the base parameters, from rest, driven by the log's
    held voltage (exact zero-order-hold discretisation)."""
    A, B = linearise(base)
    n = A.shape[0]
    Phi = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, n + 1))]]) * sig.dt)
    Ad, Bd = Phi[:n, :n], Phi[:n, n]
    x, theta = np.zeros(n), np.empty(sig.t.size)
    for k, v in enumerate(sig.volts):
        theta[k] = x[1]
        x = Ad @ x + Bd * v
    return theta


_WIRING = "(docs/hardware.md section 1)"
"""Where a finding of :func:`_signal_findings` sends the reader."""


def _signal_findings(sig: _Signals, base: FlexibleLinkParams) -> list[str]:
    """Sign and channel mistakes, found before any fit (one line each; empty if none).

    Three statistics, each scale-free, so they hold for any plant near the base one:

    * **theta follows V**: the cosine between theta - theta(0) and the hub angle of the
      design model with the base parameters driven by the logged voltage from rest. The
      hub's rigid-body motion (beta V = J_tot theta'' + D_eq theta', beta > 0) dominates
      theta, so a positive voltage turns the hub positive for any positive parameters:
      the cosine is near +1 whatever the exact values, near -1 with a reversed encoder or
      motor, near 0 when the column is not the hub angle.
    * **alpha is a deflection**: below a quarter of the base link frequency the link
      equation gives |alpha / theta| = g (f / f_link)^2 / |1 - (f / f_link)^2|, a small
      fraction (:data:`DEFLECTION_RATIO_MAX`); a rotation (the hub angle in the gauge's
      column) is as large as theta there.
    * **alpha lags the hub's acceleration**: in the same band alpha = -(g / omega^2)
      theta'' (the link's inertia holds the tip back), so the correlation of alpha with
      theta'' is near -1 when alpha's sign agrees with theta's, +1 when it does not.

    Together they separate a reversed encoder (theta against V, alpha against theta), a
    reversed gauge (alpha alone), a reversed motor or both sensors (theta against V, alpha
    with theta) and swapped or wrong channels.

    Raises
    ------
    ConfigError
        The voltage or the hub angle is identically zero (nothing to identify).
    """
    cos_v, ratio, corr, f_band = _signal_statistics(sig, base)
    findings = []
    if ratio > DEFLECTION_RATIO_MAX:
        findings.append(
            f"alpha moves like a rotation, not a deflection: below {f_band:.2g} Hz (a quarter "
            f"of the base link frequency) its rms is {ratio:.3g} x theta's, a link's deflection "
            f"stays below {DEFLECTION_RATIO_MAX:g} x there: the theta and alpha columns are "
            "swapped, or the gauge channel is not the strain gauge; check encoder_channel / "
            f"gauge_channel {_WIRING}"
        )
    findings += _hub_findings(cos_v, corr)
    if ratio <= DEFLECTION_RATIO_MAX and cos_v >= SIGN_MARGIN and corr >= SIGN_MARGIN:
        findings.append(
            f"alpha rises with the hub's acceleration (correlation {corr:+.2f}; the link lags "
            "it, which gives alpha < 0 while theta'' > 0): the gauge sign is reversed; check "
            f"gauge_sign / the gauge wiring {_WIRING}"
        )
    elif ratio <= DEFLECTION_RATIO_MAX and abs(corr) < SIGN_MARGIN:
        findings.append(
            f"alpha does not follow the hub's acceleration (correlation {corr:+.2f}, a link "
            f"deflection gives < -{SIGN_MARGIN:g}): the alpha column is not the strain gauge; "
            f"check gauge_channel {_WIRING}"
        )
    return findings


def _signal_statistics(
    sig: _Signals, base: FlexibleLinkParams
) -> tuple[float, float, float, float]:
    """The statistics of :func:`_signal_findings`: (cosine of theta with the nominal hub
    angle, rms alpha / theta below ``f_band``, correlation of alpha with theta'' there,
    ``f_band`` [Hz], a quarter of the base link frequency)."""
    theta_rest = sig.theta - sig.theta[0]
    if not np.any(sig.volts) or not np.any(theta_rest):
        raise ConfigError(_STILL_LOG)
    cos_v = _cosine(theta_rest, _nominal_hub_angle(sig, base))
    f_band = math.sqrt(base.K_st / base.J_link) / (2 * math.pi) / 4
    alpha_lf = _smooth_derivatives(sig.alpha - np.median(sig.alpha), sig.dt, f_band)[0]
    theta_lf, _, theta_acc = _smooth_derivatives(theta_rest, sig.dt, f_band)
    ratio = float(np.sqrt(np.mean(alpha_lf**2) / np.mean(theta_lf**2)))
    corr = float(np.corrcoef(alpha_lf, theta_acc)[0, 1]) if np.any(alpha_lf) else 0.0
    return cos_v, ratio, corr, f_band


def _hub_findings(cos_v: float, corr: float) -> list[str]:
    """The findings about theta against V of :func:`_signal_findings`."""
    findings = []
    alpha_with_theta = corr <= -SIGN_MARGIN
    if cos_v <= -SIGN_MARGIN:
        if alpha_with_theta:
            findings.append(
                f"theta moves negative while V_applied > 0 (cosine {cos_v:+.2f} with the "
                "nominal model's response) and alpha agrees with theta: the motor's polarity "
                "is reversed (the motor leads or the amplifier), or both encoder_sign and "
                f"gauge_sign are; check the motor wiring and the signs {_WIRING}"
            )
        else:
            findings.append(
                f"theta moves negative while V_applied > 0 (cosine {cos_v:+.2f} with the "
                "nominal model's response): the encoder sign is reversed; check encoder_sign "
                f"/ the encoder wiring {_WIRING}"
            )
    elif cos_v < SIGN_MARGIN:
        findings.append(
            f"theta does not follow V_applied (cosine {cos_v:+.2f} with the nominal model's "
            f"response, a hub angle gives > {SIGN_MARGIN:g}): the theta column is not the hub "
            f"angle, or the log does not move the hub; check encoder_channel {_WIRING}"
        )
    return findings
