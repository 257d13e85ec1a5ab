"""The Controlled-Lagrangian law of the paper, assembled from the method in CasADi.

Nothing here is typed in from the final formula: the pieces are built from the design
model's Lagrangian terms (M, U, W, F) exactly as Section 4 of the paper prescribes,

    M_hat^{-1} = [[a1, a2], [a2, a3]]                                   (35)
    U_hat = K_st alpha^2 / (2 (a1 + a2) J_link) + eps/2 (theta_e - r alpha)^2,
            r = (a2 + a3) / (a1 + a2)                                   (37)-(38)
    W_hat = M_hat M^{-1} W                                              (6), (41)
    u_hat = -c0 W_hat^T q_dot                                           (22), (42)
    F_hat = 0; F is cancelled (``compensate``) or ignored (``keep``)     (43)

and combined through eq. (23),

    u = (W^T W)^{-1} W^T [ (EL(L) - F) - M M_hat^{-1} (EL(L_hat) - F_hat)
                           + M M_hat^{-1} W_hat u_hat ],

with EL(L) = M q'' + dU/dq and EL(L_hat) = M_hat q'' + dU_hat/dq. The accelerations cancel
identically (they are kept symbolic here and a test checks that the result does not depend
on them). The result is linear in the error state, so the law is also the gain row K of the
gains file.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import casadi as ca
import numpy as np

from plant.design_model import design_terms
from plant.parameters import FlexibleLinkParams, link_inertia, symbolic_params
from tuner.control.cl_gains import GAIN_NAMES, CLGains
from tuner.control.linear_law import LinearLaw, check_friction

__all__ = [
    "CLConstruction",
    "cl_construction",
    "cl_energy_function",
    "cl_gain_function",
    "cl_law",
    "cl_law_function",
]


@dataclass(frozen=True)
class CLConstruction:
    """Every intermediate object of the CL design, as CasADi SX (for the law and its tests).

    Symbols: ``e`` (4) error state, ``qdd`` (2) accelerations, ``g`` (5) gains, ``p`` (11)
    plant parameters. ``V_with_qdd`` is eq. (23) before the accelerations cancel; ``V`` is
    the same with q'' = 0.
    """

    e: ca.SX
    qdd: ca.SX
    g: ca.SX
    p: ca.SX
    M: ca.SX
    M_hat: ca.SX
    U_hat: ca.SX
    W: ca.SX
    W_hat: ca.SX
    u_hat: ca.SX
    F: ca.SX
    E_hat: ca.SX
    V_with_qdd: ca.SX
    V: ca.SX


def _symbolic_gains() -> tuple[ca.SX, Any]:
    g = ca.SX.sym("g", len(GAIN_NAMES))
    return g, dict(zip(GAIN_NAMES, ca.vertsplit(g), strict=True))


@cache
def cl_construction(friction: str = "compensate") -> CLConstruction:
    """Build the CL law of Section 4 through eq. (23); see the module docstring."""
    check_friction(friction)
    e = ca.SX.sym("e", 4)
    qdd = ca.SX.sym("qdd", 2)
    g, k = _symbolic_gains()
    p, ns = symbolic_params()
    q, q_dot = e[:2], e[2:]  # (alpha, theta - theta_d) and (alpha_dot, theta_dot)

    plant = design_terms(q, q_dot, ns)
    M, W = plant.M, plant.W
    a1, a2, a3, eps, c0 = k["a1"], k["a2"], k["a3"], k["epsilon"], k["c0"]

    M_hat_inv = ca.vertcat(ca.horzcat(a1, a2), ca.horzcat(a2, a3))  # (35)
    M_hat = ca.inv(M_hat_inv)
    r = (a2 + a3) / (a1 + a2)
    U_hat = (
        0.5 * ns.K_st / ((a1 + a2) * link_inertia(ns)) * q[0] ** 2  # (37)
        + 0.5 * eps * (q[1] - r * q[0]) ** 2
    )  # (38)
    W_hat = M_hat @ ca.solve(M, W)  # (6) -> (41)
    u_hat = -c0 * (W_hat.T @ q_dot)  # (22) -> (42)
    F_hat = ca.SX.zeros(2)
    # (43): the law either knows the friction force and cancels it, or ignores it.
    F_law = plant.F if friction == "compensate" else ca.SX.zeros(2)

    EL = M @ qdd + ca.gradient(plant.U, q)
    EL_hat = M_hat @ qdd + ca.gradient(U_hat, q)
    P = ca.solve(W.T @ W, W.T)  # (W^T W)^{-1} W^T
    MMi = M @ M_hat_inv
    V_with_qdd = P @ ((EL - F_law) - MMi @ (EL_hat - F_hat) + MMi @ W_hat @ u_hat)  # (23)
    V = ca.substitute(V_with_qdd, qdd, ca.SX.zeros(2))

    T_hat = 0.5 * q_dot.T @ M_hat @ q_dot
    return CLConstruction(
        e=e,
        qdd=qdd,
        g=g,
        p=p,
        M=M,
        M_hat=M_hat,
        U_hat=U_hat,
        W=W,
        W_hat=W_hat,
        u_hat=u_hat,
        F=plant.F,
        E_hat=T_hat + U_hat,
        V_with_qdd=V_with_qdd,
        V=V,
    )


@cache
def cl_law_function(friction: str = "compensate") -> ca.Function:
    """``cl_law(e[4], g[5], p[11]) -> V``: commanded voltage of the CL law [V]."""
    c = cl_construction(friction)
    return ca.Function("cl_law", [c.e, c.g, c.p], [c.V], ["e", "g", "p"], ["V"])


@cache
def cl_gain_function(friction: str = "compensate") -> ca.Function:
    """``cl_K(g[5], p[11]) -> K[1x4]``: the gain row, dV/de (exact: V is linear in e)."""
    c = cl_construction(friction)
    K = ca.jacobian(c.V, c.e)
    return ca.Function("cl_K", [c.g, c.p], [K], ["g", "p"], ["K"])


@cache
def cl_energy_function() -> ca.Function:
    """``E_hat(e, g, p) -> (E_hat, hessian[4x4])``: shaped energy T_hat + U_hat and eq. (39)."""
    c = cl_construction("compensate")
    H = ca.hessian(c.E_hat, c.e)[0]
    return ca.Function(
        "cl_energy", [c.e, c.g, c.p], [c.E_hat, H], ["e", "g", "p"], ["E_hat", "hessian"]
    )


def cl_law(
    gains: CLGains | None = None,
    params: FlexibleLinkParams | None = None,
    friction: str = "compensate",
) -> LinearLaw:
    """The CL law for ``gains`` on the nominal ``params`` as a :class:`LinearLaw`."""
    gains = gains or CLGains()
    params = params or FlexibleLinkParams()
    K = np.array(cl_gain_function(friction)(gains.to_vector(), params.to_vector())).ravel()
    label = (
        f"CL a=({gains.a1:g}, {gains.a2:g}, {gains.a3:g}), eps={gains.epsilon:g}, c0={gains.c0:g}"
    )
    return LinearLaw(
        name="cl", K=K, label=label, details={"gains": gains.to_dict(), "friction": friction}
    )
