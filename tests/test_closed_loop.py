"""The RK4 closed loop against a matrix exponential and scipy's solve_ivp."""

import math

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from _reference import plant_rhs
from scipy.integrate import solve_ivp

from plant.design_model import linearise
from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.sim.closed_loop import (
    SimulationSpec,
    closed_loop_poles,
    saturate,
    simulate,
    simulate_batch,
    smooth_clamp_error_bound,
)


def test_unsaturated_rk4_equals_matrix_exponential():
    p = FlexibleLinkParams()
    law = cl_law(CLGains(epsilon=20, c0=2.0), p)
    spec = SimulationSpec(theta_d=math.radians(50), duration=2.0, dt=1e-3, v_max=1e9)
    r = simulate(law, p, spec)
    A, B = linearise(p)
    Acl = A + B @ law.K[None, :]
    e0 = np.array([0.0, -spec.theta_d, 0.0, 0.0])
    for k in (1, 250, 1000, 2000):
        e = scipy.linalg.expm(Acl * r.t[k]) @ e0
        # RK4 at 1 ms on a 90 rad/s mode: global error ~ (w dt)^4 w T |e0| ~ 1e-6
        np.testing.assert_allclose(r.x[k] - [0, spec.theta_d, 0, 0], e, atol=2e-6)


@pytest.mark.parametrize(
    ("gains", "dt", "tol"),
    [
        # the clamp's corners cost RK4 its order: ~1e-5 rad at 1 ms, shrinking with dt
        (CLGains(), 1e-3, 2e-5),
        (CLGains(), 2.5e-4, 1e-6),
        (CLGains(epsilon=20, c0=5.0), 1e-3, 2e-5),
    ],
)
@pytest.mark.slow
def test_saturated_rk4_equals_solve_ivp(gains, dt, tol):
    p = FlexibleLinkParams()
    law = cl_law(gains, p)
    spec = SimulationSpec(duration=1.5, dt=dt)
    r = simulate(law, p, spec)

    def rhs(_t, x):
        v = float(np.clip(law.K @ (x - [0, spec.theta_d, 0, 0]), -spec.v_max, spec.v_max))
        return plant_rhs(x, v)

    sol = solve_ivp(
        rhs,
        (0, spec.duration),
        np.zeros(4),
        method="DOP853",
        t_eval=r.t,
        rtol=1e-11,
        atol=1e-12,
        max_step=1e-3,
    )
    assert sol.success
    np.testing.assert_allclose(r.x[:, :2], sol.y[:2].T, atol=tol)
    np.testing.assert_allclose(
        r.v_applied,
        np.clip((sol.y.T - [0, spec.theta_d, 0, 0]) @ law.K, -4.2, 4.2),
        atol=np.abs(law.K).sum() * tol,
    )


def test_voltages_commanded_and_applied():
    r = simulate(cl_law())
    np.testing.assert_allclose(
        r.v_cmd, (r.x - [0, r.spec.theta_d, 0, 0]) @ r_law_K(), rtol=1e-9, atol=1e-9
    )
    np.testing.assert_array_equal(r.v_applied, np.clip(r.v_cmd, -4.2, 4.2))
    assert r.v_cmd[0] == pytest.approx(-cl_law().K[1] * r.spec.theta_d)


def r_law_K():
    return cl_law().K


def test_batch_equals_single_runs():
    laws = [cl_law(CLGains(epsilon=e)) for e in (10, 30)]
    params = [FlexibleLinkParams(), FlexibleLinkParams(K_st=1.3, B_eq=0.015)]
    spec = SimulationSpec(duration=1.0)
    batch = simulate_batch(laws, params, spec)
    for lw, pp, rb in zip(laws, params, batch, strict=True):
        rs = simulate(lw, pp, spec)
        np.testing.assert_allclose(rb.x, rs.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rb.v_cmd, rs.v_cmd, rtol=1e-12, atol=1e-12)


def test_smooth_clamp_error_is_bounded():
    k = 50.0
    v = ca.DM(np.linspace(-20, 20, 40001))
    exact = np.array(saturate(v, 4.2, "exact")).ravel()
    smooth = np.array(saturate(v, 4.2, "smooth", k)).ravel()
    err = np.abs(smooth - exact)
    bound = smooth_clamp_error_bound(k)
    assert err.max() <= bound * (1 + 1e-9)
    assert err.max() > 0.99 * bound  # attained at |v| = v_max
    assert np.all(np.abs(smooth) <= 4.2 + 1e-12)  # never beyond the limit


def test_smooth_clamp_trajectory_close_to_exact():
    law = cl_law(CLGains(epsilon=20, c0=5.0))
    exact = simulate(law, spec=SimulationSpec(clamp="exact"))
    smooth = simulate(law, spec=SimulationSpec(clamp="smooth", smoothness=50.0))
    # 14 mV of torque error at worst moves the tip by well under a tenth of a degree here
    assert np.degrees(np.max(np.abs(exact.tip - smooth.tip))) < 0.1


def test_poles_are_sorted_and_stable_for_paper_gains():
    poles = closed_loop_poles(cl_law())
    assert poles.max_real_part < 0
    assert np.all(np.diff(poles.omega_n) >= -1e-12)
    assert np.all((poles.zeta > 0) & (poles.zeta < 1))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"dt": 0.0}, "dt: must be finite and > 0"),
        ({"dt": -1e-3}, "dt: must be finite"),
        ({"duration": 0.0}, "duration: must be finite and > 0"),
        ({"v_max": 0.0}, "v_max: must be finite and > 0"),
        ({"v_max": math.nan}, "v_max: must be finite"),
        ({"theta_d": 0.0}, "theta_d: must be a finite non-zero"),
        ({"dt": 5.0, "duration": 1.0}, "dt: must be <= duration"),
        ({"clamp": "soft"}, "clamp: expected one of exact, smooth"),
    ],
)
def test_bad_specs(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SimulationSpec(**kwargs)


def test_batch_bad_input():
    with pytest.raises(ConfigError, match="at least one scenario"):
        simulate_batch(cl_law(), [])
    with pytest.raises(ConfigError, match="expected 1 or 2 laws"):
        simulate_batch([cl_law()] * 3, [FlexibleLinkParams()] * 2)


def test_jit_function_compiles_single_output_functions():
    from tuner.sim.native import jit_available, jit_function

    x = ca.SX.sym("x")
    f = ca.Function("square", [x], [x**2])
    g = jit_function(f, "square_jit")
    assert float(g(3.0)) == 9.0
    if jit_available():
        assert g is not f, "a single-output function must be compiled, not returned as is"


def test_simulate_runs_the_one_record_function():
    """simulate, simulate_batch and simulate_records are one record function (issue 21): the
    state record's tip, alpha and commanded voltage are exactly the metrics record's."""
    from tuner.sim.closed_loop import STATE_RECORD_ROWS, record_function, simulate_records

    p = FlexibleLinkParams(K_st=1.3)
    law = cl_law(CLGains(epsilon=20, c0=5.0), p)
    for spec in (SimulationSpec(duration=0.5), SimulationSpec(duration=0.5, clamp="smooth")):
        r = simulate(law, p, spec)
        t, R = simulate_records(law.K, p.to_vector()[None], spec, jit=False)
        np.testing.assert_array_equal(r.t, t)
        np.testing.assert_array_equal(r.tip, R[0, 0])
        np.testing.assert_array_equal(r.alpha, R[0, 1])
        np.testing.assert_array_equal(r.v_cmd, R[0, 2])
        fn = record_function(spec.n_steps, spec.dt, spec.clamp, spec.smoothness, states=True)
        assert fn.size_out(0) == (len(STATE_RECORD_ROWS), spec.n_steps + 1)


def test_compiled_batch_equals_the_virtual_machine():
    laws = [cl_law(CLGains(epsilon=e)) for e in (10, 30)]
    params = [FlexibleLinkParams(), FlexibleLinkParams(K_st=1.3, B_eq=0.015)]
    spec = SimulationSpec(duration=0.5)
    for rc, rv in zip(
        simulate_batch(laws, params, spec, jit=True),
        simulate_batch(laws, params, spec, jit=False, threads=2),
        strict=True,
    ):
        assert rc.label == rv.label
        np.testing.assert_allclose(rc.x, rv.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rc.v_applied, rv.v_applied, rtol=0, atol=1e-11)


def test_compiled_function_evaluates_rows_like_the_virtual_machine():
    """tuner.sim.native.compiled_function: the one C compiler helper (issue 21)."""
    from tuner.sim.native import NATIVE_PREFIX, compiled_function, jit_available

    a, b = ca.SX.sym("a", 3), ca.SX.sym("b", 2)
    c, d = ca.SX.sym("c"), ca.SX.sym("d")
    f = ca.Function("rows_demo", [a, b, c, d], [ca.vertcat(a * c, ca.sin(b) + d)])
    compiled = compiled_function(f)
    if not jit_available():
        assert compiled is None
        return
    A = np.arange(12.0).reshape(4, 3)
    B = np.linspace(-1, 1, 8).reshape(4, 2)
    out = compiled.rows([A, B], [2.0, 0.5])
    assert out.shape == (4, 1, 5)
    for i in range(4):
        ref = np.asarray(f(A[i], B[i], 2.0, 0.5)).ravel()
        np.testing.assert_allclose(out[i, 0], ref, rtol=0, atol=1e-15)
    assert NATIVE_PREFIX == "cltune-native-"
