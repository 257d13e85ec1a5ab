"""Smooth per-scenario objective terms and stability conditions for the optimiser.

Exact metrics (settling time, peak |alpha|) are not smooth in the gains; the optimiser works
on documented smooth surrogates computed from the same RK4 closed loop with the smooth clamp:

* ``itae``: integral of t * sqrt(e^2 + delta^2) of the tip error (settling-time surrogate;
  errors late in the record cost most) [rad s^2];
* ``alpha_peak``: the L^p norm (mean of alpha^p over the record)^(1/p), p even (default 8),
  a smooth stand-in for max |alpha| [rad];
* ``alpha_ise``: integral of alpha^2 [rad^2 s];
* ``effort``: mean square of the commanded voltage [V^2].

Every reported number is the exact metric of docs/design.md, recomputed with the exact clamp.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import cache

import casadi as ca
import numpy as np

from plant.design_model import design_dynamics
from plant.errors import ConfigError
from plant.validation import is_whole, real
from tuner.sim.closed_loop import SimulationSpec, trajectory_function
from tuner.sim.sampled_loop import (
    ROW_ALPHA,
    ROW_TIP,
    ROW_VOLTS,
    SENSITIVITY_ROWS,
    BufferedFunction,
    SampledPlants,
    sensitivity_function,
)

__all__ = [
    "TERM_NAMES",
    "ObjectiveWeights",
    "routh_hurwitz_function",
    "sampled_terms_function",
    "scenario_terms_function",
    "smooth_terms",
]

TERM_NAMES: tuple[str, ...] = ("itae", "alpha_peak", "alpha_ise", "effort")
POLE_SCALE = 30.0
"""Typical closed-loop pole magnitude [1/s] used to make the Routh-Hurwitz terms O(1)."""
ABS_SMOOTHING = 1e-4
"""delta [rad] of the smooth absolute value sqrt(e^2 + delta^2) in the ITAE surrogate."""


@dataclass(frozen=True, kw_only=True)
class ObjectiveWeights:
    """Weights of the normalised objective sum_k w_k term_k / term_k(reference).

    Attributes
    ----------
    itae : float
        Settling-time surrogate (ITAE of the tip error) [-].
    alpha_peak : float
        Peak tip deflection surrogate (L^p norm of alpha) [-].
    alpha_ise : float
        ISE of the tip deflection [-].
    effort : float
        Mean-square commanded voltage [-].
    peak_p : int
        Even exponent p of the L^p norm (default 8).
    """

    itae: float = 1.0
    alpha_peak: float = 0.5
    alpha_ise: float = 0.5
    effort: float = 0.0
    peak_p: int = 8

    def vector(self) -> np.ndarray:
        """Weights in the order of :data:`TERM_NAMES`."""
        return np.array([getattr(self, n) for n in TERM_NAMES])

    def to_dict(self) -> dict[str, float]:
        """Plain dict for provenance."""
        return asdict(self)

    def __post_init__(self) -> None:
        """Validate every field (the messages name ``objective.<field>``)."""
        for name in TERM_NAMES:
            object.__setattr__(self, name, real(f"objective.{name}", getattr(self, name), lo=0.0))
        if not any(getattr(self, n) > 0 for n in TERM_NAMES):
            raise ConfigError(
                "objective: all weights are zero; give at least one of "
                f"{', '.join(TERM_NAMES)} a weight > 0"
            )
        p = self.peak_p
        if not is_whole(p) or p < 2 or p % 2:
            raise ConfigError(f"objective.peak_p: must be an even whole number >= 2, got {p!r}")
        object.__setattr__(self, "peak_p", int(p))


@cache
def scenario_terms_function(spec: SimulationSpec, peak_p: int = 8) -> ca.Function:
    """``terms(K[4], p[11]) -> (terms[4], V_cmd[1 x n])`` for one scenario.

    The trajectory is the RK4 closed loop of :func:`tuner.sim.closed_loop.trajectory_function`
    with ``spec.clamp`` (use ``"smooth"`` for gradients) from rest; ``V_cmd`` is the
    commanded voltage at t = 0, dt, ..., (n-1) dt.
    """
    n, dt = spec.n_steps, spec.dt
    traj = trajectory_function(n, dt, spec.clamp, spec.smoothness)
    K = ca.MX.sym("K", 4)
    p = ca.MX.sym("p", 11)
    X, Vc, _ = traj(ca.DM.zeros(4), K, p, spec.theta_d, spec.v_max)
    t = ca.DM(np.arange(1, n + 1) * dt).T  # X[:, k] is the state at (k+1) dt
    terms = _terms(t, dt, X[0, :] + X[1, :], X[0, :], Vc, spec.theta_d, peak_p)
    return ca.Function("scenario_terms", [K, p], [terms, Vc], ["K", "p"], ["terms", "V_cmd"])


def _terms(
    t: ca.DM, dt: float, tip: ca.MX, alpha: ca.MX, Vc: ca.MX, theta_d: float, peak_p: int
) -> ca.MX:
    """The four terms of :data:`TERM_NAMES` from records on the grid ``t`` (1 x n)."""
    err = tip - theta_d
    T = t.numel() * dt
    itae = ca.sum2(t * ca.sqrt(err**2 + ABS_SMOOTHING**2)) * dt
    alpha_peak = (ca.sum2(alpha**peak_p) * dt / T) ** (1.0 / peak_p)
    alpha_ise = ca.sum2(alpha**2) * dt
    effort = ca.sum2(Vc**2) * dt / T
    return ca.vertcat(itae, alpha_peak, alpha_ise, effort)


@cache
def sampled_terms_function(m: int, spec: SimulationSpec, dt: float, peak_p: int = 8) -> ca.Function:
    """``terms(K[4], col) -> terms[4]`` of one scenario of the sampled loop
    (:mod:`tuner.sim.sampled_loop`; ``col`` a column of
    :func:`tuner.sim.sampled_loop.scenario_columns`), on the loop's grid t_k = k dt, k = 0..n,
    with ``spec``'s clamp (smooth for gradients), step, duration and voltage limit."""
    from tuner.sim.sampled_loop import trajectory_function

    n = round(spec.duration / dt)
    traj = trajectory_function(m, n, spec.clamp, spec.smoothness)
    K = ca.MX.sym("K", 4)
    sizes = [m * m, m, 4 * m, 2 * m]
    col = ca.MX.sym("col", sum(sizes))
    F, G, Ce, rows = ca.vertsplit(col, np.cumsum([0, *sizes]).tolist())
    tip, alpha, Vc = traj(ca.DM.zeros(m), K, F, G, Ce, rows, spec.theta_d, spec.v_max)
    t = ca.DM(np.arange(n + 1) * dt).T
    terms = _terms(t, dt, tip, alpha, Vc, spec.theta_d, peak_p)
    return ca.Function("sampled_terms", [K, col], [terms], ["K", "col"], ["terms"])


def _char_poly(M: ca.SX) -> list[ca.SX]:
    """Coefficients (1, c1, c2, c3, c4) of det(sI - M) for a 4x4 M (Newton's identities)."""
    t1 = ca.trace(M)
    M2 = M @ M
    t2 = ca.trace(M2)
    t3 = ca.trace(M2 @ M)
    return [ca.SX(1), -t1, (t1**2 - t2) / 2, -(t1**3 - 3 * t1 * t2 + 2 * t3) / 6, ca.det(M)]


def _hurwitz_conditions(a: list[ca.SX]) -> ca.SX:
    """For a4 w^4 + a3 w^3 + a2 w^2 + a1 w + a0 (``a`` = [a4, a3, a2, a1, a0]): the
    Routh-Hurwitz conditions (a4, a3, a1, a0, a3 a2 - a4 a1, a3 a2 a1 - a4 a1^2 - a3^2 a0),
    all > 0 iff every root has a negative real part."""
    a4, a3, a2, a1, a0 = a
    return ca.vertcat(a4, a3, a1, a0, a3 * a2 - a4 * a1, a3 * a2 * a1 - a4 * a1**2 - a3**2 * a0)


def _disk_transform() -> np.ndarray:
    """T with q = T @ [R^4, c1 R^3, c2 R^2, c3 R, c4]: (1 - w)^4 p(R (1 + w)/(1 - w)) = q(w).

    |s| < R  <=>  Re w < 0 for w = (s - R)/(s + R), so p has its roots in the disk of
    radius R exactly when q is Hurwitz. Column k holds (1 + w)^(4-k) (1 - w)^k, highest
    power first.
    """
    cols = [
        np.polymul(np.poly1d([1, 1]) ** (4 - k), np.poly1d([-1, 1]) ** k).coeffs for k in range(5)
    ]
    return np.array([np.pad(c, (5 - len(c), 0)) for c in cols]).T


@cache
def routh_hurwitz_function(sigma: float = 0.0, speed: float = math.inf) -> ca.Function:
    """``rh(K[4], p[11]) -> c``: all > 0 iff every pole s of A + B K has Re s < -sigma
    and, when ``speed`` is finite, |s| < speed.

    Routh-Hurwitz conditions of det(sI - A - B K - sigma I) (6 entries, scaled by powers of
    POLE_SCALE to be of order one) and of the disk-transformed polynomial (6 more, scaled by
    speed^4). (A, B) are the design model's Jacobians, symbolic in the parameters. The disk
    keeps the loop realisable by a 1 kHz digital controller with derivative filters, and
    inside what RK4 at 1 ms integrates accurately.
    """
    K = ca.SX.sym("K", 4)
    p = ca.SX.sym("p", 11)
    x = ca.SX.sym("x", 4)
    V = ca.SX.sym("V")
    xdot = design_dynamics()(x, V, p)
    A = ca.jacobian(xdot, x)
    B = ca.jacobian(xdot, V)
    Acl = A + B @ K.T
    w = POLE_SCALE
    c = _char_poly(Acl + sigma * ca.SX.eye(4))
    conds = _hurwitz_conditions([c[k] / w**k for k in range(5)])
    if math.isfinite(speed):
        c = _char_poly(Acl)
        R = speed
        q = (
            ca.mtimes(
                ca.DM(_disk_transform()), ca.vertcat(*[c[k] * R ** (4 - k) for k in range(5)])
            )
            / R**4
        )
        conds = ca.vertcat(conds, _hurwitz_conditions(ca.vertsplit(q)))
    # the Jacobians do not depend on the state or the input (the model is linear)
    conds = ca.substitute(conds, ca.vertcat(x, V), ca.SX.zeros(5))
    return ca.Function("routh_hurwitz", [K, p], [conds], ["K", "p"], ["conditions"])


def smooth_terms(
    K: np.ndarray,
    plants: SampledPlants,
    *,
    theta_d: float,
    duration: float,
    v_max: float,
    smoothness: float,
    peak_p: int,
    function: ca.Function | BufferedFunction | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The optimiser's smooth objective terms of every scenario and their gradient in K.

    The loop runs with the smooth clamp (sharpness ``smoothness`` [1/V]); the terms are
    those of this module (ITAE of the tip error, L^p norm and ISE of the true
    alpha, mean-square command) on t_k = k T, k = 0..n, and their gradients follow from the
    forward sensitivities of :func:`sensitivity_function` (pass it as ``function`` to reuse
    a compiled one). :func:`trajectory_function` is the same loop through CasADi's AD; the
    tests check the two against each other.

    Returns
    -------
    terms : ndarray, (S, 4)
        In the order of :data:`tuner.tuning.objective.TERM_NAMES`.
    dterms_dK : ndarray, (S, 4, 4)
    """
    K = np.asarray(K, dtype=float).reshape(4)
    dt = plants.loop.dt
    n = round(duration / dt)
    S = plants.size
    if function is None:
        function = sensitivity_function(plants, n, smoothness)
    if isinstance(function, ca.Function):
        function = BufferedFunction(function, (S, n + 1, SENSITIVITY_ROWS), 3)
    Y = function(K, theta_d, v_max)  # (S, n+1, 20): [tip, alpha, alpha read, V] and d/dK
    t = np.arange(n + 1) * dt
    T = (n + 1) * dt

    def weighted(w: np.ndarray, first: int) -> np.ndarray:
        """sum_k w[s, k] * Y[s, k, first + 1 : first + 5]: (S, 4), one batched product."""
        return np.matmul(w[:, None, :], Y[:, :, first + 1 : first + 5])[:, 0, :]

    err = Y[:, :, ROW_TIP] - theta_d
    a = np.sqrt(err**2 + ABS_SMOOTHING**2)
    itae = (a @ t) * dt
    d_itae = weighted(t * err / a, ROW_TIP) * dt
    al = Y[:, :, ROW_ALPHA]
    mean_p = np.sum(al**peak_p, axis=1) * dt / T
    peak = mean_p ** (1.0 / peak_p)
    d_mean = weighted(peak_p * al ** (peak_p - 1), ROW_ALPHA) * dt / T
    d_peak = (peak / (peak_p * np.where(mean_p > 0, mean_p, 1.0)))[:, None] * d_mean
    ise = np.sum(al**2, axis=1) * dt
    d_ise = weighted(2 * al, ROW_ALPHA) * dt
    vv = Y[:, :, ROW_VOLTS]
    effort = np.sum(vv**2, axis=1) * dt / T
    d_effort = weighted(2 * vv, ROW_VOLTS) * dt / T
    terms = np.column_stack([itae, peak, ise, effort])
    return terms, np.stack([d_itae, d_peak, d_ise, d_effort], axis=1)
