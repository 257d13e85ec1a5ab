"""Tests of the assumed-modes plant (plant/assumed_modes.py).

Closed forms (cantilever roots and frequencies, modal integrals, static tip stiffness), an
independent cross-check (the exact hub + beam characteristic equation), the N = 1 model against
the design model of eqs. (28)-(33), the work-energy balance along a scipy trajectory, and every
documented ConfigError.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.integrate
from _shared import TABLE1

from plant.assumed_modes import (
    AM_PARAM_NAMES,
    MAX_MODES,
    AssumedModesParams,
    assumed_modes_dynamics,
    assumed_modes_energy,
    cantilever_roots,
    exact_free_hub_frequencies,
    free_hub_frequencies,
    hub_clamped_frequencies,
    linearise_assumed_modes,
    measure_outputs,
    modal_integrals,
    mode_shape,
    numeric_matrices,
)
from plant.design_model import linearise
from plant.errors import ConfigError
from plant.parameters import PARAM_NAMES, FlexibleLinkParams

# Measured (see docs/high_fidelity.md): relative error of the Rayleigh-Ritz free-hub
# frequencies against the exact characteristic equation, modes 1-3, Table 1 parameters:
# 1.0e-3 (N=1), 1.6e-5/2.2e-5 (N=2), 1.8e-6 (N=3), 4.5e-8 (N=5), 1.8e-9 (N=8).
# The bound at N=8 leaves a factor ~5 of margin.
N8_FREE_HUB_RTOL = 1e-8

# Measured: first free-hub frequency of the N=1 assumed-modes model vs the design model
# sqrt(K_st (J_link + J_hub) / (J_link J_hub)) = 35.0995 rad/s, Table 1 parameters:
#   "frequency" match: 34.1971 rad/s, -2.571 %;  "static" match: 40.0791 rad/s, +14.19 %.
# Why they differ with the frequency match: the design model couples the whole link inertia
# J_link to the hub (M_12 = J_link), while the first cantilever mode couples only
# (rho L^2 c_1)^2 / (rho L) = 3 c_1^2 J_link = 12 / (beta_1 L)^4 J_link = 0.9707 J_link;
# with J_link / (J_link + J_hub) = 0.646 that lowers omega by 2.6 %. Tolerance 3 %.
N1_VS_DESIGN_RTOL = 0.03
N1_VS_DESIGN_FREQUENCY = -0.02571
N1_VS_DESIGN_STATIC = 0.14187


def _design_free_hub_frequency(params: FlexibleLinkParams) -> float:
    """Undamped free-hub frequency of the design model, from its linearisation.

    A = [[0, I], [-M^-1 K, -M^-1 D]]; the eigenvalues of M^-1 K are {0, omega^2}.
    """
    A, _ = linearise(params)
    lam = np.sort(np.linalg.eigvals(-A[2:, :2]).real)
    assert abs(lam[0]) < 1e-9 * lam[1]  # the rigid-body mode
    return math.sqrt(lam[1])


# --- mode shapes and integrals ------------------------------------------------------------


def test_cantilever_roots_closed_form():
    roots = cantilever_roots(8)
    assert roots[:3] == pytest.approx([1.8751, 4.6941, 7.8548], abs=1e-4)
    for b in roots:
        assert math.cos(b) * math.cosh(b) == pytest.approx(-1.0, abs=1e-10 * math.cosh(b))
    # Asymptote beta_n L -> (n - 1/2) pi.
    assert roots[-1] == pytest.approx(7.5 * math.pi, abs=1e-9)


def test_stored_cantilever_roots_are_brentqs_to_the_bit():
    import scipy.optimize

    def residual(b: float) -> float:  # cos b cosh b + 1 = 0, divided by cosh b
        return math.cos(b) + 1.0 / math.cosh(b)

    stored = cantilever_roots(6)  # from the table: scipy.optimize not needed
    for i, root in enumerate(stored, start=1):
        bracket = ((i - 1) * math.pi, i * math.pi)
        ref = scipy.optimize.brentq(residual, *bracket, xtol=1e-15, rtol=1e-15)
        assert root == ref
    assert cantilever_roots(9)[:6] == stored  # beyond the table: brentq, the same first roots


def test_mode_shape_stable_form_matches_textbook_and_boundary_conditions():
    xi = np.linspace(0.0, 1.0, 11)
    for i in (1, 2, 3):
        b = cantilever_roots(i)[-1]
        sigma = (math.cosh(b) + math.cos(b)) / (math.sinh(b) + math.sin(b))
        textbook = np.cosh(b * xi) - np.cos(b * xi) - sigma * (np.sinh(b * xi) - np.sin(b * xi))
        np.testing.assert_allclose(mode_shape(i, xi), textbook, atol=1e-12)
    for i in (1, 5, 30):  # clamped at 0, free at 1, even at high mode numbers
        b = cantilever_roots(i)[-1]
        assert abs(mode_shape(i, 0.0)) < 1e-12
        assert abs(mode_shape(i, 0.0, 1)) < 1e-12 * b
        assert abs(mode_shape(i, 1.0, 2)) < 1e-10 * b**2
        assert abs(mode_shape(i, 1.0, 3)) < 1e-10 * b**3
        assert mode_shape(i, 1.0) == pytest.approx(2.0 * (-1) ** (i + 1), abs=1e-12)


@pytest.mark.parametrize("n", [1, 3, 8, 30])
def test_modal_integrals_closed_form_and_quadrature_converged(n):
    mi = modal_integrals(n)
    b = np.asarray(mi.roots)
    np.testing.assert_allclose(mi.mass, np.eye(n), atol=1e-12)
    np.testing.assert_allclose(mi.stiffness / np.outer(b**2, b**2), np.eye(n), atol=1e-12)
    np.testing.assert_allclose(mi.coupling, 2.0 / b**2, atol=1e-12)  # int xi Phi_i = 2 / b_i^2
    finer = modal_integrals(n, mi.n_quad + 128)
    np.testing.assert_allclose(finer.stiffness, mi.stiffness, atol=1e-12 * b[-1] ** 4)
    np.testing.assert_allclose(finer.mass, mi.mass, atol=1e-12)
    assert not mi.mass.flags.writeable  # cached: must not be mutable


def test_numeric_matrices_match_hand_assembled_ones():
    am = AssumedModesParams.from_design(TABLE1, n_modes=3)
    m = numeric_matrices(am)
    L, rho, EI, b = am.design.L_link, am.rho, am.EI, np.array(cantilever_roots(3))
    M = np.zeros((4, 4))
    M[:3, :3] = rho * L * np.eye(3)
    M[:3, 3] = M[3, :3] = rho * L**2 * 2.0 / b**2
    M[3, 3] = am.design.J_hub + rho * L**3 / 3.0
    np.testing.assert_allclose(m["M"], M, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(m["K"], np.diag([*(EI / L**3 * b**4), 0.0]), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(m["C"], np.diag([0.0, 0.0, 0.0, am.design.D_eq]), atol=1e-15)
    np.testing.assert_allclose(m["W"].ravel(), [0.0, 0.0, 0.0, am.design.beta], rtol=1e-15)
    assert M[3, 3] == pytest.approx(am.design.J_hub + am.design.J_link, rel=1e-12)


# --- frequencies --------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_hub_clamped_frequencies_exact_at_every_n(n):
    # The basis is the exact clamped-free eigenbasis, so with theta held the Ritz problem is
    # already diagonal: the frequencies are exact at every N, not just in the limit.
    am = AssumedModesParams.from_design(TABLE1, n_modes=n)
    scale = math.sqrt(am.EI / (am.rho * am.design.L_link**4))
    k = min(n, 3)
    expected = np.array(cantilever_roots(k)) ** 2 * scale
    np.testing.assert_allclose(hub_clamped_frequencies(am)[:k], expected, rtol=1e-12)


def test_frequency_match_reproduces_design_hub_clamped_frequency():
    am = AssumedModesParams.from_design(TABLE1, stiffness_match="frequency")
    assert hub_clamped_frequencies(am)[0] == pytest.approx(
        math.sqrt(TABLE1.K_st / TABLE1.J_link), rel=1e-12
    )
    assert am.EI == pytest.approx(3.0 * TABLE1.K_st * TABLE1.L_link / 1.8751040687**4, rel=1e-9)
    static = AssumedModesParams.from_design(TABLE1, stiffness_match="static")
    assert static.EI == pytest.approx(TABLE1.K_st * TABLE1.L_link / 3.0, rel=1e-15)


def test_exact_characteristic_equation_limits():
    am = AssumedModesParams.from_design(TABLE1)
    scale = math.sqrt(am.EI / (am.rho * am.design.L_link**4))
    # Huge hub inertia: the hub is effectively clamped -> cantilever roots.
    heavy = dataclasses.replace(am, design=dataclasses.replace(TABLE1, J_hub=1e6))
    np.testing.assert_allclose(
        exact_free_hub_frequencies(heavy, 3), np.array(cantilever_roots(3)) ** 2 * scale, rtol=1e-7
    )
    # Tiny hub inertia: pinned-free beam, tan b = tanh b -> 3.9266, 7.0686.
    light = dataclasses.replace(am, design=dataclasses.replace(TABLE1, J_hub=1e-12))
    b = np.sqrt(exact_free_hub_frequencies(light, 2) / scale)
    np.testing.assert_allclose(b, [3.926602, 7.068583], atol=1e-5)
    np.testing.assert_allclose(np.tan(b), np.tanh(b), atol=1e-5)


@pytest.mark.parametrize("match", ["frequency", "static"])
def test_free_hub_frequencies_converge_from_above_to_exact(match):
    exact = exact_free_hub_frequencies(
        AssumedModesParams.from_design(TABLE1, stiffness_match=match), 3
    )
    previous = np.full(3, np.inf)
    for n in range(1, 9):
        am = AssumedModesParams.from_design(TABLE1, n_modes=n, stiffness_match=match)
        w = free_hub_frequencies(am)[:3]
        k = w.size
        # Rayleigh-Ritz with nested bases: upper bounds, non-increasing in N.
        assert np.all(w >= exact[:k] * (1 - 1e-12))
        assert np.all(w <= previous[:k] * (1 + 1e-12))
        previous[:k] = w
    np.testing.assert_allclose(previous, exact, rtol=N8_FREE_HUB_RTOL)


def test_free_hub_frequencies_agree_with_linearisation():
    am = AssumedModesParams.from_design(TABLE1, n_modes=3, modal_damping=0.0)
    A, B, Cy = linearise_assumed_modes(am)
    n = am.n_modes
    lam = np.sort(np.linalg.eigvals(-A[n + 1 :, : n + 1]).real)
    np.testing.assert_allclose(np.sqrt(lam[1:]), free_hub_frequencies(am), rtol=1e-10)
    assert B.shape == (2 * n + 2, 1)
    assert Cy.shape == (4, 2 * n + 2)


@pytest.mark.parametrize(
    ("match", "measured"),
    [("frequency", N1_VS_DESIGN_FREQUENCY), ("static", N1_VS_DESIGN_STATIC)],
)
def test_n1_free_hub_frequency_vs_design_model(match, measured):
    design = _design_free_hub_frequency(TABLE1)
    assert design == pytest.approx(
        math.sqrt(TABLE1.K_st * (TABLE1.J_link + TABLE1.J_hub) / (TABLE1.J_link * TABLE1.J_hub)),
        rel=1e-12,
    )
    am = AssumedModesParams.from_design(TABLE1, n_modes=1, stiffness_match=match)
    rel = free_hub_frequencies(am)[0] / design - 1.0
    assert rel == pytest.approx(measured, abs=5e-5)
    if match == "frequency":
        assert abs(rel) < N1_VS_DESIGN_RTOL
        # The closed form of the explanation above.
        r = TABLE1.J_link / (TABLE1.J_link + TABLE1.J_hub)
        c = 12.0 / cantilever_roots(1)[0] ** 4
        assert rel == pytest.approx(math.sqrt((1 - r) / (1 - c * r)) - 1, rel=1e-9)


@pytest.mark.parametrize("n", [1, 3, 8])
def test_static_tip_stiffness_converges_to_3EI_over_L(n):
    # Hub held, tip force P: K_eff = P L / (delta / L); Euler-Bernoulli gives 3 EI / L.
    # Ritz is stiffer (from above); with the "static" match 3 EI / L = K_st.
    am = AssumedModesParams.from_design(TABLE1, n_modes=n, stiffness_match="static")
    m = numeric_matrices(am)
    tip = modal_integrals(n).tip
    L, P = am.design.L_link, 1.0
    eta = np.linalg.solve(m["K"][:n, :n], P * tip)
    k_eff = P * L / (tip @ eta / L)
    assert k_eff >= TABLE1.K_st
    assert k_eff == pytest.approx(TABLE1.K_st, rel={1: 0.031, 3: 0.0015, 8: 1e-4}[n])


# --- dynamics, outputs, energy ------------------------------------------------------------


def test_measure_outputs_tip_angle():
    am = AssumedModesParams.from_design(TABLE1, n_modes=3)
    x = np.array([1e-3, 2e-3, -5e-4, 0.3, 0.1, 0.0, 0.0, -2.0])
    y = np.array(measure_outputs(3)(x, am.to_vector())).ravel()
    L = TABLE1.L_link
    xi = 1.0
    w_tip = sum(mode_shape(i + 1, xi) * x[i] for i in range(3))
    np.testing.assert_allclose(y, [w_tip / L, 0.3, 2.0 * 0.1 / L, -2.0], rtol=1e-13)
    assert y[0] == pytest.approx((2e-3 - 4e-3 - 1e-3) / L, rel=1e-12)


def test_dynamics_function_is_cached_and_named():
    f = assumed_modes_dynamics(4)
    assert f is assumed_modes_dynamics(4)
    assert f.name_in() == ["x", "V", "p"]
    assert f.name_out() == ["xdot"]
    assert f.size_in(0) == (10, 1)
    assert f.size_in(2) == (len(AM_PARAM_NAMES), 1)


def _simulate_with_work(am, x0, voltage, t_end):
    """Integrate the AM model plus the hub work and the modal dissipation (scipy DOP853)."""
    n = am.n_modes
    f = assumed_modes_dynamics(n)
    pv = am.to_vector()
    beta, D_eq = am.design.beta, am.design.D_eq
    # Independent modal damping coefficients: 2 zeta omega_i m_i, m_i = rho L.
    c_modal = 2.0 * am.modal_damping * hub_clamped_frequencies(am) * am.rho * am.design.L_link

    def rhs(t, z):
        x = z[:-2]
        V = voltage(t)
        theta_dot, eta_dot = x[-1], x[n + 1 : 2 * n + 1]
        xdot = np.array(f(x, V, pv)).ravel()
        hub_power = beta * V * theta_dot - D_eq * theta_dot**2
        return np.concatenate([xdot, [hub_power, -c_modal @ eta_dot**2]])

    t_eval = np.linspace(0.0, t_end, 41)
    sol = scipy.integrate.solve_ivp(
        rhs, (0.0, t_end), np.concatenate([x0, [0.0, 0.0]]), method="DOP853",
        rtol=1e-11, atol=1e-13, t_eval=t_eval,
    )  # fmt: skip
    assert sol.success, sol.message
    energy = assumed_modes_energy(n)
    E = np.array([float(energy(sol.y[:-2, k], pv)[0]) for k in range(t_eval.size)])
    return E, sol.y[-2], sol.y[-1]


@pytest.mark.parametrize("n", [1, 3])
@pytest.mark.slow
def test_work_energy_balance_undamped_modes(n):
    # dE/dt = beta V theta_dot - D_eq theta_dot^2 exactly (zeta = 0), so
    # E(t) - E(0) = int (beta V theta_dot - D_eq theta_dot^2) dt along the trajectory.
    # Measured residual: 3e-13 (N=1), 2e-15 (N=3) of the energy scale; tested at 1e-9.
    am = AssumedModesParams.from_design(TABLE1, n_modes=n, modal_damping=0.0)
    x0 = np.zeros(2 * n + 2)
    x0[0], x0[n], x0[-1] = 0.01, 0.2, 1.5
    E, W_hub, W_modal = _simulate_with_work(am, x0, lambda t: 3.0 * math.sin(7.0 * t), 1.0)
    assert np.all(W_modal == 0.0)
    scale = np.max(np.abs(E)) + np.max(np.abs(W_hub))
    np.testing.assert_allclose(E - E[0], W_hub, atol=1e-9 * scale)
    assert np.ptp(E) > 1e-3 * scale  # the balance is not trivially satisfied


@pytest.mark.slow
def test_work_energy_balance_with_modal_damping():
    am = AssumedModesParams.from_design(TABLE1, n_modes=2, modal_damping=0.05)
    x0 = np.array([0.01, -0.002, 0.0, 0.0, 0.0, 0.0])
    E, W_hub, W_modal = _simulate_with_work(am, x0, lambda t: 0.0, 0.5)
    # Measured residual 1e-11 of the energy scale; tested at 1e-9.
    scale = np.max(np.abs(E))
    np.testing.assert_allclose(E - E[0], W_hub + W_modal, atol=1e-9 * scale)
    assert W_modal[-1] < -0.1 * E[0]  # the modal damping does dissipate


# --- parameters and errors ----------------------------------------------------------------


def test_vector_round_trip_and_order():
    am = AssumedModesParams.from_design(TABLE1, n_modes=5, modal_damping=0.02)
    v = am.to_vector()
    assert v.shape == (14,)
    assert AM_PARAM_NAMES[: len(PARAM_NAMES)] == PARAM_NAMES
    assert AM_PARAM_NAMES[-3:] == ("EI", "rho", "modal_damping")
    assert AssumedModesParams.from_vector(v, n_modes=5) == am
    assert am.rho == pytest.approx(TABLE1.m_link / TABLE1.L_link)


def _base():
    return AssumedModesParams.from_design(TABLE1)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"design": {"m_link": 0.065}}, r"design: expected a FlexibleLinkParams"),
        ({"EI": 0.0}, r"EI: must be finite and > 0"),
        ({"EI": -1.0}, r"EI: must be finite and > 0"),
        ({"EI": float("nan")}, r"EI: must be finite and > 0"),
        ({"EI": "0.17"}, r"EI: expected a real number"),
        ({"rho": 0.0}, r"rho: must be finite and > 0"),
        ({"rho": float("inf")}, r"rho: must be finite and > 0"),
        ({"rho": 0.2}, r"rho: must equal design.m_link / design.L_link"),
        ({"n_modes": 0}, r"n_modes: expected a whole number between 1 and 100"),
        ({"n_modes": MAX_MODES + 1}, r"n_modes: expected a whole number between 1 and 100"),
        ({"n_modes": 2.0}, r"n_modes: expected a whole number"),
        ({"n_modes": True}, r"n_modes: expected a whole number"),
        ({"modal_damping": -0.01}, r"modal_damping: must be finite and >= 0"),
        ({"modal_damping": float("inf")}, r"modal_damping: must be finite and >= 0"),
        ({"modal_damping": None}, r"modal_damping: expected a real number"),
    ],
)
def test_params_validation_errors(change, match):
    with pytest.raises(ConfigError, match=match):
        dataclasses.replace(_base(), **change)


def test_replacing_design_without_rho_is_refused():
    heavier = dataclasses.replace(TABLE1, m_link=0.08)
    with pytest.raises(ConfigError, match=r"rho: must equal .*AssumedModesParams.from_design"):
        dataclasses.replace(_base(), design=heavier)
    assert AssumedModesParams.from_design(heavier).rho == pytest.approx(0.08 / TABLE1.L_link)


def test_from_design_errors():
    with pytest.raises(ConfigError, match=r"stiffness_match: expected 'frequency' or 'static'"):
        AssumedModesParams.from_design(TABLE1, stiffness_match="dynamic")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"params: expected a FlexibleLinkParams"):
        AssumedModesParams.from_design({"K_st": 1.66})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"n_modes: expected a whole number between 1 and 100"):
        AssumedModesParams.from_design(TABLE1, n_modes=0)
    with pytest.raises(ConfigError, match=r"modal_damping: must be finite and >= 0"):
        AssumedModesParams.from_design(TABLE1, modal_damping=-1.0)


def test_function_argument_errors():
    with pytest.raises(ConfigError, match=r"assumed-modes parameter vector: expected 14 values"):
        AssumedModesParams.from_vector(np.zeros(11))
    with pytest.raises(ConfigError, match=r"n_modes: expected a whole number between 1 and 100"):
        assumed_modes_dynamics(0)
    with pytest.raises(ConfigError, match=r"n_modes: expected a whole number"):
        modal_integrals(1.5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"n_quad: expected a whole number >= 2"):
        modal_integrals(3, n_quad=1)
    # The per-N caches validate first: 1.0 / True must not return the cached N = 1 objects.
    assumed_modes_dynamics(1)
    modal_integrals(1)
    with pytest.raises(ConfigError, match=r"n_modes: expected a whole number"):
        assumed_modes_dynamics(True)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"n_modes: expected a whole number"):
        modal_integrals(1.0)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"n_modes: expected a whole number"):
        cantilever_roots(1.0)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"derivative: expected 0, 1, 2 or 3"):
        mode_shape(1, 0.5, derivative=4)
    with pytest.raises(ConfigError, match=r"mode number i: expected a whole number between 1 and"):
        mode_shape(0, 0.5)
    with pytest.raises(ConfigError, match=r"count: expected a whole number between 1 and 100"):
        exact_free_hub_frequencies(_base(), 0)
