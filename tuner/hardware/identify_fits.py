"""The least-squares fits of :mod:`tuner.hardware.identify` (methods 1 and 3 there): the
link equation with the measured hub angle as input, then the hub equation with the link's
first-mode deflection as input, both output-error fits of an RK4 model in CasADi with a
block covariance of the residuals.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np
import scipy.optimize

from plant.errors import ConfigError, SolverError
from plant.parameters import FlexibleLinkParams
from tuner.hardware.identify_signals import (
    _REST_PREFIX_S,
    _STILL_LOG,
    _fit_rows,
    _lowpass,
    _Signals,
    _smooth_derivatives,
)

BOUND_MARGIN = 0.01
"""A fitted parameter within this relative distance of a non-zero bound is at the bound
(within 1e-6 of a zero bound, in the fit's scaled units of order 1)."""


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


def _rk4_simulator(
    name: str,
    rhs: Callable[[ca.MX, tuple[ca.MX, ...]], ca.MX],
    u: ca.MX,
    prm: ca.MX,
    inputs: tuple[tuple[ca.MX, ...], tuple[ca.MX, ...], tuple[ca.MX, ...]],
    dt: float,
    n: int,
) -> ca.Function:
    """``n`` RK4 steps over ``dt`` of the two-state model s' = rhs(s, v), mapped:
    ``sim(s0, U[.. x n], PRM[.. x n]) -> S[2 x n]``; ``inputs`` are v at the start, the
    midpoint and the end of a step, as expressions of the step's input column ``u`` (and the
    parameters ``prm``)."""
    s = ca.MX.sym("s", 2)
    v0, vm, v1 = inputs
    k1 = rhs(s, v0)
    k2 = rhs(s + dt / 2 * k1, vm)
    k3 = rhs(s + dt / 2 * k2, vm)
    k4 = rhs(s + dt * k3, v1)
    step = ca.Function(f"{name}_rk4", [s, u, prm], [s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    return step.mapaccum(f"{name}_sim", n)


def _hub_simulator(dt: float, n: int, J_tot: float) -> ca.Function:
    """The integrated hub equation of :func:`_hub_lsq` (states w, q); input columns
    [V_k, alpha_k, alpha_k+1, sgn_k, sgn_k+1], parameters [beta, D_eq, m_c, F_c]. The
    voltage is held over the step, alpha and the friction sign linear across it."""
    u = ca.MX.sym("u", 5)
    prm = ca.MX.sym("prm", 4)

    def f(state: ca.MX, v: tuple[ca.MX, ...]) -> ca.MX:
        a, sgn = v
        theta = (state[0] - prm[2] * a) / J_tot
        return ca.vertcat(state[1] - prm[1] * theta, prm[0] * u[0] - prm[3] * sgn)

    mid = (0.5 * (u[1] + u[2]), 0.5 * (u[3] + u[4]))
    return _rk4_simulator("hub", f, u, prm, ((u[1], u[3]), mid, (u[2], u[4])), dt, n)


def _link_simulator(dt: float, n: int) -> ca.Function:
    """RK4 of y'' = -c (y' - g th') - w2 (y - g th) (:func:`_link_lsq`); input columns
    [theta_k, theta_k+1, theta'_k, theta'_k+1], linear in time across the step (their
    midpoint value is the average); parameters [w2, c, g]."""
    u = ca.MX.sym("u", 4)
    prm = ca.MX.sym("prm", 3)
    w2, c, g = prm[0], prm[1], prm[2]

    def f(state: ca.MX, v: tuple[ca.MX, ...]) -> ca.MX:
        th, thd = v
        a = state[0] - g * th
        ad = state[1] - g * thd
        return ca.vertcat(state[1], -c * ad - w2 * a)

    mid = (0.5 * (u[0] + u[1]), 0.5 * (u[2] + u[3]))
    return _rk4_simulator("link", f, u, prm, ((u[0], u[2]), mid, (u[1], u[3])), dt, n)


def _link_mode1(
    sig: _Signals, sim: ca.Function, prm_hat: list[float], z4: float, z5: float
) -> np.ndarray:
    """The hub fit's input: the fitted link model's first-mode deflection, driven by the hub
    angle filtered at _MODE1_HZ only (the fit's 10 Hz filter takes a few % off the link mode;
    the hub fit's theta and V are not filtered); ``z4``, ``z5`` the fit's scaled y0, y0'."""
    n = sig.t.size - 1
    theta_h, th1_h, _ = _smooth_derivatives(sig.theta, sig.dt, _MODE1_HZ)
    U_h = np.vstack([theta_h[:-1], theta_h[1:], th1_h[:-1], th1_h[1:]])
    S_h = np.array(sim([1e-2 * z4, 1e-1 * z5], U_h, np.tile(prm_hat, (n, 1)).T))
    return np.concatenate([[1e-2 * z4], S_h[0]]) - prm_hat[2] * theta_h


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
    sim = _hub_simulator(dt, n, J_tot)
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
    sim = _link_simulator(dt, n)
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
    w2_hat, c_hat = W * zs[0], C * zs[1]
    alpha_mode1 = _link_mode1(sig, sim, [w2_hat, c_hat, zs[2]], zs[4], zs[5])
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
