"""Higher-fidelity plant: rigid hub + uniform Euler-Bernoulli link, N assumed modes (eq. 24).

The link is clamped to a rigid hub of inertia ``J_hub`` turning by ``theta``. Its elastic
deflection, measured from the rigidly rotating line, is expanded in the first N clamped-free
(cantilever) mode shapes,

    w(x, t) = sum_i phi_i(x) eta_i(t),   phi_i(x) = Phi_i(x / L)   (Phi_i dimensionless),

so a point at distance x from the hub axis moves y(x, t) = x theta + w(x, t). Generalised
coordinates q = (eta_1..eta_N, theta) [m, ..., m, rad] (flexible first, rigid last, as
q = (alpha, theta) in the design model), state x = [q, q_dot] of length 2N + 2:

    T = 1/2 J_hub theta_dot^2 + 1/2 int_0^L rho (x theta_dot + w_dot)^2 dx
    U = 1/2 int_0^L EI (w'')^2 dx
    M q'' + dU/dq = W V + F

with M = [[rho L I, rho L^2 c], [rho L^2 c^T, J_hub + rho L^3 / 3]], dU/dq = [EI/L^3 K eta, 0],
I_ij = int Phi_i Phi_j, c_i = int xi Phi_i, K_ij = int Phi_i'' Phi_j'' (xi = x / L, integrals
over [0, 1]), W = [0, beta]^T and F = [-C eta_dot, -D_eq theta_dot]. The hub torque is the
design model's, eq. (31): tau = beta V - D_eq theta_dot, from the same
:func:`plant.parameters.voltage_to_torque` / :func:`plant.parameters.equivalent_damping`.
C is a modal viscous damping of ratio zeta on the hub-clamped modes, C_ii = 2 zeta sqrt(k_ii m_ii).

Because the basis is the exact hub-clamped eigenbasis, the hub-clamped frequencies are exact at
every N; with the hub free the model is a Rayleigh-Ritz approximation whose frequencies converge
from above to the roots of the exact characteristic equation (:func:`exact_free_hub_frequencies`).

The model is the usual linear small-deflection one: the centrifugal terms in theta_dot^2 and
geometric stiffening are neglected, as in eq. (24).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache, wraps
from types import SimpleNamespace
from typing import Any, Literal, TypeVar

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.optimize

from plant.design_model import LagrangianTerms
from plant.errors import ConfigError, SolverError
from plant.parameters import (
    PARAM_NAMES,
    FlexibleLinkParams,
    equivalent_damping,
    link_inertia,
    voltage_to_torque,
)
from plant.validation import real, whole

__all__ = [
    "AM_PARAM_NAMES",
    "MAX_MODES",
    "AssumedModesParams",
    "ModalIntegrals",
    "assumed_modes_dynamics",
    "assumed_modes_energy",
    "assumed_modes_matrices",
    "assumed_modes_terms",
    "cantilever_roots",
    "exact_free_hub_frequencies",
    "free_hub_frequencies",
    "gauge_output",
    "gauge_row",
    "gauge_weights",
    "hub_clamped_frequencies",
    "linearise_assumed_modes",
    "measure_outputs",
    "modal_integrals",
    "mode_shape",
    "numeric_matrices",
    "symbolic_am_params",
]

AM_PARAM_NAMES: tuple[str, ...] = (*PARAM_NAMES, "EI", "rho", "modal_damping")
"""Order of the assumed-modes parameter vector: the 11 design parameters, then EI, rho, zeta."""

MAX_MODES = 100
"""Largest accepted ``n_modes`` (mode 100 is ~3e4 times the first frequency: far beyond use)."""

_RHO_RTOL = 1e-9
"""Relative tolerance of the check rho * L_link == m_link."""


def _check_n_modes(n_modes: Any, *, where: str = "n_modes") -> int:
    return whole(where, n_modes, lo=1, hi=MAX_MODES)


_R = TypeVar("_R")


def _cached_per_n_modes(builder: Callable[[int], _R]) -> Callable[[int], _R]:
    """Cache ``builder`` per validated ``n_modes`` (so 3.0 or True never hit the cache of 3/1)."""
    cached = cache(builder)

    @wraps(builder)
    def wrapper(n_modes: int) -> _R:
        return cached(_check_n_modes(n_modes))

    return wrapper


def _check_real(name: str, value: Any, *, allow_zero: bool) -> float:
    return real(name, value, lo=0.0, lo_open=not allow_zero)


# --- dimensionless cantilever modes -------------------------------------------------------


def _cantilever_residual(b: float) -> float:
    # cos(b) cosh(b) + 1 = 0 divided by cosh(b): same roots, bounded, no overflow at high b.
    return math.cos(b) + 1.0 / math.cosh(b)


@_cached_per_n_modes
def cantilever_roots(n_modes: int) -> tuple[float, ...]:
    """Roots beta_i L of the clamped-free equation cos(b) cosh(b) = -1, i = 1..n_modes.

    Each root is bracketed in [(i - 1) pi, i pi] (the residual cos b + 1/cosh b changes sign
    there) and found with :func:`scipy.optimize.brentq`.

    Returns
    -------
    tuple of float, length n_modes
        1.87510, 4.69409, 7.85476, ... (dimensionless).
    """
    return tuple(
        scipy.optimize.brentq(
            _cantilever_residual, (i - 1) * math.pi, i * math.pi, xtol=1e-15, rtol=1e-15
        )
        for i in range(1, n_modes + 1)
    )


def mode_shape(i: int, xi: Any, derivative: int = 0) -> np.ndarray:
    """Dimensionless clamped-free mode Phi_i(xi) or its derivatives d^k Phi_i / d xi^k.

    Phi_i = cosh(b xi) - cos(b xi) - sigma (sinh(b xi) - sin(b xi)), b = beta_i L,
    normalised so that int_0^1 Phi_i^2 d xi = 1 and Phi_i(1) = 2 (-1)^(i+1). It is evaluated
    in the stable form cosh z - sigma sinh z = exp(-z) + delta sinh z, delta = 1 - sigma, with
    delta sinh(b xi) written through exponentials of b (xi - 1) <= 0, so mode 100 is as
    accurate as mode 1 (the textbook form loses every digit above mode ~10).

    Parameters
    ----------
    i : int
        Mode number, 1-based.
    xi : array_like
        Position(s) x / L in [0, 1].
    derivative : int
        0 to 3.

    Returns
    -------
    ndarray, shape of ``xi``
    """
    if derivative not in (0, 1, 2, 3):
        raise ConfigError(f"derivative: expected 0, 1, 2 or 3, got {derivative!r}")
    b = cantilever_roots(_check_n_modes(i, where="mode number i"))[-1]
    z = b * np.asarray(xi, dtype=float)
    # sigma = (cosh b + cos b) / (sinh b + sin b) and delta = 1 - sigma
    # = (sin b - cos b - e^-b) / (sinh b + sin b), both with e^b / 2 divided out, so
    # nothing overflows or cancels; delta sinh(z) then needs only e^(z - b) with z <= b.
    eb = math.exp(-b)
    den = 1.0 - eb**2 + 2.0 * math.sin(b) * eb  # (sinh b + sin b) / (e^b / 2)
    sigma = (1.0 + eb**2 + 2.0 * math.cos(b) * eb) / den
    g = (math.sin(b) - math.cos(b) - eb) / den  # delta = 2 e^-b g
    d_sinh = g * (np.exp(z - b) - np.exp(-z - b))  # delta sinh(z)
    d_cosh = g * (np.exp(z - b) + np.exp(-z - b))  # delta cosh(z)
    e = np.exp(-z)
    c, s = np.cos(z), np.sin(z)
    # cosh - sigma sinh = e + d_sinh ; sinh - sigma cosh = -e + d_cosh
    if derivative == 0:
        out = (e + d_sinh) - c + sigma * s
    elif derivative == 1:
        out = (-e + d_cosh) + s + sigma * c
    elif derivative == 2:
        out = (e + d_sinh) + c - sigma * s
    else:
        out = (-e + d_cosh) - s - sigma * c
    return out * b**derivative


@dataclass(frozen=True)
class ModalIntegrals:
    """Dimensionless integrals of the first N cantilever modes over xi in [0, 1].

    Attributes
    ----------
    roots : ndarray, (N,)
        beta_i L, roots of cos b cosh b = -1.
    mass : ndarray, (N, N)
        I_ij = int Phi_i Phi_j (identity up to quadrature error, orthonormal modes).
    coupling : ndarray, (N,)
        c_i = int xi Phi_i (equals 2 / (beta_i L)^2 analytically).
    stiffness : ndarray, (N, N)
        K_ij = int Phi_i'' Phi_j'' (diag((beta_i L)^4) up to quadrature error).
    tip : ndarray, (N,)
        Phi_i(1) = 2 (-1)^(i+1).
    n_quad : int
        Number of Gauss-Legendre points used.
    """

    roots: np.ndarray
    mass: np.ndarray
    coupling: np.ndarray
    stiffness: np.ndarray
    tip: np.ndarray
    n_quad: int


def _quad_points(n_modes: int) -> int:
    # Phi_i'' Phi_j'' oscillates like exp(i 2 beta_N xi), 2 beta_N ~ (2N - 1) pi; Gauss-Legendre
    # with n points is exact to machine precision once n exceeds ~ e/4 * (2 beta_N) plus a
    # margin, so 64 + 16 N points is generous (checked in the tests against 128 more points).
    return 64 + 16 * n_modes


def modal_integrals(n_modes: int, n_quad: int | None = None) -> ModalIntegrals:
    """Gauss-Legendre integrals of the dimensionless modes (cached per ``n_modes``).

    Parameters
    ----------
    n_modes : int
        N, number of modes (1..:data:`MAX_MODES`).
    n_quad : int, optional
        Quadrature points; default 64 + 16 N (exact to ~1e-13 relative).

    Returns
    -------
    ModalIntegrals
        Read-only arrays.
    """
    n_modes = _check_n_modes(n_modes)
    if n_quad is None:
        n_quad = _quad_points(n_modes)
    return _modal_integrals(n_modes, whole("n_quad", n_quad, lo=2))


@cache
def _modal_integrals(n_modes: int, n_quad: int) -> ModalIntegrals:
    nodes, weights = np.polynomial.legendre.leggauss(n_quad)
    xi = 0.5 * (nodes + 1.0)
    w = 0.5 * weights
    phi = np.array([mode_shape(i, xi) for i in range(1, n_modes + 1)])
    phi2 = np.array([mode_shape(i, xi, 2) for i in range(1, n_modes + 1)])
    arrays = {
        "roots": np.array(cantilever_roots(n_modes)),
        "mass": (phi * w) @ phi.T,
        "coupling": phi @ (w * xi),
        "stiffness": (phi2 * w) @ phi2.T,
        "tip": np.array([float(mode_shape(i, 1.0)) for i in range(1, n_modes + 1)]),
    }
    for a in arrays.values():
        a.setflags(write=False)
    return ModalIntegrals(**arrays, n_quad=n_quad)


# --- parameters ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class AssumedModesParams:
    """Parameters of the assumed-modes plant, SI units.

    Build it with :meth:`from_design` unless EI has been measured directly.

    Attributes
    ----------
    design : FlexibleLinkParams
        Motor, gearbox, hub and link data (m_link, L_link, J_hub, beta, D_eq); K_st is not used
        by the assumed-modes dynamics (EI replaces it).
    EI : float
        Flexural rigidity of the link [N m^2], > 0.
    rho : float
        Mass per unit length [kg/m], > 0; must equal design.m_link / design.L_link
        (relative tolerance 1e-9), so that the two models share one link mass.
    n_modes : int
        Number N of clamped-free modes, 1..:data:`MAX_MODES` (default 3).
    modal_damping : float
        Viscous damping ratio zeta [-] of each hub-clamped mode, >= 0 (default 0).

    Raises
    ------
    ConfigError
        ``design`` is not a FlexibleLinkParams; EI or rho is not a finite number > 0; rho is
        inconsistent with m_link / L_link; n_modes is not an integer in 1..100;
        modal_damping is not a finite number >= 0.
    """

    design: FlexibleLinkParams
    EI: float
    rho: float
    n_modes: int = 3
    modal_damping: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.design, FlexibleLinkParams):
            raise ConfigError(
                f"design: expected a FlexibleLinkParams, got {type(self.design).__name__}"
            )
        object.__setattr__(self, "EI", _check_real("EI", self.EI, allow_zero=False))
        object.__setattr__(self, "rho", _check_real("rho", self.rho, allow_zero=False))
        object.__setattr__(self, "n_modes", _check_n_modes(self.n_modes))
        object.__setattr__(
            self, "modal_damping", _check_real("modal_damping", self.modal_damping, allow_zero=True)
        )
        expected = self.design.m_link / self.design.L_link
        if abs(self.rho - expected) > _RHO_RTOL * expected:
            raise ConfigError(
                f"rho: must equal design.m_link / design.L_link = {expected!r} kg/m "
                f"(one link mass for both models), got {self.rho!r}; build with "
                "AssumedModesParams.from_design(...) after changing the design parameters"
            )

    @classmethod
    def from_design(
        cls,
        params: FlexibleLinkParams | None = None,
        *,
        n_modes: int = 3,
        stiffness_match: Literal["frequency", "static"] = "frequency",
        modal_damping: float = 0.0,
    ) -> AssumedModesParams:
        """Assumed-modes parameters equivalent to a design-model parameter set.

        rho = m_link / L_link, and EI is chosen from K_st in one of two ways:

        ``"frequency"`` (default)
            The first hub-clamped cantilever frequency (beta_1 L)^2 sqrt(EI / (rho L^4)),
            beta_1 L = 1.8751, equals the design model's hub-clamped frequency
            sqrt(K_st / J_link), J_link = rho L^3 / 3. Hence EI = 3 K_st L / (beta_1 L)^4
            = 0.2427 K_st L. This is how Quanser identifies K_stiff: from the free
            oscillation of the link with the hub held.
        ``"static"``
            A tip force P deflects the tip by P L^3 / (3 EI); with alpha = deflection / L and
            K_st = (P L) / alpha the static stiffness is 3 EI / L, hence EI = K_st L / 3.

        The two EI differ by a factor (beta_1 L)^4 / 9 = 1.374: K_st from a measured frequency
        implies a softer beam than K_st from a static test. Expressed in the tip angle
        alpha = Phi_1(1) eta_1 / L, the first cantilever mode has inertia rho L^3 / 4
        = (3/4) J_link (and stiffness (beta_1 L)^4 EI / (4 L) = 1.030 * 3 EI / L), whereas
        the design model (32) puts the whole J_link on alpha: 4/3 * 1.030 = 1.374.

        Parameters
        ----------
        params : FlexibleLinkParams, optional
            Design parameters (default: Table 1).
        n_modes : int
            N (default 3).
        stiffness_match : {"frequency", "static"}
            How EI is derived from K_st.
        modal_damping : float
            zeta >= 0 (default 0).

        Raises
        ------
        ConfigError
            ``params`` is not a FlexibleLinkParams or ``stiffness_match`` is unknown (and the
            errors of the constructor).
        """
        params = FlexibleLinkParams() if params is None else params
        if not isinstance(params, FlexibleLinkParams):
            raise ConfigError(f"params: expected a FlexibleLinkParams, got {type(params).__name__}")
        L = params.L_link
        rho = params.m_link / L
        if stiffness_match == "frequency":
            b1 = cantilever_roots(1)[0]
            # (b1^2)^2 EI / (rho L^4) = K_st / J_link, J_link = rho L^3 / 3.
            EI = params.K_st * rho * L**4 / (float(link_inertia(params)) * b1**4)
        elif stiffness_match == "static":
            EI = params.K_st * L / 3.0
        else:
            raise ConfigError(
                f"stiffness_match: expected 'frequency' or 'static', got {stiffness_match!r}"
            )
        return cls(design=params, EI=EI, rho=rho, n_modes=n_modes, modal_damping=modal_damping)

    def to_vector(self) -> np.ndarray:
        """Parameters in the order of :data:`AM_PARAM_NAMES`, shape (14,)."""
        return np.concatenate([self.design.to_vector(), [self.EI, self.rho, self.modal_damping]])

    @classmethod
    def from_vector(cls, v: Any, *, n_modes: int = 3) -> AssumedModesParams:
        """Inverse of :meth:`to_vector` (the vector does not carry ``n_modes``)."""
        v = np.asarray(v, dtype=float).ravel()
        if v.size != len(AM_PARAM_NAMES):
            raise ConfigError(
                f"assumed-modes parameter vector: expected {len(AM_PARAM_NAMES)} values "
                f"({', '.join(AM_PARAM_NAMES)}), got {v.size}"
            )
        n = len(PARAM_NAMES)
        return cls(
            design=FlexibleLinkParams.from_vector(v[:n]),
            EI=float(v[n]),
            rho=float(v[n + 1]),
            n_modes=n_modes,
            modal_damping=float(v[n + 2]),
        )


def symbolic_am_params(prefix: str = "p") -> tuple[ca.SX, SimpleNamespace]:
    """A symbolic assumed-modes parameter vector (14,) and a namespace naming its entries."""
    p = ca.SX.sym(prefix, len(AM_PARAM_NAMES))
    return p, SimpleNamespace(**{n: p[i] for i, n in enumerate(AM_PARAM_NAMES)})


# --- symbolic model -----------------------------------------------------------------------


def assumed_modes_terms(q: ca.SX, q_dot: ca.SX, p: Any, n_modes: int) -> LagrangianTerms:
    """Lagrangian terms (M, U, W, F) of the assumed-modes plant, same form as eqs. (30)-(34).

    Parameters
    ----------
    q, q_dot : casadi.SX, (N + 1,)
        (eta_1..eta_N [m], theta [rad]) and their rates.
    p : object
        Anything with the :data:`AM_PARAM_NAMES` attributes (e.g. from
        :func:`symbolic_am_params`).
    n_modes : int
        N.

    Returns
    -------
    LagrangianTerms
        M (N+1, N+1) [kg, kg m, kg m^2 blocks], U [J], W (N+1, 1) [N m / V on theta],
        F (N+1, 1): -C eta_dot [N] on the modes, -D_eq theta_dot [N m] on the hub.
    """
    n = _check_n_modes(n_modes)
    mi = modal_integrals(n)
    L, rho = p.L_link, p.rho
    eta, eta_dot = q[:n], q_dot[:n]
    M_ff = rho * L * ca.DM(mi.mass)
    m_ft = rho * L**2 * ca.DM(mi.coupling)
    J_tot = p.J_hub + rho * L**3 / 3.0
    M = ca.vertcat(ca.horzcat(M_ff, m_ft), ca.horzcat(m_ft.T, J_tot))
    K_ff = p.EI / L**3 * ca.DM(mi.stiffness)
    U = 0.5 * ca.dot(eta, K_ff @ eta)
    # Modal damping on the (orthogonal) hub-clamped modes: c_i = 2 zeta sqrt(k_i m_i).
    c_modal = 2.0 * p.modal_damping * ca.sqrt(ca.diag(K_ff) * ca.diag(M_ff))
    W = ca.vertcat(ca.DM.zeros(n, 1), voltage_to_torque(p))
    F = ca.vertcat(-c_modal * eta_dot, -equivalent_damping(p) * q_dot[n])
    return LagrangianTerms(M=M, U=U, W=W, F=F)


def _state_symbols(n: int) -> tuple[ca.SX, ca.SX, ca.SX]:
    x = ca.SX.sym("x", 2 * n + 2)
    return x, x[: n + 1], x[n + 1 :]


@_cached_per_n_modes
def assumed_modes_matrices(n_modes: int) -> ca.Function:
    """``f(p[14]) -> (M, K, C, W)`` of the assumed-modes plant, derived from its terms.

    M is the mass matrix, K = d^2 U / dq^2, C = -dF/dq_dot (includes D_eq on theta) and W the
    voltage input vector, all (N+1)-square / (N+1, 1), SI. Cached per ``n_modes``.
    """
    n = n_modes
    _, q, q_dot = _state_symbols(n)
    p, ns = symbolic_am_params()
    t = assumed_modes_terms(q, q_dot, ns, n)
    K = ca.hessian(t.U, q)[0]
    C = -ca.jacobian(t.F, q_dot)
    return ca.Function(
        f"flexlink_am{n}_matrices", [p], [t.M, K, C, t.W], ["p"], ["M", "K", "C", "W"]
    )


@_cached_per_n_modes
def assumed_modes_dynamics(n_modes: int) -> ca.Function:
    """The assumed-modes plant as ``f(x[2N+2], V, p[14]) -> xdot[2N+2]``, cached per N.

    x = [eta_1..eta_N, theta, eta_dot_1..eta_dot_N, theta_dot] (SI); V the motor voltage [V];
    p in the order of :data:`AM_PARAM_NAMES` (:meth:`AssumedModesParams.to_vector`). The mass
    matrix is solved symbolically with ``casadi.solve``.
    """
    n = n_modes
    x, q, q_dot = _state_symbols(n)
    V = ca.SX.sym("V")
    p, ns = symbolic_am_params()
    t = assumed_modes_terms(q, q_dot, ns, n)
    q_ddot = ca.solve(t.M, t.W * V + t.F - ca.gradient(t.U, q))
    return ca.Function(
        f"flexlink_am{n}", [x, V, p], [ca.vertcat(q_dot, q_ddot)], ["x", "V", "p"], ["xdot"]
    )


@_cached_per_n_modes
def assumed_modes_energy(n_modes: int) -> ca.Function:
    """``f(x[2N+2], p[14]) -> (E, T, U)``: mechanical energy [J], kinetic and potential parts."""
    n = n_modes
    x, q, q_dot = _state_symbols(n)
    p, ns = symbolic_am_params()
    t = assumed_modes_terms(q, q_dot, ns, n)
    T = 0.5 * ca.dot(q_dot, t.M @ q_dot)
    return ca.Function(
        f"flexlink_am{n}_energy", [x, p], [T + t.U, T, t.U], ["x", "p"], ["E", "T", "U"]
    )


@_cached_per_n_modes
def measure_outputs(n_modes: int) -> ca.Function:
    """``f(x[2N+2], p[14]) -> y[4]``: the design-model state [alpha, theta, alpha_dot, theta_dot].

    alpha = w(L, t) / L = sum_i Phi_i(1) eta_i / L, the tip deflection angle of the paper
    (alpha = tan(D / L) ~ D / L, text before eq. 28). The tip angle is theta + alpha.
    """
    n = n_modes
    x, q, q_dot = _state_symbols(n)
    p, ns = symbolic_am_params()
    tip = ca.DM(modal_integrals(n).tip)
    alpha = ca.dot(tip, q[:n]) / ns.L_link
    alpha_dot = ca.dot(tip, q_dot[:n]) / ns.L_link
    y = ca.vertcat(alpha, q[n], alpha_dot, q_dot[n])
    return ca.Function(f"flexlink_am{n}_measure", [x, p], [y], ["x", "p"], ["y"])


def _check_gauge_position(position: Any) -> float:
    # The curvature of mode 1 vanishes at the free end, so a gauge there cannot be
    # calibrated; beyond 0.9 L the calibration factor exceeds 300 and noise would dominate.
    return real("gauge_position (x/L, from the clamp)", position, lo=0.0, hi=0.9)


def gauge_weights(n_modes: int, position: float = 0.0) -> np.ndarray:
    """What a strain gauge calibrated on mode 1 reads of each mode, per unit tip angle.

    A foil gauge at x_g = position * L measures the surface strain, proportional to the
    curvature w''(x_g) = sum_i Phi_i''(xi_g) eta_i / L^2. Quanser calibrates its gain so
    that it reads the tip deflection of the first mode (1 V per inch, Appendix A), i.e. the
    reading, converted to an angle, is

        alpha_gauge = sum_i [Phi_i''(xi_g) / Phi_1''(xi_g)] Phi_1(1) eta_i / L,

    while the tip angle is alpha = sum_i Phi_i(1) eta_i / L. The weight of mode i relative to
    its tip contribution is g_i = Phi_i''(xi_g) Phi_1(1) / (Phi_1''(xi_g) Phi_i(1)); at the
    clamp Phi_i''(0) = 2 (beta_i L)^2 and Phi_i(1) = 2 (-1)^(i+1), so g = (1, -6.27, 17.55,
    -34.4, ...): the gauge sees the higher modes far more strongly than the tip angle does.

    Returns
    -------
    ndarray, (n_modes,)
        g_i [-]; g_1 = 1.
    """
    n = _check_n_modes(n_modes)
    xi = _check_gauge_position(position)
    tip = modal_integrals(n).tip
    curv = np.array([float(mode_shape(i, xi, 2)) for i in range(1, n + 1)])
    return curv * tip[0] / (curv[0] * tip)


@cache
def _gauge_output(n_modes: int, position: float) -> ca.Function:
    n = n_modes
    x, q, _ = _state_symbols(n)
    p, ns = symbolic_am_params()
    row = ca.DM(gauge_weights(n, position) * modal_integrals(n).tip)
    alpha_g = ca.dot(row, q[:n]) / ns.L_link
    return ca.Function(f"flexlink_am{n}_gauge", [x, p], [alpha_g], ["x", "p"], ["alpha_gauge"])


def gauge_output(n_modes: int, position: float = 0.0) -> ca.Function:
    """``f(x[2N+2], p[14]) -> alpha_gauge``: the tip angle as the calibrated strain gauge
    reads it [rad] (see :func:`gauge_weights`; equal to alpha for N = 1).

    Parameters
    ----------
    n_modes : int
        N, 1..:data:`MAX_MODES`.
    position : float
        Gauge position x/L, 0 (at the clamp, default) to 0.9.
    """
    return _gauge_output(_check_n_modes(n_modes), _check_gauge_position(position))


# --- numeric helpers (all derived from the symbolic functions above) ----------------------


def numeric_matrices(am: AssumedModesParams) -> dict[str, np.ndarray]:
    """Numeric M, K, C, W of :func:`assumed_modes_matrices` for ``am`` (SI, (N+1)-square)."""
    out = assumed_modes_matrices(am.n_modes)(p=am.to_vector())
    return {k: np.array(v, dtype=float) for k, v in out.items()}


@_cached_per_n_modes
def _linearisation(n_modes: int) -> ca.Function:
    """``(p) -> (A, B, C_y)``: the Jacobians of the dynamics and outputs at the origin (the
    model is linear), built once per N (a symbolic Jacobian per plant cost ~9 ms)."""
    n = n_modes
    x = ca.SX.sym("x", 2 * n + 2)
    V = ca.SX.sym("V")
    p, _ = symbolic_am_params()
    xdot = assumed_modes_dynamics(n)(x, V, p)
    y = measure_outputs(n)(x, p)
    xv, origin = ca.vertcat(x, V), ca.SX.zeros(2 * n + 3)
    jac = [ca.jacobian(xdot, x), ca.jacobian(xdot, V), ca.jacobian(y, x)]
    jac = [ca.substitute(j, xv, origin) for j in jac]
    return ca.Function("am_linearisation", [p], jac)


def linearise_assumed_modes(am: AssumedModesParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous-time (A, B, C_y) of the assumed-modes plant (exact: the model is linear).

    Returns
    -------
    A : ndarray, (2N+2, 2N+2)
    B : ndarray, (2N+2, 1)
    C_y : ndarray, (4, 2N+2)
        Maps the state to [alpha, theta, alpha_dot, theta_dot] (:func:`measure_outputs`).
    """
    A, B, Cy = _linearisation(am.n_modes)(am.to_vector())
    return np.array(A, dtype=float), np.array(B, dtype=float), np.array(Cy, dtype=float)


@cache
def _gauge_row_function(n_modes: int, position: float) -> ca.Function:
    """``(p) -> c``, the gauge's row at the origin, built once per (N, position)."""
    n = n_modes
    x = ca.SX.sym("x", 2 * n + 2)
    p, _ = symbolic_am_params()
    row = ca.jacobian(gauge_output(n, position)(x, p), x)
    return ca.Function("gauge_row", [p], [ca.substitute(row, x, ca.SX.zeros(2 * n + 2))])


def gauge_row(am: AssumedModesParams, position: float = 0.0) -> np.ndarray:
    """Row c, (2N+2,), with alpha_gauge = c . x for the state x (:func:`gauge_output`)."""
    f = _gauge_row_function(am.n_modes, _check_gauge_position(position))
    return np.array(f(am.to_vector()), dtype=float).ravel()


def hub_clamped_frequencies(am: AssumedModesParams) -> np.ndarray:
    """Natural frequencies with theta held fixed [rad/s], shape (N,), ascending.

    Exact for the Euler-Bernoulli cantilever at every N (the basis is its eigenbasis):
    (beta_i L)^2 sqrt(EI / (rho L^4)).
    """
    m = numeric_matrices(am)
    n = am.n_modes
    lam = scipy.linalg.eigh(m["K"][:n, :n], m["M"][:n, :n], eigvals_only=True)
    return np.sqrt(np.clip(lam, 0.0, None))


def free_hub_frequencies(am: AssumedModesParams) -> np.ndarray:
    """Nonzero undamped natural frequencies with the hub free [rad/s], shape (N,), ascending.

    The rigid-body mode (zero frequency) is dropped. Rayleigh-Ritz: each is an upper bound on
    the exact value (:func:`exact_free_hub_frequencies`) and decreases as N grows.
    """
    m = numeric_matrices(am)
    lam = scipy.linalg.eigh(m["K"], m["M"], eigvals_only=True)
    return np.sqrt(np.clip(lam[1:], 0.0, None))


def _free_hub_det(b: float, r: float) -> float:
    """Scaled 4x4 frequency determinant of the beam clamped to a free hub (see below)."""
    ch = 1.0 + math.exp(-2.0 * b)  # cosh b / (e^b / 2)
    sh = 1.0 - math.exp(-2.0 * b)  # sinh b / (e^b / 2)
    s = 2.0 * math.exp(-b)  # 1 / (e^b / 2): rows 3 and 4 divided by e^b / 2
    c, sn = math.cos(b), math.sin(b)
    rb3 = r * b**3
    mat = np.array(
        [
            [1.0, 0.0, 1.0, 0.0],  # Y(0) = 0
            [1.0, rb3, -1.0, rb3],  # Y''(0) + r b^4 Y'(0) = 0  (divided by b^2)
            [ch, sh, -c * s, -sn * s],  # Y''(1) = 0
            [sh, ch, sn * s, -c * s],  # Y'''(1) = 0
        ]
    )
    return float(np.linalg.det(mat))


def exact_free_hub_frequencies(am: AssumedModesParams, count: int = 3) -> np.ndarray:
    """First ``count`` nonzero natural frequencies of the exact hub + Euler-Bernoulli beam [rad/s].

    Independent of the assumed-modes matrices: solves the continuous problem
    rho y_tt + EI y'''' = 0 on 0 < x < L, with y the displacement from the fixed frame,

    - y(0) = 0 and y'(0) = theta (link clamped to the hub),
    - J_hub theta_tt = EI y''(0) (no input): from Hamilton's principle, the boundary term of
      delta int EI y''^2 / 2 dx at x = 0 is -EI y''(0) delta y'(0) = -EI y''(0) delta theta,
      so the beam's root bending moment EI y''(0) drives the hub,
    - y''(L) = y'''(L) = 0 (free end).

    With y = Y(xi) exp(i omega t), xi = x / L, b^4 = rho omega^2 L^4 / EI and
    r = J_hub / (rho L^3) the hub condition is Y''(0) + r b^4 Y'(0) = 0 (xi-derivatives).
    Y = A cosh(b xi) + B sinh(b xi) + C cos(b xi) + D sin(b xi) gives a 4x4 determinant in b
    (rows 3-4 scaled by 2 exp(-b) so it stays bounded), whose roots are bracketed on a fine
    grid and refined with :func:`scipy.optimize.brentq`. r -> infinity recovers the cantilever.

    Parameters
    ----------
    am : AssumedModesParams
        Only EI, rho, L_link and J_hub matter.
    count : int
        Number of flexible modes wanted, >= 1.

    Returns
    -------
    ndarray, (count,)
    """
    count = _check_n_modes(count, where="count")
    L, J_hub = am.design.L_link, am.design.J_hub
    r = J_hub / (am.rho * L**3)
    # b_k decreases as the hub inertia grows, from pinned-free (r = 0, tan b = tanh b,
    # b_k ~ (k + 1/4) pi) to clamped-free (r -> infinity, b_k >= 1.875), so every wanted root
    # lies in [1, (count + 1/2) pi]; the grid step ~ pi / 200 is far below the root spacing.
    b_hi = (count + 0.5) * math.pi
    grid = np.linspace(1.0, b_hi, 200 * (count + 1))
    vals = np.array([_free_hub_det(b, r) for b in grid])
    roots = []
    for k in range(grid.size - 1):
        if vals[k] == 0.0:
            roots.append(grid[k])
        elif vals[k] * vals[k + 1] < 0.0:
            roots.append(
                scipy.optimize.brentq(
                    _free_hub_det, grid[k], grid[k + 1], args=(r,), xtol=1e-15, rtol=1e-15
                )
            )
        if len(roots) == count:
            break
    if len(roots) < count:  # pragma: no cover - the bracket argument above guarantees them
        raise SolverError(
            f"count: found only {len(roots)} of {count} roots below b = {b_hi:.3f}; "
            "try a smaller count"
        )
    b = np.array(roots)
    return b**2 * math.sqrt(am.EI / (am.rho * L**4))
