"""Identify the link stiffness / damping and the hub's motor constant / friction from a rig log.

The design model (eqs. 28-33) splits into a link equation and a hub equation. With link
damping c added (the design model has none, the rig does):

    link (32):  J_link (alpha'' + g theta'') + c alpha' + K_st alpha = 0
    hub (33):   J_tot theta'' + m_c alpha'' + D_eq theta' + F_c sgn(theta') = beta V

(J_tot = J_hub + J_link). The design model has g = 1 and m_c = J_link; both are left free
because a distributed link couples differently: its first cantilever mode has
g = 4 / (beta_1 L)^2 = 1.138 and m_c = 3 / (beta_1 L)^2 J_link = 0.853 J_link (see
docs/high_fidelity.md). Forcing the design values would bias K_st and beta.

Three estimates, all from one log (``cltune rig`` writes it; any step log works, the
``pulse`` experiment is designed for it):

1. **Link, least squares in CasADi** (the value written by default). The measured hub angle
   theta(t) is the input of the link equation, so the link is identified without any model of
   the hub: an output-error fit of alpha over the whole log. The state y = alpha + g theta
   obeys y'' = -(c/J_link) (y' - g theta') - (K_st/J_link) (y - g theta), integrated with RK4
   on the log's grid (theta' from a zero-phase filtered derivative of the encoder), and
   a trust-region least squares minimises sum (alpha_model + offset + kappa theta'' -
   alpha_measured)^2 over omega^2 = K_st / J_link, 2 zeta omega = c / J_link, g, the gauge
   offset, the feedthrough kappa and the initial state. A linear regression on zero-phase
   filtered derivatives gives the starting point. kappa theta'' is the quasi-static response
   of the higher link modes as the gauge reads it: below their frequencies (21 Hz and up)
   mode i follows -(g_i / omega_i^2) theta'', and a root-strain gauge weights modes 2 and 3
   by -6.3 and +17.5 (:func:`plant.assumed_modes.gauge_weights`), so without kappa the fit
   takes that part as the first mode's (g 1.110 for 1.138). K_st = J_link omega^2 is the
   hub-clamped stiffness, as Quanser defines K_stiff.
2. **Link, free-oscillation log decrement** (``pulse`` logs: the 0 V segments). The
   extrema of alpha give the decay rate sigma and damped frequency omega_d of the free-hub
   mode; that mode involves the hub (braked by the motor's back-EMF, D_eq), so it is
   converted to (K_st, zeta_link) by solving for the link rigidity EI and modal damping of
   the assumed-modes plant (N = 3, hub free, 0 V, D_eq from step 3) whose first flexible
   pole is sigma + j omega_d, then K_st from EI by the frequency match
   (:meth:`plant.assumed_modes.AssumedModesParams.from_design`).
3. **Hub, output-error least squares** of the hub equation (:func:`_hub_lsq`): beta, D_eq,
   m_c and a Coulomb term F_c, with V and the first mode's deflection of the fitted link model
   (1, driven by the hub angle) as inputs, not the gauge reading: the gauge also reads the
   higher modes, strongly at the root, which the hub does not feel so (with the reading
   itself, K_t was +2.1 % and B_eq -0.0014 on Table 1). With K_t = K_m = k (one DC-motor
   constant in SI) beta = eta_m eta_g K_g k / R_m gives k, and B_eq = D_eq - beta K_g k
   (the back-EMF part of D_eq is beta K_g k). eta_m, eta_g, K_g, R_m, J_hub, m_link and
   L_link are taken from the base parameters (the log header's nominal ones unless
   ``--params`` is given): beta and D_eq are identified as wholes, their split into the
   Table 1 factors is not.

The written parameters are the base ones with K_st (from 1, or 2 on request), K_t = K_m
(from 3) and B_eq (from 3) replaced. See docs/hardware.md for the accuracy.

Each written estimate gets a 95 % confidence interval (:func:`_intervals`) from its fit's
covariance (:func:`_covariance`, residual blocks of :data:`_CI_BLOCK_S`); one wider than its
documented tolerance (:data:`TOLERANCES`) is listed in :attr:`IdentifyResult.uncertain`, and
``cltune identify`` writes the file, warns and exits 9. The interval
covers the noise and what the model leaves out that varies over the log, not a wrong fixed
parameter (J_hub, R_m, ... from the base, which no log can separate from beta).

Nothing is written (:class:`IdentifyRefused`; ``cltune identify`` exits 8) when

* **a sign or channel is wrong** (checked before fitting, :func:`_signal_findings`; never
  overridable): a positive voltage must turn the hub positive, alpha must be a deflection
  (small against theta below the link's frequency) that lags the hub's acceleration;
* **a fit ends at a bound** (:func:`_at_bounds`; never overridable): the bounds lie 20-1000 x
  away from the base values, so a parameter that ends there is not an estimate, the model
  could not explain the log;
* **an estimate is implausible** (:func:`_outliers`): outside :data:`PLAUSIBLE_FACTORS` of
  the base values; ``accept_outliers`` writes it anyway, with a warning.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal
import scipy.stats

from plant._io import atomic_write_json
from plant.assumed_modes import AssumedModesParams, cantilever_roots, numeric_matrices
from plant.errors import CltuneError, ConfigError
from plant.parameters import FlexibleLinkParams
from plant.validation import choice
from tuner.hardware.identify_fits import _at_bounds, _hub_lsq, _link_lsq
from tuner.hardware.identify_signals import (
    _lowpass,
    _signal_findings,
    _Signals,
    _smooth_derivatives,
    _uniform,
)
from tuner.hardware.log import RigLog, read_log

__all__ = [
    "PLAUSIBLE_FACTORS",
    "STIFFNESS_SOURCES",
    "TOLERANCES",
    "IdentifyRefused",
    "IdentifyResult",
    "identify_log",
    "run_identify",
]

STIFFNESS_SOURCES: tuple[str, ...] = ("lsq", "logdec")
"""Which K_st estimate goes into the parameters file."""

PLAUSIBLE_FACTORS: dict[str, float] = {"K_st": 3.0, "K_t": 3.0, "B_eq": 5.0, "coupling": 3.0}
"""An estimate outside [1/f, f] x its base value (Table 1, the log's nominal parameters or
``--params``) is refused unless ``accept_outliers``: K_st, K_t = K_m and B_eq against the
base's; the couplings g and m_c / J_link against the design model's 1 (a uniform link's first
mode has 1.138 and 0.853). 3 x is far beyond the spread of one kind of rig (motor constants
+-10 %, R_m +-20 % with temperature) and small enough to catch a wrong part or unit: the other
gearbox (K_g 14 for 70, 5 x in beta), another link (stiffness goes with the thickness cubed),
a wrong base, or a mistake the sign and channel checks cannot see. B_eq gets 5 x: viscous
friction changes 2-3 x with temperature and lubrication, and its estimate is the small
difference of D_eq and the back-EMF part (5-20 x larger), so it carries the errors of both
(0.0122 for 0.010 with Coulomb friction, 3 x the Table 1 value 0.004)."""

TOLERANCES: dict[str, dict[str, tuple[bool, float]]] = {
    "pulse": {"K_st": (True, 0.01), "K_t": (True, 0.01), "B_eq": (False, 1e-3)},
    "step": {"K_st": (True, 0.03), "K_t": (True, 0.01), "B_eq": (False, 1e-3)},
}
"""The documented tolerance of each written estimate (docs/hardware.md, Accuracy), for a
pulse log (it has free-oscillation segments) and any other log: (relative?, value). An
estimate whose 95 % confidence interval is wider (half-width > tolerance) is written with a
warning, and ``cltune identify`` exits 9."""

B_EQ_FLOOR = 1e-5
"""Smallest B_eq written [N m s / rad] (FlexibleLinkParams needs > 0)."""


class IdentifyRefused(CltuneError):
    """Identification refused: nothing may be written.

    Attributes
    ----------
    findings : list of str
        One line per finding (a sign or channel mistake, a fit at a bound, an outlier).
    overridable : bool
        True when every finding is an outlier (``accept_outliers`` would write them).
    """

    def __init__(self, path: Path, findings: list[str], *, overridable: bool) -> None:
        self.path = path
        self.findings = list(findings)
        self.overridable = overridable
        super().__init__("\n".join(self.lines()))

    def advice(self) -> str:
        """The final line: what to check, and what ``--accept-outliers`` does here."""
        if self.overridable:
            return (
                f"{self.path}: nothing written; if the rig really differs this much from the "
                "base parameters, give the right ones with --params, or --accept-outliers "
                "writes the estimates anyway"
            )
        return (
            f"{self.path}: nothing written; check the signs and channels (docs/hardware.md "
            "section 1) and that the log moves hub and link (`cltune rig --experiment pulse`); "
            "--accept-outliers does not override a sign or channel mistake or a fit at a bound"
        )

    def lines(self) -> list[str]:
        """The findings, then :meth:`advice`."""
        return [*self.findings, self.advice()]


@dataclass
class IdentifyResult:
    """Estimates from one log.

    Attributes
    ----------
    params : FlexibleLinkParams
        Base parameters with K_st, K_t = K_m and B_eq replaced by the estimates.
    base : FlexibleLinkParams
        What the fixed parameters were taken from.
    link_lsq : dict
        omega_rad_s, zeta, coupling_g, K_st, gauge_offset_deg, rms_residual_deg,
        solver status and iterations.
    link_logdec : dict or None
        omega_d_rad_s, sigma_1_s, zeta_free_mode, extrema, segments, K_st, zeta_link; None
        without free-oscillation segments.
    hub : dict
        beta, D_eq, coupling_m_c, coulomb_Nm, K_t, B_eq, rms_residual (each fit's dict also
        holds ``at_bound``, the parameters that ended at a bound; empty for the fits written).
    stiffness_source : str
        ``"lsq"`` or ``"logdec"``.
    intervals : dict
        Per written estimate (K_st of the least squares, K_t = K_m, B_eq): the estimate, the
        half-width of its 95 % confidence interval, the tolerance (:data:`TOLERANCES`).
    uncertain : list of str
        One line per estimate whose interval is wider than its tolerance (empty: all within).
    warnings : list of str
    """

    params: FlexibleLinkParams
    base: FlexibleLinkParams
    link_lsq: dict[str, Any]
    link_logdec: dict[str, Any] | None
    hub: dict[str, Any]
    stiffness_source: str
    intervals: dict[str, dict[str, Any]] = field(default_factory=dict)
    uncertain: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (for the JSON report)."""
        return {
            "parameters": self.params.to_dict(),
            "base_parameters": self.base.to_dict(),
            "stiffness_source": self.stiffness_source,
            "link_lsq": self.link_lsq,
            "link_logdec": self.link_logdec,
            "hub": self.hub,
            "confidence_95": self.intervals,
            "uncertain": self.uncertain,
            "warnings": self.warnings,
        }

    def report(self) -> str:
        """A short text report."""
        L, H, b = self.link_lsq, self.hub, self.base
        lines = [
            "link, CasADi least squares (hub angle as input): "
            f"K_st = {L['K_st']:.4g} N m/rad (omega {L['omega_rad_s']:.4g} rad/s), "
            f"zeta = {L['zeta']:.4g}, g = {L['coupling_g']:.4g}, "
            f"rms residual {L['rms_residual_deg']:.3g} deg",
        ]
        D = self.link_logdec
        if D is not None:
            lines.append(
                f"link, log decrement ({D['extrema']} extrema in {D['segments']} free segment(s)): "
                f"free-hub mode {D['sigma_1_s']:.4g} +- {D['omega_d_rad_s']:.4g}j 1/s "
                f"(zeta {D['zeta_free_mode']:.3g}) -> K_st = {D['K_st']:.4g} N m/rad, "
                f"zeta_link = {D['zeta_link']:.3g}"
            )
        else:
            lines.append(
                "link, log decrement: no free-oscillation segment (use --experiment pulse)"
            )
        lines.append(
            f"hub, least squares: beta = {H['beta']:.4g} N m/V, D_eq = {H['D_eq']:.4g} N m s/rad, "
            f"m_c = {H['coupling_m_c']:.4g} kg m^2, F_c = {H['coulomb_Nm']:.3g} N m "
            f"-> K_t = K_m = {H['K_t']:.4g}, B_eq = {H['B_eq']:.3g}"
        )
        lines.append(
            f"written (K_st from {self.stiffness_source}): K_st {self.params.K_st:.4g} "
            f"(base {b.K_st:.4g}), K_t = K_m {self.params.K_t:.4g} (base {b.K_t:.4g}), "
            f"B_eq {self.params.B_eq:.3g} (base {b.B_eq:.3g})"
        )
        lines += [
            f"95 % confidence: {name} {c['estimate']:.4g} +- {c['ci95_half_width']:.2g}"
            f"{c['unit']} (tolerance +- {c['tolerance_rule']})"
            for name, c in self.intervals.items()
        ]
        lines += [f"warning: {w}" for w in self.warnings + self.uncertain]
        return "\n".join(lines)


def _motor_constants(hub: dict[str, Any], base: FlexibleLinkParams) -> tuple[float, float]:
    """(K_t = K_m, B_eq) from beta and D_eq with eta_m, eta_g, K_g, R_m from ``base``."""
    c1 = base.eta_m * base.eta_g * base.K_g / base.R_m
    k = hub["beta"] / c1
    B_eq = hub["D_eq"] - hub["beta"] * base.K_g * k
    return k, B_eq


def _motor_constant_std(hub: dict[str, Any], base: FlexibleLinkParams) -> tuple[float, float]:
    """Standard deviations of (K_t = K_m, B_eq) from the hub fit's covariance of (beta, D_eq)
    (first order: K_t = beta / c1, B_eq = D_eq - K_g beta^2 / c1)."""
    c1 = base.eta_m * base.eta_g * base.K_g / base.R_m
    cov = np.asarray(hub["cov_beta_D_eq"])
    grad = np.array([-2.0 * base.K_g * hub["beta"] / c1, 1.0])
    return math.sqrt(max(cov[0, 0], 0.0)) / c1, math.sqrt(max(float(grad @ cov @ grad), 0.0))


def _intervals(
    link: dict[str, Any], hub: dict[str, Any], base: FlexibleLinkParams, kind: str
) -> dict[str, dict[str, Any]]:
    """95 % confidence interval and tolerance of each written estimate (K_st from the least
    squares, K_t = K_m, B_eq): half-width = t(0.975, blocks - 1) x standard deviation."""
    k_std, b_std = _motor_constant_std(hub, base)
    rows = (
        ("K_st", link["K_st"], link["K_st_std"], link["solver"]["ci_blocks"], " N m/rad"),
        ("K_t = K_m", hub["K_t"], k_std, hub["solver"]["ci_blocks"], " N m/A"),
        ("B_eq", hub["B_eq"], b_std, hub["solver"]["ci_blocks"], " N m s/rad"),
    )
    out = {}
    for name, est, std, blocks, unit in rows:
        rel, tol = TOLERANCES[kind][name.split()[0]]
        half = float(scipy.stats.t.ppf(0.975, blocks - 1)) * std
        out[name] = {
            "estimate": est,
            "ci95_half_width": half,
            "tolerance": tol * abs(est) if rel else tol,
            "tolerance_rule": f"{100 * tol:g} %" if rel else f"{tol:g}{unit}",
            "unit": unit,
        }
    return out


def _uncertain(intervals: dict[str, dict[str, Any]]) -> list[str]:
    """One line per estimate whose 95 % interval is wider than its tolerance."""
    return [
        f"{name} = {c['estimate']:.4g}{c['unit']} +- {c['ci95_half_width']:.2g} (95 % "
        f"confidence) is less certain than its tolerance +- {c['tolerance_rule']} "
        f"({c['tolerance']:.2g}): record a longer log or larger pulses (--duration, "
        "--pulse-volts), and check the log"
        for name, c in intervals.items()
        if c["ci95_half_width"] > c["tolerance"]
    ]


# --------------------------------------------------------------------------- link (log dec)
def _extrema(t: np.ndarray, x: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Alternating local extrema of ``x`` above ``floor`` in magnitude (parabolic refinement)."""
    d = np.diff(x)
    idx = np.flatnonzero(d[:-1] * d[1:] < 0) + 1
    times, values = [], []
    for i in idx:
        if abs(x[i]) < floor or i == 0 or i == x.size - 1:
            continue
        y0, y1, y2 = x[i - 1], x[i], x[i + 1]
        den = y0 - 2 * y1 + y2
        delta = 0.5 * (y0 - y2) / den if den != 0 else 0.0
        delta = float(np.clip(delta, -1, 1))
        times.append(t[i] + delta * (t[1] - t[0]))
        values.append(y1 - 0.25 * (y0 - y2) * delta)
    times_a, values_a = np.array(times), np.array(values)
    # Keep only sign-alternating extrema (drop ripples of higher modes on the same lobe).
    keep = []
    for k in range(values_a.size):
        if keep and np.sign(values_a[k]) == np.sign(values_a[keep[-1]]):
            if abs(values_a[k]) > abs(values_a[keep[-1]]):
                keep[-1] = k
            continue
        keep.append(k)
    return times_a[keep], values_a[keep]


def _free_mode(sig: _Signals) -> dict[str, Any] | None:
    """Decay rate and damped frequency of alpha's free oscillation in the 0 V segments."""
    mask = sig.phase == "free"
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    alpha_s = _lowpass(sig.alpha, sig.dt)
    lsb = max(float(np.median(np.abs(np.diff(np.unique(np.round(sig.alpha, 12)))))), 1e-6)
    half_periods, slopes, weights, count, used = [], [], [], 0, 0
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        seg_t, seg_x = sig.t[a:b], alpha_s[a:b]
        if seg_t.size < 50:
            continue
        # Remove the slow (non-oscillatory) part: the segment's final value.
        seg_x = seg_x - np.median(seg_x[-max(10, seg_x.size // 5) :])
        peak = float(np.max(np.abs(seg_x)))
        floor = max(0.03 * peak, 20 * lsb)
        te, xe = _extrema(seg_t, seg_x, floor)
        if te.size < 3:
            continue
        half_periods.extend(np.diff(te).tolist())
        fit = np.polyfit(te - te[0], np.log(np.abs(xe)), 1)
        slopes.append(fit[0])
        weights.append(te.size)
        count += te.size
        used += 1
    if not used:
        return None
    hp = float(np.median(half_periods))
    omega_d = math.pi / hp
    sigma = float(np.average(slopes, weights=weights))
    return {
        "omega_d_rad_s": omega_d,
        "sigma_1_s": sigma,
        "zeta_free_mode": -sigma / math.hypot(sigma, omega_d),
        "extrema": count,
        "segments": used,
    }


def _am_first_pole(base: FlexibleLinkParams, D_eq: float, EI: float, zeta: float) -> complex:
    """First flexible pole (upper half plane) of the 3-mode plant at 0 V with the given D_eq."""
    rho = base.m_link / base.L_link
    am = AssumedModesParams(design=base, EI=EI, rho=rho, n_modes=3, modal_damping=zeta)
    m = numeric_matrices(am)
    M, K, C = m["M"], m["K"], m["C"].copy()
    # C includes the design D_eq on theta; replace it by the identified one.
    C[-1, -1] = D_eq
    n = M.shape[0]
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ C]])
    ev = scipy.linalg.eigvals(A)
    osc = ev[ev.imag > 1e-6]
    return complex(osc[np.argmin(np.abs(osc))])


def _k_st_from_EI(base: FlexibleLinkParams, EI: float) -> float:
    """Inverse of the frequency match: K_st = EI (beta_1 L)^4 J_link / (rho L^4)."""
    b1 = cantilever_roots(1)[0]
    rho = base.m_link / base.L_link
    return EI * b1**4 * base.J_link / (rho * base.L_link**4)


def _link_logdec(free: dict[str, Any], base: FlexibleLinkParams, D_eq: float) -> dict[str, Any]:
    """(K_st, zeta_link) whose assumed-modes free-hub pole matches the log decrement."""
    target = complex(free["sigma_1_s"], free["omega_d_rad_s"])
    EI0 = AssumedModesParams.from_design(base).EI

    def residual(v: np.ndarray) -> np.ndarray:
        p = _am_first_pole(base, D_eq, EI0 * math.exp(v[0]), max(v[1], 0.0))
        return np.array([(p.real - target.real), (p.imag - target.imag)]) / abs(target)

    lbx, ubx = [-3.0, 0.0], [3.0, 0.5]
    sol = scipy.optimize.least_squares(residual, x0=[0.0, 0.01], bounds=(lbx, ubx))
    EI = EI0 * math.exp(sol.x[0])
    return {
        **free,
        "at_bound": _at_bounds("log decrement", ("ln(EI / base)", "zeta_link"), sol.x, lbx, ubx),
        "K_st": _k_st_from_EI(base, EI),
        "zeta_link": float(sol.x[1]),
        "EI_Nm2": EI,
        "match_residual": float(np.max(np.abs(sol.fun))),
        "D_eq_used": D_eq,
    }


# --------------------------------------------------------------------------- plausibility
def _outliers(
    K_st: float, hub: dict[str, Any], link: dict[str, Any], base: FlexibleLinkParams
) -> list[str]:
    """One line per estimate outside :data:`PLAUSIBLE_FACTORS` of its base value."""
    checks = (
        ("K_st", K_st, base.K_st, " N m/rad", PLAUSIBLE_FACTORS["K_st"]),
        ("K_t = K_m", hub["K_t"], base.K_t, " N m/A", PLAUSIBLE_FACTORS["K_t"]),
        ("B_eq", hub["B_eq"], base.B_eq, " N m s/rad", PLAUSIBLE_FACTORS["B_eq"]),
        ("link coupling g", link["coupling_g"], 1.0, "", PLAUSIBLE_FACTORS["coupling"]),
        (
            "hub coupling m_c / J_link",
            hub["coupling_ratio"],
            1.0,
            "",
            PLAUSIBLE_FACTORS["coupling"],
        ),
    )
    return [
        f"{name} = {est:.4g}{unit} is outside {nom / F:.4g} to {nom * F:.4g} (nominal {nom:.4g}, "
        f"x 1/{F:g} to {F:g})"
        for name, est, nom, unit, F in checks
        if not nom / F <= est <= nom * F
    ]


# --------------------------------------------------------------------------- entry points
def identify_log(
    rlog: RigLog,
    *,
    base: FlexibleLinkParams | None = None,
    stiffness_source: str = "lsq",
    accept_outliers: bool = False,
) -> IdentifyResult:
    """Identify K_st, link damping, K_t = K_m and B_eq from a rig log.

    Parameters
    ----------
    rlog : RigLog
        From :func:`tuner.hardware.log.read_log`.
    base : FlexibleLinkParams, optional
        Fixed parameters and the nominal values of the plausibility check (default: the log
        header's nominal parameters).
    stiffness_source : {"lsq", "logdec"}
        Which K_st estimate to write.
    accept_outliers : bool
        Return estimates outside :data:`PLAUSIBLE_FACTORS` of the base values (with a
        warning each) instead of refusing them.

    Raises
    ------
    ConfigError
        Unknown ``stiffness_source``; too short or flat a log; ``logdec`` requested for a log
        without free-oscillation segments.
    IdentifyRefused
        A sign or channel mistake (:func:`_signal_findings`, found before fitting), a fit
        that ended at a bound, or (unless ``accept_outliers``) an implausible estimate.
    SolverError
        The CasADi fit did not converge.
    """
    choice("stiffness_source", stiffness_source, STIFFNESS_SOURCES)
    base = _log_base(rlog) if base is None else base
    sig = _uniform(rlog)
    mistakes = _signal_findings(sig, base)
    if mistakes:
        raise IdentifyRefused(rlog.path, mistakes, overridable=False)
    warnings: list[str] = [rlog.truncation_note] if rlog.truncated else []
    _, th1, _ = _smooth_derivatives(sig.theta, sig.dt)
    alpha_mode1, link = _link_lsq(sig, th1, base)
    hub = _hub_lsq(sig, base, alpha_mode1)
    k, B_eq = _motor_constants(hub, base)
    hub |= {"K_t": k, "B_eq": B_eq}
    if B_eq <= 0:
        warnings.append(
            f"B_eq estimate {B_eq:.3g} N m s/rad is <= 0 (viscous friction below what the log "
            f"resolves against the back-EMF); writing {B_EQ_FLOOR:g}"
        )
    logdec = _logdec_estimate(rlog, sig, base, hub["D_eq"], stiffness_source)
    stiffness = logdec if logdec is not None and stiffness_source == "logdec" else link
    warnings += _checked_estimates(rlog, stiffness, link, logdec, hub, base, accept_outliers)
    params = dataclasses.replace(
        base, K_st=stiffness["K_st"], K_t=k, K_m=k, B_eq=max(B_eq, B_EQ_FLOOR)
    )
    intervals = _intervals(link, hub, base, "pulse" if np.any(sig.phase == "free") else "step")
    return IdentifyResult(
        params=params,
        base=base,
        link_lsq=link,
        link_logdec=logdec,
        hub=hub,
        stiffness_source=stiffness_source,
        intervals=intervals,
        uncertain=_uncertain(intervals),
        warnings=warnings,
    )


def _log_base(rlog: RigLog) -> FlexibleLinkParams:
    """The log header's nominal parameters (:func:`identify_log`'s default ``base``)."""
    try:
        return FlexibleLinkParams.from_mapping(
            rlog.header.get("nominal_parameters", {}), where=f"{rlog.path} nominal_parameters"
        )
    except ConfigError as exc:
        raise ConfigError(f"{rlog.path}: {exc}") from None


def _checked_estimates(
    rlog: RigLog,
    stiffness: dict[str, Any],
    link: dict[str, Any],
    logdec: dict[str, Any] | None,
    hub: dict[str, Any],
    base: FlexibleLinkParams,
    accept_outliers: bool,
) -> list[str]:
    """Refuse (:class:`IdentifyRefused`) a fit that ended at a bound or, unless
    ``accept_outliers``, an implausible estimate; else the warnings about them and about
    the written ``stiffness`` estimate."""
    warnings: list[str] = []
    pinned = hub["at_bound"] + link["at_bound"]
    if logdec is not None and stiffness is logdec:
        pinned += logdec["at_bound"]
    elif logdec is not None:
        warnings += [f"{p} (its K_st is not the one written)" for p in logdec["at_bound"]]
    outliers = _outliers(stiffness["K_st"], hub, link, base)
    if pinned or (outliers and not accept_outliers):
        raise IdentifyRefused(rlog.path, pinned + outliers, overridable=not pinned)
    warnings += [f"{o}; accepted (--accept-outliers), written anyway" for o in outliers]
    if logdec is not None and abs(logdec["K_st"] / link["K_st"] - 1) > 0.1:
        warnings.append(
            f"the two K_st estimates differ by {100 * (logdec['K_st'] / link['K_st'] - 1):+.1f} %"
            " (log decrement vs least squares); check the log"
        )
    if stiffness is logdec:
        warnings.append(
            "K_st written from the log decrement, which has no confidence interval (the one "
            "shown is the least squares')"
        )
    return warnings


def _logdec_estimate(
    rlog: RigLog, sig: _Signals, base: FlexibleLinkParams, D_eq: float, stiffness_source: str
) -> dict[str, Any] | None:
    """The log-decrement estimate of the link (method 2), None for a log without
    free-oscillation segments (refused when ``stiffness_source`` is ``"logdec"``)."""
    free = _free_mode(sig)
    logdec = _link_logdec(free, base, D_eq) if free is not None else None
    if stiffness_source == "logdec" and logdec is None:
        raise ConfigError(
            f"{rlog.path}: stiffness_source logdec needs free-oscillation segments; this log "
            "has none (record one with `cltune rig --experiment pulse`)"
        )
    return logdec


def run_identify(
    log_path: str | Path,
    out: str | Path | None = None,
    *,
    params_file: str | Path | None = None,
    stiffness_source: str = "lsq",
    accept_outliers: bool = False,
) -> tuple[IdentifyResult, Path, Path]:
    """Identify from ``log_path``; write the parameters TOML and a JSON report beside it.

    Nothing is written when :func:`identify_log` raises (:class:`IdentifyRefused` among
    others).

    Returns
    -------
    result, toml_path, json_path
        ``out`` defaults to ``params.toml`` in the log's folder; the report is
        ``<out stem>.identify.json``.
    """
    log_path = Path(log_path)
    rlog = read_log(log_path)
    base = FlexibleLinkParams.from_toml(params_file) if params_file is not None else None
    out = Path(out) if out is not None else log_path.parent / "params.toml"
    if out.exists() and out.is_dir():
        raise ConfigError(f"out: {out} is a folder; give a file name such as params.toml")
    result = identify_log(
        rlog, base=base, stiffness_source=stiffness_source, accept_outliers=accept_outliers
    )
    toml_path = result.params.to_toml(out)
    json_path = atomic_write_json(
        out.with_name(out.stem + ".identify.json"), {"log": str(log_path), **result.to_dict()}
    )
    return result, toml_path, json_path
