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
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal
import scipy.stats

from plant._io import atomic_write_json
from plant.assumed_modes import AssumedModesParams, cantilever_roots, numeric_matrices
from plant.errors import CltuneError, ConfigError, SolverError
from plant.parameters import FlexibleLinkParams
from plant.validation import choice
from tuner.hardware.identify_signals import (
    _REST_PREFIX_S,
    _STILL_LOG,
    _fit_rows,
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

BOUND_MARGIN = 0.01
"""A fitted parameter within this relative distance of a non-zero bound is at the bound
(within 1e-6 of a zero bound, in the fit's scaled units of order 1)."""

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


_MODE1_HZ = 40.0
"""Cut-off of the low-pass on theta where it drives the link model whose first-mode
deflection is the hub fit's input [Hz]: far above the link mode (3-7 Hz), so that mode keeps
its amplitude, below the encoder's quantisation noise."""

_CI_BLOCK_S = 0.25
"""Length of the blocks of residuals in :func:`_covariance` [s]: longer than the residual's
correlation (the link period, 0.15-0.3 s), short enough for about 20 blocks in a 4 s log."""


def _ci_block(dt: float) -> int:
    return max(1, round(_CI_BLOCK_S / dt))


# --------------------------------------------------------------------------- hub
def _hub_initial(sig: _Signals, base: FlexibleLinkParams) -> tuple[float, float, float]:
    """(beta, D_eq, m_c) by linear regression on filtered derivatives (the starting point).

    Slightly biased on closed-loop logs: the held voltage jumps at every sample, which a
    numerical second derivative of the sampled hub angle cannot follow; the output-error fit
    (:func:`_hub_lsq`) has no such bias.
    """
    dt = sig.dt
    _, th1, th2 = _smooth_derivatives(sig.theta, dt)
    _, _, al2 = _smooth_derivatives(sig.alpha, dt)
    V = _lowpass(sig.volts, dt)
    J_tot = base.J_hub + base.J_link
    X = np.column_stack([V, -th1, -al2])[_fit_rows(sig)]
    y = (J_tot * th2)[_fit_rows(sig)]
    scale = np.linalg.norm(X, axis=0)
    if np.any(scale == 0):
        raise ConfigError(_STILL_LOG)
    coef, *_ = np.linalg.lstsq(X / scale, y, rcond=None)
    beta, D_eq, m_c = (float(v) for v in coef / scale)
    if not (0.2 * base.beta < beta < 5 * base.beta and 0.2 * base.D_eq < D_eq < 5 * base.D_eq):
        beta, D_eq = base.beta, base.D_eq
    if not 0.2 * base.J_link < m_c < 3 * base.J_link:
        m_c = base.J_link
    return beta, D_eq, m_c


def _bidirectional(theta_dot: np.ndarray, threshold: float = 0.2) -> bool:
    """True when the hub turns both ways for >= 5 % of the record (Coulomb identifiable)."""
    return bool(np.mean(theta_dot > threshold) > 0.05 and np.mean(theta_dot < -threshold) > 0.05)


def _covariance(jac: np.ndarray, res: np.ndarray, block: int) -> tuple[np.ndarray, int]:
    """Covariance of a least-squares solution whose residuals are correlated in time.

    The sandwich (JᵀJ)⁻¹ [sum over blocks of (J_bᵀ r_b)(J_bᵀ r_b)ᵀ] (JᵀJ)⁻¹ over contiguous
    blocks of ``block`` samples: the residual of an output-error fit is not white (sensor
    quantisation and what the model leaves out are coloured), and the white-noise formula
    s² (JᵀJ)⁻¹ would give intervals many times too narrow. Returns (covariance, number of
    blocks).
    """
    n = res.size
    nb = max(2, n // block)
    edges = np.linspace(0, n, nb + 1).astype(int)
    scores = np.array([jac[a:b].T @ res[a:b] for a, b in itertools.pairwise(edges)])
    bread = np.linalg.pinv(jac.T @ jac)
    return bread @ (scores.T @ scores) @ bread, nb


def _least_squares(
    name: str, z: ca.MX, resid: ca.MX, z0: np.ndarray, lbx: list, ubx: list, block: int
) -> tuple[np.ndarray, float, dict[str, Any], np.ndarray]:
    """Minimise mean(resid^2) over ``z`` within bounds.

    The residual and its Jacobian (forward-mode AD through the integrator) come from one
    ``casadi.Function``; SciPy's trust-region reflective least squares takes the steps
    (Gauss-Newton with a trust region: a handful of model evaluations, where IPOPT with an
    exact Hessian of the 5000-step integrator was ~0.6 s per iteration).

    Returns (solution, mean squared residual, info, covariance of the solution by
    :func:`_covariance` over blocks of ``block`` samples) or raises SolverError (also when
    the residual is not finite at the starting point: the integrator diverges there).
    """
    r = ca.vec(resid)
    fn = ca.Function(name, [z], [r, ca.jacobian(r, z)])
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def evaluate(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = v.tobytes()
        if key not in cache:
            cache.clear()
            rv, jv = fn(v)
            cache[key] = (np.array(rv).ravel(), np.array(jv))
        return cache[key]

    z0 = np.clip(np.asarray(z0, dtype=float), lbx, ubx)
    if not np.all(np.isfinite(evaluate(z0)[0])):
        raise SolverError(
            f"{name}: the model diverges at the starting point (the base parameters' damping "
            "or stiffness is far from the log's plant); check --params / the log's "
            "nominal_parameters"
        )
    sol = scipy.optimize.least_squares(
        lambda v: evaluate(v)[0],
        z0,
        jac=lambda v: evaluate(v)[1],
        bounds=(lbx, ubx),
        method="trf",
        x_scale="jac",
        xtol=1e-10,
        ftol=1e-12,
        gtol=1e-10,
        max_nfev=200,
    )
    if sol.status <= 0 or not np.all(np.isfinite(sol.x)):
        raise SolverError(
            f"{name}: the least-squares fit did not converge ({sol.message}); the log may not "
            "excite the plant enough (record one with `cltune rig --experiment pulse`)"
        )
    res, jac = evaluate(sol.x)
    cov, blocks = _covariance(jac, res, block)
    info = {"status": sol.message, "evaluations": int(sol.nfev), "ci_blocks": blocks}
    return sol.x, float(np.mean(res**2)), info, cov


def _at_bounds(
    fit: str,
    names: tuple[str, ...],
    z: np.ndarray,
    lbx: list,
    ubx: list,
    zero_is_physical: tuple[str, ...] = (),
) -> list[str]:
    """One line per parameter of ``z`` that ended at a bound (:data:`BOUND_MARGIN`).

    ``zero_is_physical`` names parameters whose bound 0 is a value they may take (no Coulomb
    friction); every other bound lies far outside the plausible values.
    """
    found = []
    for name, v, lo, hi in zip(names, z, lbx, ubx, strict=True):
        for side, b in (("lower", lo), ("upper", hi)):
            if b == 0:
                hit = name not in zero_is_physical and abs(v) <= 1e-6
            else:
                hit = abs(v - b) <= BOUND_MARGIN * abs(b)
            if hit:
                found.append(
                    f"{fit} fit: {name} = {v:.4g} is at its {side} bound {b:g}: the model "
                    "cannot explain the log"
                )
    return found


_HUB_Z = ("beta / base", "D_eq / base", "m_c / J_link", "F_c / 0.01 N m", "w(0)", "q(0)")
"""The hub fit's scaled unknowns (:func:`_hub_lsq`)."""
_LINK_Z = (
    "omega^2 / base",
    "c / (2 omega_base)",
    "g",
    "gauge offset / 1 mrad",
    "y(0)",
    "y'(0)",
    "gauge feedthrough x omega_base^2",
)
"""The link fit's scaled unknowns (:func:`_link_lsq`)."""


def _hub_lsq(sig: _Signals, base: FlexibleLinkParams, alpha_mode1: np.ndarray) -> dict[str, Any]:
    """Output-error fit of the hub equation (method 3): V and alpha in, theta out (CasADi).

    Integrating the hub equation once, with w = J_tot theta + m_c alpha and
    q = J_tot theta' + m_c alpha' + D_eq theta:

        w' = q - D_eq theta,   q' = beta V - F_c s,   theta = (w - m_c alpha) / J_tot,

    where s = tanh(theta' / 0.05) is taken from the data. No derivative of alpha is needed,
    and the held voltage enters exactly as it was applied (constant over each sample), so
    the fit is unbiased for a plant of this form.
    """
    dt = sig.dt
    beta0, D0, mc0 = _hub_initial(dataclasses.replace(sig, alpha=alpha_mode1), base)
    _, th1, _ = _smooth_derivatives(sig.theta, dt)
    alpha_in = alpha_mode1
    both_ways = _bidirectional(th1)
    J_tot = base.J_hub + base.J_link
    first = max(0, round((_REST_PREFIX_S - 0.1) / dt))
    V, al, th = sig.volts[first:], alpha_in[first:], sig.theta[first:]
    sg = np.tanh(th1[first:] / 0.05)
    n = th.size - 1
    s = ca.MX.sym("s", 2)  # w, q
    u = ca.MX.sym("u", 5)  # V_k, alpha_k, alpha_k+1, sgn_k, sgn_k+1
    prm = ca.MX.sym("prm", 4)  # beta, D_eq, m_c, F_c

    def f(state: ca.MX, a: ca.MX, sgn: ca.MX) -> ca.MX:
        theta = (state[0] - prm[2] * a) / J_tot
        return ca.vertcat(state[1] - prm[1] * theta, prm[0] * u[0] - prm[3] * sgn)

    am, sm = 0.5 * (u[1] + u[2]), 0.5 * (u[3] + u[4])
    k1 = f(s, u[1], u[3])
    k2 = f(s + dt / 2 * k1, am, sm)
    k3 = f(s + dt / 2 * k2, am, sm)
    k4 = f(s + dt * k3, u[2], u[4])
    step = ca.Function("hub_rk4", [s, u, prm], [s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    sim = step.mapaccum("hub_sim", n)
    U = np.vstack([V[:-1], al[:-1], al[1:], sg[:-1], sg[1:]])
    # z = [beta/b, D/d, m_c/J_link, F_c/0.01, w0/(J_tot 1e-2), q0/(J_tot 0.1)]
    z = ca.MX.sym("z", 6)
    p_phys = ca.vertcat(base.beta * z[0], base.D_eq * z[1], base.J_link * z[2], 0.01 * z[3])
    s0 = ca.vertcat(J_tot * 1e-2 * z[4], J_tot * 0.1 * z[5])
    S = ca.horzcat(s0, sim(s0, U, ca.repmat(p_phys, 1, n)))
    theta_model = (S[0, :] - p_phys[2] * ca.DM(al).T) / J_tot
    sigma = 1e-3
    resid = (theta_model - ca.DM(th).T) / sigma
    w0 = J_tot * th[0] + mc0 * al[0]
    q0 = J_tot * th1[first] + D0 * th[0]
    z0 = np.array(
        [
            beta0 / base.beta,
            D0 / base.D_eq,
            mc0 / base.J_link,
            0.0,
            w0 / (J_tot * 1e-2),
            q0 / (J_tot * 0.1),
        ]
    )
    lbx = [0.05, 0.02, 0.05, 0.0, -1e5, -1e5]
    ubx = [20.0, 50.0, 5.0, 1e2, 1e5, 1e5]
    zs, fval, info, cov = _least_squares("hub_fit", z, resid, z0, lbx, ubx, _ci_block(dt))
    scale = np.array([base.beta, base.D_eq])
    return {
        "at_bound": _at_bounds("hub", _HUB_Z, zs, lbx, ubx, zero_is_physical=(_HUB_Z[3],)),
        "beta": base.beta * zs[0],
        "D_eq": base.D_eq * zs[1],
        "coupling_m_c": base.J_link * zs[2],
        "coupling_ratio": float(zs[2]),
        "coulomb_Nm": 0.01 * zs[3],
        "cov_beta_D_eq": (scale[:, None] * cov[:2, :2] * scale[None, :]).tolist(),
        "hub_turned_both_ways": both_ways,
        "rms_residual_deg": math.degrees(math.sqrt(fval) * sigma),
        "solver": info,
        "initial_guess": {"beta": beta0, "D_eq": D0, "coupling_m_c": mc0},
    }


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


# --------------------------------------------------------------------------- link (LSQ)
def _link_initial(sig: _Signals, th1: np.ndarray, base: FlexibleLinkParams) -> np.ndarray:
    """[omega^2, 2 zeta omega, g] by linear regression on filtered derivatives."""
    dt = sig.dt
    _, _, th2 = _smooth_derivatives(sig.theta, dt)
    al, al1, al2 = _smooth_derivatives(sig.alpha, dt)
    sl = _fit_rows(sig)
    # al'' = -g th'' - c al' - w2 al
    X = np.column_stack([-th2, -al1, -al])[sl]
    coef, *_ = np.linalg.lstsq(X, al2[sl], rcond=None)
    g, c, w2 = (float(v) for v in coef)
    w2_nom = base.K_st / base.J_link
    if not (0.1 * w2_nom < w2 < 10 * w2_nom) or not 0.2 < g < 5:
        w2, g, c = w2_nom, 1.0, 0.04 * math.sqrt(w2_nom)
    return np.array([w2, max(c, 0.0), g])


def _link_lsq(
    sig: _Signals, th1: np.ndarray, base: FlexibleLinkParams
) -> tuple[np.ndarray, dict[str, Any]]:
    """Output-error fit of the link equation with the measured hub angle as input (CasADi).

    Returns the first mode's deflection of the fitted model (the hub fit's input) and the
    estimates."""
    w2_0, c_0, g_0 = _link_initial(sig, th1, base)
    theta_s, _, th2 = _smooth_derivatives(sig.theta, sig.dt)
    alpha_s = _lowpass(sig.alpha, sig.dt)
    dt = sig.dt
    n = sig.t.size - 1
    # One RK4 step of y'' = -c (y' - g th') - w2 (y - g th) over dt, theta and theta' linear
    # in time across the step (their midpoint value is the average).
    s = ca.MX.sym("s", 2)
    u = ca.MX.sym("u", 4)  # theta_k, theta_k+1, theta'_k, theta'_k+1
    prm = ca.MX.sym("prm", 3)  # w2, c, g
    w2, c, g = prm[0], prm[1], prm[2]

    def f(state: ca.MX, th: ca.MX, thd: ca.MX) -> ca.MX:
        a = state[0] - g * th
        ad = state[1] - g * thd
        return ca.vertcat(state[1], -c * ad - w2 * a)

    thm, thdm = 0.5 * (u[0] + u[1]), 0.5 * (u[2] + u[3])
    k1 = f(s, u[0], u[2])
    k2 = f(s + dt / 2 * k1, thm, thdm)
    k3 = f(s + dt / 2 * k2, thm, thdm)
    k4 = f(s + dt * k3, u[1], u[3])
    s_next = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("link_rk4", [s, u, prm], [s_next])
    sim = step.mapaccum("link_sim", n)
    U = np.vstack([theta_s[:-1], theta_s[1:], th1[:-1], th1[1:]])

    # Decision variables, scaled to O(1): w2 = W z0, c = C z1, g = z2, offset = 1e-3 z3,
    # y0 = 1e-2 z4, y0' = 1e-1 z5, feedthrough kappa = z6 / W.
    W = base.K_st / base.J_link
    C = 2.0 * math.sqrt(W)
    z = ca.MX.sym("z", 7)
    p_phys = ca.vertcat(W * z[0], C * z[1], z[2])
    s0 = ca.vertcat(1e-2 * z[4], 1e-1 * z[5])
    S = sim(s0, U, ca.repmat(p_phys, 1, n))
    Y = ca.horzcat(s0, S)[0, :]
    mode1 = Y - z[2] * ca.DM(theta_s).T
    alpha_model = mode1 + 1e-3 * z[3] + z[6] / W * ca.DM(th2).T
    sigma = 1e-3  # rad, of the order of the gauge resolution: objective ~ number of samples
    resid = (alpha_model - ca.DM(alpha_s).T) / sigma
    alpha0 = float(alpha_s[0])
    z0 = np.array(
        [
            w2_0 / W,
            c_0 / C,
            g_0,
            0.0,
            (alpha0 + g_0 * theta_s[0]) / 1e-2,
            (g_0 * th1[0]) / 1e-1,
            0.0,
        ]
    )
    lbx = [1e-3, 0.0, 0.05, -1e3, -1e4, -1e4, -1e2]
    ubx = [1e3, 1e2, 20.0, 1e3, 1e4, 1e4, 1e2]
    zs, fval, info, cov = _least_squares("link_fit", z, resid, z0, lbx, ubx, _ci_block(dt))
    # The hub fit's input: the fitted model's first-mode deflection, driven by the hub angle
    # filtered at _MODE1_HZ only (the fit's 10 Hz filter takes a few % off the link mode;
    # the hub fit's theta and V are not filtered).
    theta_h, th1_h, _ = _smooth_derivatives(sig.theta, dt, _MODE1_HZ)
    U_h = np.vstack([theta_h[:-1], theta_h[1:], th1_h[:-1], th1_h[1:]])
    prm_hat = [W * zs[0], C * zs[1], zs[2]]
    S_h = np.array(sim([1e-2 * zs[4], 1e-1 * zs[5]], U_h, np.tile(prm_hat, (n, 1)).T))
    alpha_mode1 = np.concatenate([[1e-2 * zs[4]], S_h[0]]) - zs[2] * theta_h
    w2_hat, c_hat = W * zs[0], C * zs[1]
    omega = math.sqrt(w2_hat)
    rms = math.sqrt(fval) * sigma
    return alpha_mode1, {
        "at_bound": _at_bounds("link", _LINK_Z, zs, lbx, ubx),
        "omega_rad_s": omega,
        "zeta": c_hat / (2.0 * omega),
        "coupling_g": float(zs[2]),
        "K_st": base.J_link * w2_hat,
        "K_st_std": base.J_link * W * math.sqrt(max(cov[0, 0], 0.0)),
        "gauge_offset_deg": math.degrees(1e-3 * zs[3]),
        "gauge_feedthrough_s2": float(zs[6] / W),
        "rms_residual_deg": math.degrees(rms),
        "solver": info,
        "initial_guess": {"omega_rad_s": math.sqrt(w2_0), "coupling_g": float(g_0)},
    }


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
    if base is None:
        try:
            base = FlexibleLinkParams.from_mapping(
                rlog.header.get("nominal_parameters", {}), where=f"{rlog.path} nominal_parameters"
            )
        except ConfigError as exc:
            raise ConfigError(f"{rlog.path}: {exc}") from None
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
    free = _free_mode(sig)
    logdec = _link_logdec(free, base, hub["D_eq"]) if free is not None else None
    if stiffness_source == "logdec" and logdec is None:
        raise ConfigError(
            f"{rlog.path}: stiffness_source logdec needs free-oscillation segments; this log "
            "has none (record one with `cltune rig --experiment pulse`)"
        )
    stiffness = logdec if stiffness_source == "logdec" else link
    K_st = stiffness["K_st"]  # type: ignore[index]
    pinned = hub["at_bound"] + link["at_bound"]
    if logdec is not None and stiffness is logdec:
        pinned += logdec["at_bound"]
    elif logdec is not None:
        warnings += [f"{p} (its K_st is not the one written)" for p in logdec["at_bound"]]
    outliers = _outliers(K_st, hub, link, base)
    if pinned or (outliers and not accept_outliers):
        raise IdentifyRefused(rlog.path, pinned + outliers, overridable=not pinned)
    warnings += [f"{o}; accepted (--accept-outliers), written anyway" for o in outliers]
    if logdec is not None and abs(logdec["K_st"] / link["K_st"] - 1) > 0.1:
        warnings.append(
            f"the two K_st estimates differ by {100 * (logdec['K_st'] / link['K_st'] - 1):+.1f} %"
            " (log decrement vs least squares); check the log"
        )
    params = dataclasses.replace(base, K_st=K_st, K_t=k, K_m=k, B_eq=max(B_eq, B_EQ_FLOOR))
    intervals = _intervals(link, hub, base, "pulse" if np.any(sig.phase == "free") else "step")
    if stiffness is logdec:
        warnings.append(
            "K_st written from the log decrement, which has no confidence interval (the one "
            "shown is the least squares')"
        )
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
