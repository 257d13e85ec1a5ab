"""The design-model certificate (:func:`certify`, ``cltune certify --model design``).

The design model is the continuous one-mode model of eqs. (28)-(33) the paper designs on.
It says nothing about the higher link modes or the sampling (docs/results.md, "spillover
caveat").

The scenario set S is the box's 2^d vertices (of its design-model dimensions; the loop
quantities modal damping and gauge gain do not enter eqs. 28-33) plus ``samples``
scrambled-Sobol points (and nothing else). For each p in S the unsaturated error dynamics
are e' = A_cl(p) e with A_cl(p) = A(p) + B(p) K, K the gains file's row (designed on the
nominal plant; (A, B) from :func:`tuner.sim.design_matrices.design_matrices`).

1. **Common quadratic Lyapunov function with decay rate alpha.** P > 0 with
   A_cl(p)^T P + P A_cl(p) <= -2 alpha P for every p in S. The inequality is affine in
   A_cl, so it then holds for every matrix in the convex hull co{A_cl(p) : p in S}:
   |e(t)| <= sqrt(cond P) exp(-alpha t) |e(0)| for any (even time-varying) mixture of
   those matrices. A_cl is *not* affine in the parameters (1/J, K_st/J, ... enter), so the
   box itself is not covered by this argument; a posteriori, ``validation_samples`` fresh
   iid plants of the box are checked against the same P, and the Clopper-Pearson bound on
   the share of plants it does not cover is reported.
   The best alpha is found by the bisection of :func:`~tuner.analysis.certificate.lmi.
   bisect_decay_rate` on the generalised-eigenvalue problem (a DPP parameter, so cvxpy
   compiles the LMIs once).
2. **Eq. (45), the CL-specific check.** The shaped energy E_hat = T_hat + U_hat is
   quadratic in e; its Hessian (39) must be positive definite in every scenario (E_hat is
   the closed loop's Lyapunov candidate of the method). Its smallest eigenvalue is reported.
3. **Region of attraction with the clamp** (Hu & Lin's invariant ellipsoid for a saturated
   linear loop). E(P, 1) = {e : e^T P e <= 1} is contractively invariant for
   e' = A e + B sat(K e) if some row H has |H e| <= V_max on E(P, 1) and both
   A + B K and A + B H satisfy the Lyapunov inequality (then sat(K e) lies in the convex
   hull of K e and H e on E). With Q = P^{-1}, Y = H Q, robustly over S:
   He(A Q + B K Q) <= -2 beta Q, He(A Q + B Y) <= -2 beta Q, [[V_max^2, Y], [Y^T, Q]] >= 0,
   and e0 = theta_d [0, -1, 0, 0] must lie in E: [[eta, d^T], [d, Q]] >= 0 with
   theta_d^2 = 1 / eta maximised. The result is reported as the largest step amplitude
   [deg] from rest whose initial error state lies in the certified ellipsoid.

Numerics
--------
States are scaled (velocities divided by a frequency w, the median closed-loop pole
magnitude, and time multiplied by w) so the LMIs are O(1) even with poles from 0.1 to
150 rad/s. No solver status is taken on trust: every P (and H) the solver returns is
checked afterwards with numpy eigenvalues, and only the checked decay rate / ellipsoid is
reported. A solver failure is reported with cvxpy's status; it never yields a certificate.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
from plant.uncertainty import UncertaintyBox
from plant.validation import finite_array, positive
from tuner.analysis.certificate.checks import decay_rate_of
from tuner.analysis.certificate.lmi import (
    ACCEPT,
    LyapunovLMI,
    bisect_decay_rate,
    raise_on_solver_failure,
    roa_ellipsoid,
)
from tuner.analysis.certificate.options import CertificateOptions, Progress
from tuner.analysis.certificate.report import Certificate, RegionOfAttraction
from tuner.analysis.certificate.scenarios import (
    FreshSet,
    design_dimensions,
    no_fresh_samples,
    scenario_set,
)
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_energy_function
from tuner.sim.design_matrices import design_matrices

__all__ = ["certify"]


def certify(
    K: np.ndarray,
    gains: CLGains,
    box: UncertaintyBox,
    *,
    v_max: float = ACTUATOR_LIMIT_V,
    step: float = math.radians(50.0),
    options: CertificateOptions | None = None,
    nominal: FlexibleLinkParams | None = None,
    progress: Progress = lambda _: None,
) -> Certificate:
    """Certify the gain row ``K`` (of ``gains``) over ``box``; see the module docstring.

    Parameters
    ----------
    K : ndarray, (4,)
        Gain row on e = [alpha, theta_error, alpha_dot, theta_dot].
    gains : CLGains
        The CL gains of ``K`` (for the shaped-energy Hessian).
    box : UncertaintyBox
    v_max : float
        Actuator limit [V].
    step : float
        The experiment's set-point step [rad] (only to say whether the ellipsoid covers it).
    options : CertificateOptions
    nominal : FlexibleLinkParams
        The nominal plant (default ``box.nominal``) for the nominal-only analysis.

    Raises
    ------
    SolverError
        When cvxpy's solver fails (status other than optimal/infeasible) on the first LMI.
    """
    t0 = time.perf_counter()
    opts = options or CertificateOptions()
    opts.require_memory()
    K = finite_array("K", np.ravel(K), shape=(4,))
    v_max = positive("voltage_limit_V", v_max)
    nominal = nominal or box.nominal
    P_rows, tags = scenario_set(box, vertices=opts.vertices, samples=opts.samples, seed=opts.seed)
    n_vert = (2 ** len(design_dimensions(box))) if opts.vertices else 0
    progress(
        f"certify: {P_rows.shape[0]} scenarios ({n_vert} vertices + {opts.samples} samples), "
        f"solver {opts.solver}"
    )
    A, B = design_matrices(P_rows)
    w = _state_scale(np.linalg.eigvals(A + B @ K[None, :]))
    main = _analyse(A, B, K, v_max, step, opts, progress, w)
    raise_on_solver_failure(main["first_status"], opts.solver, "the Lyapunov LMIs")
    hmin = _hessian_min_eigs(gains, P_rows)
    progress(f"certify: decay rate {main['decay_rate']:.4g} /s; ROA {main['roa'].status}")
    nom = _nominal_analysis(K, nominal, v_max, step, opts, w)
    return Certificate(
        certified=main["decay_rate"] > 0 and bool(np.all(hmin > 0)),
        message=_design_message(main, hmin, tags),
        **_analysis_fields(main, tags),
        n_scenarios=len(tags),
        n_vertices=n_vert,
        n_samples=opts.samples,
        tags=tags,
        hessian_min_eig=hmin,
        validation=_design_validation(K, box, main, opts),
        nominal=nom["document"],
        state_scale=w,
        solver=opts.solver,
        time_s=time.perf_counter() - t0,
        scenario_parameters=P_rows,
        K=K,
        v_max=v_max,
        nominal_roa=nom["roa"],
        nominal_parameters=nominal.to_vector()[None, :],
    )


def _analysis_fields(main: dict[str, Any], tags: list[str]) -> dict[str, Any]:
    """The :class:`Certificate` fields of the analysis ``main`` over the scenarios ``tags``."""
    return {
        "decay_rate": main["decay_rate"],
        "eigen_bound": main["bound"],
        "P": main["P"],
        "max_real_part": main["max_re"],
        "unstable": [tags[i] for i in np.flatnonzero(main["max_re"] >= 0)],
        "roa": main["roa"],
        "lmi_log": main["log"],
        "poles": main["poles"],
    }


def _best_decay_rate(
    As: np.ndarray, bound: float, opts: CertificateOptions, progress: Progress
) -> tuple[float, np.ndarray | None, list[dict[str, Any]], str]:
    """The best verified decay rate of the scaled closed loops ``As`` (the bisection from
    1e-4 of the eigenvalue ``bound`` to it; the solver's feasible verdict steers):
    (rate, P, log, first status); (0, None, ...) without a verified rate > 0."""
    lmi = LyapunovLMI(As, opts.solver)
    first = bisect_decay_rate(
        lmi,
        max(bound, 0.0) * 1e-4,  # plain stability (a tiny positive rate keeps the LMI strict)
        bound,
        rtol=opts.rate_rtol,
        steps=opts.max_bisections,
        trust_target=True,
        progress=progress,
        desc="certify: SDP steps",
        unit=" (scaled)",
    )
    if not lmi.best_rate > 0:
        return 0.0, None, lmi.log, first
    return lmi.best_rate, lmi.best_P, lmi.log, first


def _hessian_min_eigs(gains: CLGains, P: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of the shaped-energy Hessian (39) at every parameter row of P."""
    n = P.shape[0]
    H = cl_energy_function().map(n)(
        np.zeros((4, n)), np.tile(gains.to_vector()[:, None], (1, n)), P.T
    )[1]
    H = np.array(ca.DM(H).full()).reshape(4, n, 4).transpose(1, 0, 2)
    return np.linalg.eigvalsh(0.5 * (H + H.transpose(0, 2, 1)))[:, 0]


def _scaled(
    A: np.ndarray, B: np.ndarray, K: np.ndarray, w: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """z = T^{-1} e with T = diag(1, 1, w, w), tau = w t: A_z = T^{-1} A T / w, etc."""
    T = np.diag([1.0, 1.0, w, w])
    Ti = np.diag([1.0, 1.0, 1.0 / w, 1.0 / w])
    return Ti @ A @ T / w, Ti @ B / w, K @ T


def _analyse(
    A: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    v_max: float,
    step: float,
    opts: CertificateOptions,
    progress: Progress,
    w: float,
) -> dict[str, Any]:
    """Decay rate and ellipsoid for one scenario set (scaled internally)."""
    Acl = A + B @ K[None, :]
    ev = np.linalg.eigvals(Acl)
    max_re = ev.real.max(axis=1)
    bound = float(-max_re.max())
    As, Bs, Ks = _scaled(A, B, K, w)
    rate_s, P_s, log, first = _best_decay_rate(As + Bs @ Ks[None, :], bound / w, opts, progress)
    T_inv = np.diag([1.0, 1.0, 1.0 / w, 1.0 / w])
    P = None
    if P_s is not None:
        P = T_inv @ P_s @ T_inv  # V = z^T P_s z = e^T (T^-T P_s T^-1) e
        P = P / np.linalg.eigvalsh(P)[0]
    out: dict[str, Any] = {
        "poles": ev,
        "decay_rate": rate_s * w if P_s is not None else 0.0,
        "P": P,
        "P_scaled": P_s,
        "bound": bound,
        "max_re": max_re,
        "log": [
            {
                "alpha_per_s": e["alpha_scaled"] * w,
                "status": e["status"],
                "verified_per_s": e["verified_scaled"] * w,
            }
            for e in log
        ],
        "first_status": first,
    }
    # the ellipsoid's decay: half the certified rate, at most roa_decay (None: no P, no ellipsoid)
    beta = min(opts.roa_decay, 0.5 * out["decay_rate"]) if P_s is not None else None
    out["roa"] = _region((A, B, K), w, beta, v_max=v_max, step=step, solver=opts.solver)
    return out


def _region(
    loop: tuple[np.ndarray, np.ndarray, np.ndarray],
    w: float,
    beta: float | None,
    *,
    v_max: float,
    step: float,
    solver: str,
) -> RegionOfAttraction:
    """The invariant ellipsoid of the clamped ``loop`` (A, B, K) with decay ``beta`` [1/s]
    (``None``: no Lyapunov function, so no ellipsoid either), tried at the state scale ``w``
    and, the SDP being scale-sensitive, at w / 4 and 4 w."""
    A, B, K = loop
    step_deg = math.degrees(abs(step))
    if beta is None:
        return RegionOfAttraction(
            status="not computed: no common quadratic Lyapunov function for the unsaturated "
            "loop, so no invariant ellipsoid of this kind exists",
            amplitude_deg=0.0,
            covers_step=False,
            step_deg=step_deg,
        )
    status, amp, Pr, H, rate = roa_ellipsoid(*_scaled(A, B, K, w), v_max, beta / w, solver)
    for factor in (0.25, 4.0):  # the SDP is scale-sensitive: retry before giving up
        if Pr is not None:
            break
        w2 = w * factor
        status, amp, Pr2, H2, rate2 = roa_ellipsoid(*_scaled(A, B, K, w2), v_max, beta / w2, solver)
        if Pr2 is not None:  # back to the first scaling: z2 = S z with S = diag(1,1,w/w2,..)
            S = np.diag([1.0, 1.0, w / w2, w / w2])
            Pr, H, rate = S @ Pr2 @ S, H2 @ S, rate2 * w2 / w
    T_inv = np.diag([1.0, 1.0, 1.0 / w, 1.0 / w])
    amp_deg = math.degrees(amp)
    return RegionOfAttraction(
        status="certified" if Pr is not None else f"not certified (solver status {status})",
        amplitude_deg=amp_deg,
        covers_step=amp_deg >= step_deg,
        step_deg=step_deg,
        P=None if Pr is None else T_inv @ Pr @ T_inv,
        H=None if H is None else H @ T_inv,
        decay_rate=rate * w,
        solver_status=status,
    )


def _state_scale(poles: np.ndarray) -> float:
    """The frequency w [rad/s] that scales the velocities: the median closed-loop pole
    magnitude (1 if every pole is 0), clipped to [1e-2, 1e4]."""
    mags = np.abs(poles).ravel()
    return float(np.clip(np.median(mags[mags > 0]) if np.any(mags > 0) else 1.0, 1e-2, 1e4))


def _design_validation(
    K: np.ndarray, box: UncertaintyBox, main: dict[str, Any], opts: CertificateOptions
) -> dict[str, Any]:
    """Fresh iid plants of the box against the certificate's P and ellipsoid (``main``)."""
    fresh = FreshSet.draw(box, opts)
    if fresh is None:
        return no_fresh_samples()
    Av, Bv = design_matrices(fresh.parameter_rows())
    Av_cl = Av + Bv @ K[None, :]
    re_v = np.linalg.eigvals(Av_cl).real.max(axis=1)
    not_covered = None if main["P"] is None else decay_rate_of(main["P"], Av_cl) <= 0
    roa, roa_not_covered = main["roa"], None
    if roa.P is not None and roa.H is not None:
        r1 = decay_rate_of(roa.P, Av_cl)
        r2 = decay_rate_of(roa.P, Av + Bv @ roa.H[None, :])
        roa_not_covered = np.minimum(r1, r2) <= 0
    return {
        **fresh.head("iid uniform on the box"),
        **fresh.tally("unstable", re_v >= 0, bound=False),
        "worst_max_real_part_per_s": float(re_v.max()),
        **fresh.tally("not_covered", not_covered),
        **fresh.tally("roa_not_covered", roa_not_covered),
        "confidence": fresh.confidence,
    }


def _nominal_analysis(
    K: np.ndarray,
    nominal: FlexibleLinkParams,
    v_max: float,
    step: float,
    opts: CertificateOptions,
    w: float,
) -> dict[str, Any]:
    """The same analysis on the nominal plant alone (for comparison): its summary
    (``document``) and its ellipsoid (``roa``)."""
    An, Bn = design_matrices(nominal.to_vector()[None, :])
    nom_opts = CertificateOptions(
        samples=1, vertices=False, solver=opts.solver, roa_decay=opts.roa_decay
    )
    nom = _analyse(An, Bn, K, v_max, step, nom_opts, lambda _: None, w)
    document = {
        "decay_rate_per_s": nom["decay_rate"],
        "eigenvalue_bound_per_s": nom["bound"],
        "roa_amplitude_deg": nom["roa"].amplitude_deg,
        "roa_status": nom["roa"].status,
    }
    return {"document": document, "roa": nom["roa"]}


def _design_message(main: dict[str, Any], hmin: np.ndarray, tags: list[str]) -> str:
    """The one-line reason of the design-model verdict."""
    rate, first, max_re = main["decay_rate"], main["first_status"], main["max_re"]
    unstable = np.flatnonzero(max_re >= 0)
    if rate > 0 and np.all(hmin > 0):
        return (
            f"common quadratic Lyapunov function with decay rate {rate:.4g} /s over the convex "
            f"hull of {len(tags)} scenarios' closed-loop matrices; energy Hessian positive "
            "definite in every scenario"
        )
    if unstable.size:
        return (
            f"{unstable.size} of {len(tags)} scenarios are unstable by eigenvalues "
            f"(worst: {tags[int(np.argmax(max_re))]}, max Re = {max_re.max():.4g} /s); "
            f"the LMIs report {first}"
        )
    if rate <= 0:
        checked = "; the solver's P failed the a-posteriori check" if first in ACCEPT else ""
        return (
            "every scenario is stable by eigenvalues, but no common quadratic Lyapunov "
            f"function was found (LMI status {first}{checked}; quadratic stability is "
            "sufficient, not necessary)"
        )
    return "the shaped-energy Hessian is not positive definite in every scenario"
