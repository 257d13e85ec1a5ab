"""The sampled N-mode loop model (tuner.sim.sampled_loop), cross-checked independently.

- the strain gauge's mode weights against the curvature at the root computed by hand;
- the exact ZOH discretisation against a fine classic RK4 of the continuous plant;
- the batched numpy loop against plant.hifi_sim's sample-by-sample loop (ideal sensors);
- the forward sensitivities of the loop's signals against CasADi's AD of the same loop;
- the eigenvalue-perturbation gradient of the smoothed decay rate against differences.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from _shared import STEP, TABLE1, UNSTABLE

from plant.assumed_modes import AssumedModesParams, gauge_weights, linearise_assumed_modes
from plant.errors import ConfigError
from plant.uncertainty import Scenario, UncertaintyBox
from tuner.sim.hifi_loop import simulate_high_fidelity
from tuner.sim.sampled_loop import (
    ROW_ALPHA,
    ROW_TIP,
    ROW_VOLTS,
    SENSITIVITY_ROWS,
    BufferedFunction,
    LoopModel,
    discretise,
    discretise_sets,
    scenario_columns,
    sensitivity_function,
    simulate_sampled,
    smooth_decay_rate,
    spectral_radius,
    stability_check,
    trajectory_function,
)


def test_gauge_weights_match_the_root_curvature_by_hand() -> None:
    # Phi_i''(0) = 2 (beta_i L)^2 and Phi_i(1) = 2 (-1)^(i+1) for the clamped-free modes;
    # roots of cos b cosh b = -1 typed from a table.
    b = np.array([1.8751040687, 4.6940911330, 7.8547574382])
    curvature = 2.0 * b**2
    tip = 2.0 * np.array([1.0, -1.0, 1.0])
    expected = curvature / curvature[0] * tip[0] / tip
    np.testing.assert_allclose(gauge_weights(3), expected, rtol=1e-9)
    assert gauge_weights(3)[1] == pytest.approx(-6.27, abs=0.01)
    assert gauge_weights(3)[2] == pytest.approx(17.55, abs=0.01)
    assert gauge_weights(1, 0.3) == pytest.approx([1.0])


@pytest.mark.parametrize("position", [-0.1, 0.95, math.nan, "0"])
def test_gauge_outside_the_link_is_refused(position) -> None:
    with pytest.raises(ConfigError, match=r"gauge_position"):
        gauge_weights(3, position)
    with pytest.raises(ConfigError, match=r"loop.gauge_position"):
        LoopModel(gauge_position=position)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"n_modes": 0}, r"loop.n_modes: expected a whole number between 1 and 10"),
        ({"n_modes": 11}, r"loop.n_modes: expected a whole number between 1 and 10"),
        ({"rate_hz": 80.0}, r"loop.filter_cutoff_hz: must be below the Nyquist frequency"),
        ({"delay_samples": 2}, r"loop.delay_samples: expected 0 or 1"),
        ({"alpha_source": "camera"}, r"loop.alpha_source: expected one of gauge, tip"),
    ],
)
def test_bad_loop_models_are_refused(changes, match) -> None:
    with pytest.raises(ConfigError, match=match):
        LoopModel(**changes)


def _rk4_step(A: np.ndarray, B: np.ndarray, x: np.ndarray, v: float, T: float, n: int):
    h = T / n
    for _ in range(n):
        k1 = A @ x + B * v
        k2 = A @ (x + h / 2 * k1) + B * v
        k3 = A @ (x + h / 2 * k2) + B * v
        k4 = A @ (x + h * k3) + B * v
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_exact_discretisation_matches_a_fine_rk4() -> None:
    loop = LoopModel()
    sc = Scenario(params=TABLE1, modal_damping=0.01)
    plants = discretise([sc], loop)
    am = AssumedModesParams.from_design(TABLE1, n_modes=3, modal_damping=0.01)
    A, B, _ = linearise_assumed_modes(am)
    B = B.ravel()
    nx = A.shape[0]
    rng = np.random.default_rng(3)
    for _ in range(3):
        x0 = rng.normal(size=nx) * 1e-2
        v = float(rng.normal())
        xi = np.concatenate([x0, np.zeros(plants.n_states - nx)])
        exact = plants.F[0] @ xi + plants.G[0] * v
        ref = _rk4_step(A, B, x0, v, loop.dt, 200)
        np.testing.assert_allclose(exact[:nx], ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("delay", [0, 1])
def test_batched_loop_equals_the_sample_by_sample_hifi_loop(delay) -> None:
    loop = LoopModel(delay_samples=delay)
    sc = Scenario(params=TABLE1, modal_damping=0.015, gauge_gain=1.04)
    K = np.array([76.349, -4.8, 0.339, -2.14])
    rec = simulate_sampled(K, discretise([sc], loop), theta_d=STEP, duration=1.0, v_max=4.2)
    spec = loop.hifi_spec(sc)
    h = simulate_high_fidelity(
        K, spec.plant_params(TABLE1), theta_d=STEP, duration=1.0, v_max=4.2, spec=spec
    )
    np.testing.assert_allclose(rec.tip[0], h.tip, atol=1e-12)
    np.testing.assert_allclose(rec.alpha_meas[0], h.alpha_meas, atol=1e-12)
    np.testing.assert_allclose(rec.v_cmd[0], h.v_cmd, atol=1e-9)


@pytest.mark.slow
def test_forward_sensitivities_match_casadi_ad() -> None:
    """Tip, true alpha and commanded voltage of every scenario, and their K-derivatives, from
    the forward sensitivities against CasADi's AD of the same loop (trajectory_function)."""
    loop = LoopModel()
    plants = discretise(UncertaintyBox.default().sample_scenarios(3, seed=2), loop)
    K0 = np.array([76.349, -4.8, 0.339, -2.14])
    n, m = round(1.0 / loop.dt), plants.n_states
    fn = BufferedFunction(sensitivity_function(plants, n, 50.0), (3, n + 1, SENSITIVITY_ROWS), 3)
    Y = fn(K0, STEP, 4.2)  # (S, n+1, 20)
    traj = trajectory_function(m, n, "smooth", 50.0)
    Ks = ca.MX.sym("K", 4)
    cols = scenario_columns(plants)
    for s in range(3):
        F, G, Ce, rows = np.split(cols[:, s], np.cumsum([m * m, m, 4 * m]))
        signals = traj(ca.DM.zeros(m), Ks, F, G, Ce, rows, STEP, 4.2)
        for row, sig in zip((ROW_TIP, ROW_ALPHA, ROW_VOLTS), signals, strict=True):
            val, jac = (
                np.array(v) for v in ca.Function("f", [Ks], [sig.T, ca.jacobian(sig.T, Ks)])(K0)
            )
            np.testing.assert_allclose(Y[s, :, row], val.ravel(), rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(Y[s, :, row + 1 : row + 5], jac, rtol=1e-8, atol=1e-10)


def test_decay_rate_gradient_matches_central_differences() -> None:
    plants = discretise(UncertaintyBox.default().sample_scenarios(4, seed=5), LoopModel())
    K0 = np.array([76.349, -4.8, 0.339, -2.14])
    _, ds = smooth_decay_rate(K0, plants)
    h = 1e-6
    fd = np.column_stack(
        [
            (smooth_decay_rate(K0 + h * e, plants)[0] - smooth_decay_rate(K0 - h * e, plants)[0])
            / (2 * h)
            for e in np.eye(4)
        ]
    )
    np.testing.assert_allclose(ds, fd, rtol=1e-4, atol=1e-5)
    # the smooth rate bounds the exact slowest rate from above, within ln(m) / sharpness
    s, _ = smooth_decay_rate(K0, plants)
    exact = np.log(spectral_radius(K0, plants)) * 1000.0
    assert np.all(s >= exact - 1e-9)
    assert np.all(s <= exact + math.log(plants.n_states) / 20.0 + 1e-9)


def test_the_old_default_gains_fail_the_check_and_lqr_passes() -> None:
    from tuner.control.baselines import lqr_law
    from tuner.control.cl_law import cl_law

    box = UncertaintyBox.default()
    loop = LoopModel()
    sets = discretise_sets(loop, {"holdout": box.sample_scenarios(32, seed=9)})
    bad = stability_check(cl_law(UNSTABLE, TABLE1).K, loop, sets)
    assert not bad.passed
    assert bad.worst_radius["gauge"] > 1.0
    assert "unstable" in bad.reason and "gauge reading" in bad.reason
    assert bad.record()["verdict"] == "fail"
    good = stability_check(lqr_law(TABLE1).K, loop, sets)
    assert good.passed and good.reason == ""
    assert good.record()["verdict"] == "pass"
    assert all(r < 1.0 for r in good.worst_radius.values())
