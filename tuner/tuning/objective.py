"""Smooth per-scenario objective terms and stability conditions of the weighted objective on
the design model (:mod:`tuner.tuning.optimiser`).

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

__all__ = [
    "TERM_NAMES",
    "ObjectiveWeights",
    "routh_hurwitz_function",
    "scenario_terms_function",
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
