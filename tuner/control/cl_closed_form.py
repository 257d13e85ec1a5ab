"""The gain row K of the CL law in closed form (numpy only, for the runtime controller).

:mod:`tuner.control.cl_law` builds the law from the method (eq. (23)) in CasADi; this module
states the result of that construction by hand, so that :mod:`tuner.controller` can check a
file's K without CasADi. A test checks the two against each other on random gains satisfying
(40), both friction modes and several plants.

With e = [alpha, theta_e, alpha_dot, theta_dot], M = [[J, J], [J, J + J_hub]] (J = J_link),
W = [0, beta]^T, A = M_hat^-1 = [[a1, a2], [a2, a3]] (35) and r = (a2 + a3) / (a1 + a2):

- the accelerations cancel in (23) (M q'' - M A M_hat q'' = 0), and M A W_hat = W, so the
  u_hat term of (23) is u_hat = -c0 W_hat^T q_dot itself (P W = 1);
- with m = [m1, m2] = [J a1 + (J + J_hub) a2, J a2 + (J + J_hub) a3], the second row of M A,
  and dU_hat/dq = [k alpha - eps r (theta_e - r alpha), eps (theta_e - r alpha)]
  (k = K_st / ((a1 + a2) J), (37)-(38)), the potential part of (23) is
  -(m1 dU_hat/dalpha + m2 dU_hat/dtheta) / beta (dU/dq = [K_st alpha, 0] has no second row);
- friction ``compensate`` adds D_eq theta_dot / beta (the cancelled F of (43)); ``keep``
  adds nothing.

So

    K[0] = -(m1 (k + eps r^2) - m2 eps r) / beta
    K[1] = eps (m1 r - m2) / beta
    K[2:] = -c0 W_hat,  W_hat = A^-1 M^-1 W
    K[3] += D_eq / beta   (compensate)
"""

from __future__ import annotations

import numpy as np

from plant.parameters import (
    FlexibleLinkParams,
    equivalent_damping,
    link_inertia,
    voltage_to_torque,
)
from tuner.control.cl_gains import CLGains
from tuner.control.linear_law import check_friction

__all__ = ["cl_gain_row"]


def cl_gain_row(gains: CLGains, params: FlexibleLinkParams, friction: str) -> np.ndarray:
    """K (4,) of the CL law of ``gains`` on ``params`` [V/rad, V/rad, V s/rad, V s/rad]:
    the same row as ``tuner.control.cl_law.cl_law(gains, params, friction).K``."""
    check_friction(friction)
    a1, a2, a3 = gains.a1, gains.a2, gains.a3
    eps, c0 = gains.epsilon, gains.c0
    J, J_hub = float(link_inertia(params)), params.J_hub
    beta = float(voltage_to_torque(params))
    r = (a2 + a3) / (a1 + a2)
    k = params.K_st / ((a1 + a2) * J)
    m1 = J * a1 + (J + J_hub) * a2
    m2 = J * a2 + (J + J_hub) * a3
    # W_hat = A^-1 M^-1 W: M^-1 W = beta [-1, 1] / J_hub (det M = J J_hub), then A^-1.
    mw = np.array([-beta / J_hub, beta / J_hub])
    det_a = a1 * a3 - a2 * a2
    w_hat = np.array([a3 * mw[0] - a2 * mw[1], -a2 * mw[0] + a1 * mw[1]]) / det_a
    K = np.array(
        [
            -(m1 * (k + eps * r * r) - m2 * eps * r) / beta,
            eps * (m1 * r - m2) / beta,
            -c0 * w_hat[0],
            -c0 * w_hat[1],
        ]
    )
    if friction == "compensate":
        K[3] += float(equivalent_damping(params)) / beta
    return K
