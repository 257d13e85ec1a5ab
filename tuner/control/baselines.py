"""Baseline controllers on the same :class:`~tuner.control.linear_law.LinearLaw` as the CL law.

* Partial feedback linearisation (the paper's comparison, Fig. 11, ref. [31]): the collocated
  (hub) coordinate is linearised, theta'' = v with v = -omega_n^2 (theta - theta_d)
  - 2 zeta omega_n theta_dot, zeta = 0.6, omega_n = 6.5 rad/s. The voltage follows from the
  design model's own equations (30)-(33), solved for (alpha'', V) with theta'' = v.
* LQR state feedback on the design model's (A, B), weights configurable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cache
from typing import TYPE_CHECKING

import numpy as np

from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams, symbolic_params
from tuner.control.linear_law import LinearLaw, check_friction

if TYPE_CHECKING:
    import casadi as ca

# CasADi, the design model and scipy are imported where they are used, so that the
# defaults below are readable without them (cltune simulate --help).

__all__ = ["DEFAULT_LQR_Q", "DEFAULT_LQR_R", "lqr_law", "pfl_gain_function", "pfl_law"]

DEFAULT_LQR_Q: tuple[float, float, float, float] = (200.0, 200.0, 1.0, 1.0)
"""Default LQR state weights on [alpha, theta_error, alpha_dot, theta_dot]."""
DEFAULT_LQR_R = 1.0
"""Default LQR weight on the voltage [1/V^2]."""


@cache
def pfl_gain_function(friction: str = "compensate") -> ca.Function:
    """``pfl_K(zeta, omega_n, p[11]) -> K[1x4]`` for collocated PFL on the design model."""
    import casadi as ca

    from plant.design_model import design_terms

    check_friction(friction)
    e = ca.SX.sym("e", 4)
    zeta = ca.SX.sym("zeta")
    wn = ca.SX.sym("omega_n")
    p, ns = symbolic_params()
    q, q_dot = e[:2], e[2:]
    t = design_terms(q, q_dot, ns)
    F = t.F if friction == "compensate" else ca.SX.zeros(2)
    v = -(wn**2) * q[1] - 2 * zeta * wn * q_dot[1]  # desired hub acceleration
    # M [alpha''; v] = W V + F - dU/dq, unknowns z = (alpha'', V)
    lhs = ca.horzcat(t.M[:, 0], -t.W)
    rhs = F - ca.gradient(t.U, q) - t.M[:, 1] * v
    V = ca.solve(lhs, rhs)[1]
    return ca.Function("pfl_K", [zeta, wn, p], [ca.jacobian(V, e)], ["zeta", "omega_n", "p"], ["K"])


def pfl_law(
    params: FlexibleLinkParams | None = None,
    *,
    zeta: float = 0.6,
    omega_n: float = 6.5,
    friction: str = "compensate",
) -> LinearLaw:
    """Partial feedback linearisation of the hub angle (the paper's Fig. 11 baseline)."""
    params = params or FlexibleLinkParams()
    if not (math.isfinite(zeta) and zeta > 0):
        raise ConfigError(f"zeta: must be finite and > 0, got {zeta!r}")
    if not (math.isfinite(omega_n) and omega_n > 0):
        raise ConfigError(f"omega_n: must be finite and > 0 [rad/s], got {omega_n!r}")
    K = np.array(pfl_gain_function(friction)(zeta, omega_n, params.to_vector())).ravel()
    return LinearLaw(
        name="pfl",
        K=K,
        label=f"PFL zeta={zeta:g}, wn={omega_n:g} rad/s",
        details={"zeta": zeta, "omega_n": omega_n, "friction": friction},
    )


def lqr_law(
    params: FlexibleLinkParams | None = None,
    *,
    Q: Sequence[float] = DEFAULT_LQR_Q,
    R: float = DEFAULT_LQR_R,
) -> LinearLaw:
    """LQR on the design model: minimises the integral of e^T diag(Q) e + R V^2.

    The law sees the plant's D_eq through (A, B) (it neither cancels nor ignores it).
    """
    params = params or FlexibleLinkParams()
    Qv = np.asarray(Q, dtype=float).ravel()
    if Qv.shape != (4,) or not np.all(np.isfinite(Qv)) or np.any(Qv < 0) or not Qv.any():
        raise ConfigError(f"Q: expected 4 finite weights >= 0, not all zero, got {list(Q)!r}")
    if not (math.isfinite(R) and R > 0):
        raise ConfigError(f"R: must be finite and > 0, got {R!r}")
    import scipy.linalg

    from plant.design_model import linearise

    A, B = linearise(params)
    P = scipy.linalg.solve_continuous_are(A, B, np.diag(Qv), np.array([[R]]))
    K = -(B.T @ P).ravel() / R  # V = -R^{-1} B^T P e
    return LinearLaw(
        name="lqr",
        K=K,
        label=f"LQR Q={Qv.tolist()}, R={R:g}",
        details={"Q": Qv.tolist(), "R": float(R)},
    )
