"""The CL law against the method: matching, energy decay, Hessian (39) and (40)."""

import math

import casadi as ca
import numpy as np
import pytest
from _reference import D_EQ, hessian_39, plant_qdd, shaped_terms
from _shared import TABLE1
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from plant.errors import ConfigError, GainsError
from plant.parameters import FlexibleLinkParams
from tuner.control.cl_gains import PAPER_GAINS, CLGains, positivity_violations
from tuner.control.cl_law import cl_construction, cl_energy_function, cl_gain_function, cl_law
from tuner.sim.closed_loop import SimulationSpec, simulate


def random_valid_gains(rng):
    while True:
        a1, a3 = rng.uniform(1, 200, size=2)
        a2 = rng.uniform(-a1 + 0.5, a1)
        if a1 * a3 - a2**2 > 1 and a1 + a2 > 0.1:
            return CLGains(
                a1=a1, a2=a2, a3=a3, epsilon=rng.uniform(0.5, 60), c0=rng.uniform(0.01, 5)
            )


def test_law_matches_the_shaped_system():
    """Plant (32)-(33) under V gives the same q'' as M_hat q'' + dU_hat/dq = W_hat u_hat."""
    rng = np.random.default_rng(1)
    p = TABLE1
    f = cl_construction("compensate")
    law_fn = ca.Function("v", [f.e, f.g, f.p], [f.V])
    for _ in range(25):
        g = random_valid_gains(rng)
        e = rng.normal(size=4)
        theta_d = rng.normal()
        x = e + np.array([0, theta_d, 0, 0])
        V = float(law_fn(e, g.to_vector(), p.to_vector()))
        qdd_plant = plant_qdd(x, V)
        t = shaped_terms(e, g.a1, g.a2, g.a3, g.epsilon, g.c0)
        qdd_shaped = t["M_hat_inv"] @ (t["W_hat"] * t["u_hat"] - t["grad_U_hat"])
        np.testing.assert_allclose(qdd_plant, qdd_shaped, rtol=1e-9, atol=1e-9)


def test_keep_friction_leaves_d_eq_acting():
    rng = np.random.default_rng(2)
    p = TABLE1
    for _ in range(10):
        g = random_valid_gains(rng)
        e = rng.normal(size=4)
        V = float(cl_law(g, p, "keep").K @ e)
        t = shaped_terms(e, g.a1, g.a2, g.a3, g.epsilon, g.c0)
        qdd_shaped = t["M_hat_inv"] @ (t["W_hat"] * t["u_hat"] - t["grad_U_hat"])
        # the uncancelled friction torque -D_eq theta_dot accelerates the plant by M^{-1} F
        friction_only = plant_qdd(np.array([0, 0, 0, e[3]]), 0.0)
        np.testing.assert_allclose(plant_qdd(e, V), qdd_shaped + friction_only, atol=1e-9)


def test_accelerations_cancel_in_eq_23():
    c = cl_construction("compensate")
    fn = ca.Function("v_qdd", [c.e, c.qdd, c.g, c.p], [c.V_with_qdd])
    rng = np.random.default_rng(3)
    e = rng.normal(size=4)
    p = TABLE1.to_vector()
    vals = [float(fn(e, rng.normal(size=2) * 100, PAPER_GAINS.to_vector(), p)) for _ in range(5)]
    assert np.ptp(vals) < 1e-9 * max(1.0, abs(vals[0]))


def test_law_is_linear_and_equals_k():
    rng = np.random.default_rng(4)
    p = TABLE1
    c = cl_construction("compensate")
    fn = ca.Function("v", [c.e, c.g, c.p], [c.V])
    K = cl_law(PAPER_GAINS, p).K
    for _ in range(10):
        e = rng.normal(size=4)
        v = float(fn(e, PAPER_GAINS.to_vector(), p.to_vector()))
        assert v == pytest.approx(float(K @ e), rel=1e-12, abs=1e-12)
    H = ca.hessian(c.V, c.e)[0]
    assert np.all(
        np.array(
            ca.Function("h", [c.e, c.g, c.p], [H])(
                rng.normal(size=4), PAPER_GAINS.to_vector(), p.to_vector()
            )
        )
        == 0
    )


def test_paper_k_closed_form_and_friction_difference():
    p = TABLE1
    Kc = cl_law(PAPER_GAINS, p, "compensate").K
    Kk = cl_law(PAPER_GAINS, p, "keep").K
    d = 108 * 101 - 100**2
    assert Kc[1] == pytest.approx(-30 * p.J_hub * d / (p.beta * 8), rel=1e-12)
    np.testing.assert_allclose(Kc - Kk, [0, 0, 0, D_EQ / p.beta], atol=1e-12)
    g = cl_gain_function("compensate")
    np.testing.assert_allclose(np.array(g(PAPER_GAINS.to_vector(), p.to_vector())).ravel(), Kc)


@pytest.mark.slow
def test_shaped_energy_decays_at_minus_c0_wu_squared():
    """Unsaturated: E_hat(T) - E_hat(0) = -int c0 (W_hat^T q_dot)^2 dt, E_hat non-increasing."""
    g = CLGains(epsilon=20, c0=1.0)
    p = TABLE1
    spec = SimulationSpec(theta_d=math.radians(5), duration=2.0, dt=2e-4, v_max=1e6)
    r = simulate(cl_law(g, p), p, spec)
    e = r.x - np.array([0, spec.theta_d, 0, 0])
    energy = cl_energy_function()
    E = np.array([float(energy(ek, g.to_vector(), p.to_vector())[0]) for ek in e])
    w_hat = shaped_terms(e[0], g.a1, g.a2, g.a3, g.epsilon, g.c0)["W_hat"]
    rate = -g.c0 * (e[:, 2:] @ w_hat) ** 2
    dissipated = np.sum(0.5 * (rate[1:] + rate[:-1]) * np.diff(r.t))
    assert E[-1] - E[0] == pytest.approx(dissipated, rel=1e-5)
    assert np.all(np.diff(E) <= 1e-12 * E[0])
    assert E[-1] < 0.5 * E[0]


def test_energy_hessian_is_eq_39():
    rng = np.random.default_rng(5)
    p = TABLE1.to_vector()
    for _ in range(10):
        g = random_valid_gains(rng)
        H = np.array(cl_energy_function()(np.zeros(4), g.to_vector(), p)[1])
        np.testing.assert_allclose(H, hessian_39(g.a1, g.a2, g.a3, g.epsilon), rtol=1e-10)


@settings(max_examples=300, deadline=None)
@given(
    a1=st.floats(-50, 200), a2=st.floats(-200, 200), a3=st.floats(-50, 200), eps=st.floats(-10, 60)
)
@pytest.mark.slow
def test_hessian_positive_definite_exactly_when_40_holds(a1, a2, a3, eps):
    s, d = a1 + a2, a1 * a3 - a2**2
    # stay away from the boundaries, where definiteness is decided by rounding
    assume(
        abs(s) > 1e-2 and abs(d) > 1e-2 and abs(a1) > 1e-2 and abs(a3) > 1e-2 and abs(eps) > 1e-2
    )
    H = np.array(cl_energy_function()(np.zeros(4), [a1, a2, a3, eps, 1.0], TABLE1.to_vector())[1])
    pd = bool(np.all(np.linalg.eigvalsh(0.5 * (H + H.T)) > 0))
    holds_40 = a1 > 0 and a3 > 0 and eps > 0 and s > 0 and d > 0
    assert pd == holds_40
    assert (positivity_violations(a1, a2, a3, eps, 1.0) == []) == holds_40


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"a1": -1.0}, r"a1 > 0"),
        ({"a3": -1.0, "a2": 0.0}, r"a3 > 0"),
        ({"epsilon": 0.0}, r"epsilon > 0"),
        ({"a2": -200.0}, r"a1 \+ a2 > 0"),
        ({"a2": 105.0}, r"a1\*a3 - a2\^2 > 0"),
        ({"c0": 0.0}, r"c0 > 0"),
        ({"c0": -0.1}, r"c0 > 0 \(got -0.1\)"),
    ],
)
def test_gains_violating_40_are_refused(changes, match):
    with pytest.raises(GainsError, match=match):
        PAPER_GAINS.replace(**changes)


def test_non_numeric_gains_are_refused():
    with pytest.raises(ConfigError, match="epsilon: must be finite"):
        CLGains(epsilon=math.inf)
    with pytest.raises(ConfigError, match="a1: expected a real number"):
        CLGains(a1="108")
    with pytest.raises(ConfigError, match="friction: expected one of compensate, keep"):
        cl_law(PAPER_GAINS, friction="cancel")


def test_positivity_of_huge_gains_is_a_violation_not_an_overflow(cli, tmp_path):
    """a2 = 1e200: a2^2 overflows a float; (40) must report it violated, not raise."""
    got = positivity_violations(a1=108.0, a2=1e200, a3=101.0, epsilon=30.0, c0=0.2)
    assert got == ["a1*a3 - a2^2 > 0 (got -inf)"]
    code, _, err = cli(["simulate", "--a2", "1e200", "--out", str(tmp_path / "s")])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--a2: must be finite and in [-1e+06, 1e+06], got 1e+200" in err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("friction", ["compensate", "keep"])
def test_closed_form_K_is_the_casadi_law(friction):
    """cl_closed_form.cl_gain_row (numpy, for the runtime controller) is K of eq. (23) built in
    CasADi, on random gains satisfying (40) and several plants, to 1e-10 relative."""
    from tuner.control.cl_closed_form import cl_gain_row

    rng = np.random.default_rng(7)
    nominal = TABLE1
    for _ in range(12):
        v = nominal.to_vector() * rng.uniform(0.5, 2.0, 11)
        scaled = dict(zip(nominal.to_dict(), v.tolist(), strict=True))
        params = FlexibleLinkParams(
            **{k: min(x, 1.0) if k.startswith("eta") else x for k, x in scaled.items()}
        )
        for _ in range(20):
            g = random_valid_gains(rng)
            want = cl_law(g, params, friction).K
            got = cl_gain_row(g, params, friction)
            np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.max(np.abs(want)))
