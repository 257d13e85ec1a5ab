"""The design model of the paper, eqs. (28)-(33), built once symbolically in CasADi.

Generalised coordinates q = (alpha, theta) (eq. 30), state x = [alpha, theta, alpha_dot,
theta_dot], input the motor voltage V [V]:

    T = 1/2 J_hub theta_dot^2 + 1/2 J_link (theta_dot + alpha_dot)^2      (28)
    U = 1/2 K_st alpha^2                                                  (29)
    M q'' + dU/dq = W V + F,  W = [0, beta]^T,  F = [0, -D_eq theta_dot]^T  (32)-(34)

The Lagrangian terms (M, U, W, F) are exposed so the controller is built from the same
symbols; the numeric dynamics and the linearisation (A, B) are derived from one
``casadi.Function``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import casadi as ca
import numpy as np

from plant.parameters import (
    FlexibleLinkParams,
    equivalent_damping,
    link_inertia,
    symbolic_params,
    voltage_to_torque,
)

__all__ = [
    "STATE_NAMES",
    "LagrangianTerms",
    "design_dynamics",
    "design_jacobians",
    "design_terms",
    "linearise",
]

STATE_NAMES: tuple[str, ...] = ("alpha", "theta", "alpha_dot", "theta_dot")
"""State order shared by every module (docs/design.md section 2)."""


@dataclass(frozen=True)
class LagrangianTerms:
    """The pieces (L, F, W) of the controlled Lagrangian system, eq. (1), as CasADi SX.

    Attributes
    ----------
    M : casadi.SX, (2, 2)
        Inertia tensor [kg m^2] (constant for this model, so the Coriolis matrix is zero).
    U : casadi.SX, scalar
        Potential energy [J].
    W : casadi.SX, (2, 1)
        Control bundle for the voltage input [N m / V], eq. (34).
    F : casadi.SX, (2, 1)
        External (friction) force [N m], F = -diag(0, D_eq) q_dot, eq. (43).
    """

    M: ca.SX
    U: ca.SX
    W: ca.SX
    F: ca.SX


def design_terms(q: ca.SX, q_dot: ca.SX, p: Any) -> LagrangianTerms:
    """Lagrangian terms of eqs. (28)-(34) for coordinates ``q``, velocities ``q_dot``.

    ``p`` is any object with the parameter attributes (e.g. from :func:`symbolic_params`).
    """
    J_link = link_inertia(p)
    M = ca.vertcat(ca.horzcat(J_link, J_link), ca.horzcat(J_link, J_link + p.J_hub))
    U = 0.5 * p.K_st * q[0] ** 2
    W = ca.vertcat(0, voltage_to_torque(p))
    F = ca.vertcat(0, -equivalent_damping(p) * q_dot[1])
    return LagrangianTerms(M=M, U=U, W=W, F=F)


@cache
def design_dynamics() -> ca.Function:
    """The design model as ``f(x[4], V, p[11]) -> xdot[4]`` (a named ``casadi.Function``)."""
    x = ca.SX.sym("x", 4)
    V = ca.SX.sym("V")
    p, ns = symbolic_params()
    q, q_dot = x[:2], x[2:]
    t = design_terms(q, q_dot, ns)
    grad_U = ca.gradient(t.U, q)
    q_ddot = ca.solve(t.M, t.W * V + t.F - grad_U)
    return ca.Function(
        "flexlink_design", [x, V, p], [ca.vertcat(q_dot, q_ddot)], ["x", "V", "p"], ["xdot"]
    )


@cache
def design_jacobians() -> ca.Function:
    """``design_jacobians(p[11]) -> (A[4x4], B[4x1])`` of :func:`design_dynamics`."""
    x = ca.SX.sym("x", 4)
    V = ca.SX.sym("V")
    p = ca.SX.sym("p", 11)
    xdot = design_dynamics()(x, V, p)
    A = ca.substitute(ca.jacobian(xdot, x), ca.vertcat(x, V), ca.SX.zeros(5))
    B = ca.substitute(ca.jacobian(xdot, V), ca.vertcat(x, V), ca.SX.zeros(5))
    return ca.Function("design_jacobians", [p], [A, B], ["p"], ["A", "B"])


def linearise(params: FlexibleLinkParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A, B) of the design model, derived from :func:`design_dynamics`.

    The model is linear, so this is exact: xdot = A x + B V.

    Returns
    -------
    A : ndarray, (4, 4)
    B : ndarray, (4, 1)
    """
    params = params or FlexibleLinkParams()
    A, B = design_jacobians()(params.to_vector())
    return np.array(A, dtype=float), np.array(B, dtype=float)
