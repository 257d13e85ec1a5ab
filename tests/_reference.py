"""Independent reference implementations for the tests, typed from the paper by hand.

Nothing here imports cltune's physics: these are the second implementations that the
symbolic CasADi models are checked against.
"""

from __future__ import annotations

import numpy as np

# Table 1, SI
M_LINK = 0.065
L_LINK = 16.5 * 0.0254
J_HUB = 2.086e-3
K_ST = 1.66
B_EQ = 0.004
ETA_M, ETA_G, K_T, K_M, K_G, R_M = 0.69, 0.9, 0.00767, 0.00767, 70.0, 2.6
TABLE1_BY_HAND = {
    "m_link": M_LINK,
    "L_link": L_LINK,
    "J_hub": J_HUB,
    "K_st": K_ST,
    "B_eq": B_EQ,
    "eta_m": ETA_M,
    "eta_g": ETA_G,
    "K_t": K_T,
    "K_m": K_M,
    "K_g": K_G,
    "R_m": R_M,
}
"""Table 1 by name (SI): the one literal copy the tests check the code's defaults against."""

J_LINK = M_LINK * L_LINK**2 / 3
BETA = ETA_M * ETA_G * K_T * K_G / R_M  # eq. (31), first term
D_EQ = B_EQ + ETA_M * ETA_G * K_T * K_G**2 * K_M / R_M  # eq. (33)


def plant_qdd(
    x: np.ndarray,
    V: float,
    *,
    j_link: float = J_LINK,
    j_hub: float = J_HUB,
    k_st: float = K_ST,
    beta: float = BETA,
    d_eq: float = D_EQ,
) -> np.ndarray:
    """(alpha'', theta'') from eqs. (32)-(33) solved by hand (2x2 inverse written out)."""
    alpha, _theta, _ad, td = x
    # J_l a'' + J_l t'' = -K a ;  J_l a'' + (J_l + J_h) t'' = beta V - D t'
    r1 = -k_st * alpha
    r2 = beta * V - d_eq * td
    t_dd = (r2 - r1) / j_hub  # subtract row 1 from row 2
    a_dd = r1 / j_link - t_dd
    return np.array([a_dd, t_dd])


def plant_rhs(x: np.ndarray, V: float, **kw: float) -> np.ndarray:
    """Full state derivative of the design model."""
    return np.concatenate([x[2:], plant_qdd(x, V, **kw)])


def shaped_terms(
    e: np.ndarray,
    a1: float,
    a2: float,
    a3: float,
    eps: float,
    c0: float,
    *,
    j_link: float = J_LINK,
    j_hub: float = J_HUB,
    k_st: float = K_ST,
    beta: float = BETA,
) -> dict[str, np.ndarray]:
    """grad U_hat (37)-(38), W_hat (41), u_hat (42) written out from the paper's formulas."""
    alpha, th, ad, td = e
    s = a1 + a2
    r = (a2 + a3) / s
    d = a1 * a3 - a2**2
    spring = th - r * alpha
    grad_u = np.array([k_st / (s * j_link) * alpha - eps * r * spring, eps * spring])
    w_hat = beta / (j_hub * d) * np.array([-(a2 + a3), s])
    u_hat = -c0 * beta / (j_hub * d) * (s * td - (a2 + a3) * ad)
    return {
        "grad_U_hat": grad_u,
        "W_hat": w_hat,
        "u_hat": np.array(u_hat),
        "M_hat_inv": np.array([[a1, a2], [a2, a3]]),
    }


def hessian_39(
    a1: float, a2: float, a3: float, eps: float, *, j_link: float = J_LINK, k_st: float = K_ST
) -> np.ndarray:
    """The second variation (39) of the shaped energy, typed from the paper."""
    s = a1 + a2
    r = (a2 + a3) / s
    d = a1 * a3 - a2**2
    H = np.zeros((4, 4))
    H[0, 0] = k_st / (s * j_link) + eps * r**2
    H[0, 1] = H[1, 0] = -eps * r
    H[1, 1] = eps
    H[2:, 2:] = np.array([[a3, -a2], [-a2, a1]]) / d
    return H
