"""Tests of the higher-fidelity sampled-data loop (plant/hifi_sim.py, tuner/sim/hifi_loop.py).

- The sample-to-sample integration (exact ZOH by expm; RK4 substeps with Coulomb friction)
  against scipy's solve_ivp with the same piecewise-constant voltage.
- The motor-inductance extension against the plant without it (L -> 0) and its steady state.
- With ideal sensors and exact velocities, the sampled loop on the design model against
  tuner.sim.closed_loop.simulate (what is left is the 1 kHz zero-order hold), and the N = 1
  assumed-modes plant (frequency stiffness match) against the design model (measured
  differences in the comments; the tolerances leave a margin).
- Sensors, delay and seeding inside the loop; every documented ConfigError.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.integrate
from _shared import DAMPED, STEP, TABLE1

from plant.assumed_modes import AssumedModesParams
from plant.errors import ConfigError
from plant.hifi_sim import HifiPlant, HifiSpec
from plant.sensors import SensorSpec
from tuner.control.cl_law import cl_law
from tuner.sim.closed_loop import simulate
from tuner.sim.hifi_loop import simulate_high_fidelity
from tuner.sim.metrics import step_metrics


def _piecewise_ivp(plant: HifiPlant, volts: np.ndarray, dt: float) -> np.ndarray:
    """Reference: solve_ivp (DOP853, tight) of plant.rhs over each held-voltage interval."""
    x = np.zeros(plant.n_states)
    out = [x]
    for v in volts:
        sol = scipy.integrate.solve_ivp(
            lambda _t, y, v=v: plant.rhs(y, v),
            (0.0, dt),
            x,
            method="DOP853",
            rtol=1e-11,
            atol=1e-13,
        )
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


def _stepped(plant: HifiPlant, volts: np.ndarray, dt: float) -> np.ndarray:
    plant.reset()
    out = [plant.x.copy()]
    for v in volts:
        plant.advance(dt, v)
        out.append(plant.x.copy())
    return np.array(out)


def test_exact_zoh_matches_solve_ivp():
    plant = HifiPlant.from_assumed_modes(AssumedModesParams.from_design(TABLE1, n_modes=3))
    assert plant.is_linear
    rng = np.random.default_rng(1)
    volts = rng.uniform(-4.2, 4.2, 120)
    ours = _stepped(plant, volts, 1e-3)
    ref = _piecewise_ivp(plant, volts, 1e-3)
    scale = np.max(np.abs(ref), axis=0)
    # Measured 1.1e-10 relative: the reference's own tolerance; expm is exact to round-off.
    assert np.max(np.abs(ours - ref) / scale) < 1e-9


@pytest.mark.slow
def test_binary_steps_match_expm_for_arbitrary_durations():
    """The real-time path composes cached 2^j-microsecond steps instead of calling expm."""
    am = AssumedModesParams.from_design(TABLE1, n_modes=3)
    a, b = HifiPlant.from_assumed_modes(am), HifiPlant.from_assumed_modes(am)
    b.prepare_binary()
    rng = np.random.default_rng(2)
    for dt in rng.integers(1, 5000, 40) * 1e-6:  # 1 us .. 5 ms
        v = float(rng.uniform(-4, 4))
        a.x = a.zoh(dt)[0] @ a.x + a.zoh(dt)[1] * v
        a.t += dt
        b.advance(dt, v)
    # Measured 3e-15 relative: the composition is exact up to round-off.
    np.testing.assert_allclose(b.x, a.x, rtol=1e-10, atol=1e-12 * np.max(np.abs(a.x)))
    assert b.t == pytest.approx(a.t)


def test_coulomb_rk4_substeps_match_solve_ivp():
    plant = HifiPlant.from_assumed_modes(
        AssumedModesParams.from_design(TABLE1, n_modes=3, modal_damping=0.01),
        coulomb_Nm=0.01,
        coulomb_smoothing=0.05,
    )
    assert not plant.is_linear
    assert plant.substeps(1e-3) >= 2
    t = np.arange(300) * 1e-3
    volts = 2.0 * np.sign(np.sin(2 * math.pi * 2 * t))  # reversals: friction changes sign
    ours = _stepped(plant, volts, 1e-3)
    ref = _piecewise_ivp(plant, volts, 1e-3)
    # On the measured outputs [alpha, theta, alpha_dot, theta_dot]: measured <= 6.2e-7 of each
    # output's range (RK4, 3 substeps per ms, h rho <= 0.2). The tiny third-mode states
    # (1e-5 of the others) carry up to 4.5e-5 of their own range: a phase error at 368 rad/s.
    y, y_ref = ours @ plant.Cy.T, ref @ plant.Cy.T
    assert np.max(np.abs(y - y_ref) / np.max(np.abs(y_ref), axis=0)) < 5e-6
    assert np.max(np.abs(ours - ref) / np.max(np.abs(ref), axis=0)) < 5e-4
    # Friction does something: the run differs from the frictionless one.
    free = _stepped(
        HifiPlant.from_assumed_modes(
            AssumedModesParams.from_design(TABLE1, n_modes=3, modal_damping=0.01)
        ),
        volts,
        1e-3,
    )
    assert np.max(np.abs(free[:, 3] - ours[:, 3])) > 1e-3


def test_inductance_reduces_to_the_static_motor():
    am = AssumedModesParams.from_design(TABLE1, n_modes=2)
    base = HifiPlant.from_assumed_modes(am)
    tiny = HifiPlant.from_assumed_modes(am, motor_inductance_H=1e-7)
    srv02 = HifiPlant.from_assumed_modes(am, motor_inductance_H=0.18e-3)
    assert tiny.n_states == base.n_states + 1
    volts = np.full(400, 2.0)
    ref = _stepped(base, volts, 1e-3)
    for plant, tol in ((tiny, 1e-6), (srv02, 1e-3)):
        run = _stepped(plant, volts, 1e-3)[:, : base.n_states]
        # Hub angle, relative to its range: measured 4.1e-8 for L/R = 4e-8 s and 7.4e-5 for
        # the SRV02's 0.18 mH (L/R = 69 us): the current lags the voltage by ~L/R.
        assert np.max(np.abs(run[:, 2] - ref[:, 2])) <= tol * np.max(np.abs(ref[:, 2]))
    # The current state follows the armature equation: after 0.4 s at 2 V it sits at the
    # quasi-static (V - K_m K_g theta_dot) / R_m (it lags by L/R = 69 us).
    srv02.reset()
    for _ in range(400):
        srv02.advance(1e-3, 2.0)
    theta_dot = srv02.outputs()[3]
    i_static = (2.0 - TABLE1.K_m * TABLE1.K_g * theta_dot) / TABLE1.R_m
    assert srv02.x[-1] == pytest.approx(i_static, rel=1e-3)


def test_design_model_in_the_sampled_loop_matches_simulate():
    """Only the zero-order hold at 1 kHz differs: measured max |tip difference| 0.033 deg."""
    law = cl_law(DAMPED, TABLE1, "compensate")
    ref = simulate(law, TABLE1)
    hf = simulate_high_fidelity(
        law.K, HifiPlant.from_design(TABLE1), theta_d=STEP, duration=4.0, spec=HifiSpec.ideal()
    )
    np.testing.assert_allclose(hf.t, ref.t, atol=1e-12)
    assert np.max(np.abs(np.degrees(hf.tip - ref.tip))) < 0.05
    m = step_metrics(hf.t, hf.tip, STEP, alpha=hf.alpha, v_cmd=hf.v_cmd, v_max=4.2)
    m0 = ref.metrics()
    assert m.settling_time_s == pytest.approx(m0.settling_time_s, abs=0.01)
    assert m.iae == pytest.approx(m0.iae, rel=2e-3)
    assert m.peak_tip_deflection_deg == pytest.approx(m0.peak_tip_deflection_deg, rel=0.01)


def test_one_mode_assumed_modes_plant_is_close_to_the_design_model():
    """N = 1, frequency match, no link damping, ideal sensors. Measured for these gains:
    max |tip difference| 0.52 deg, settling 1.891 vs 1.929 s, IAE 0.4918 vs 0.4922 rad s,
    peak alpha 1.90 vs 1.78 deg. (The first cantilever mode couples 0.97 J_link to the hub
    where the design model couples all of it, docs/high_fidelity.md.)"""
    law = cl_law(DAMPED, TABLE1, "compensate")
    ref = simulate(law, TABLE1)
    spec = HifiSpec.ideal(n_modes=1, modal_damping=0.0)
    hf = simulate_high_fidelity(
        law.K, spec.plant_params(TABLE1), theta_d=STEP, duration=4.0, spec=spec
    )
    assert np.max(np.abs(np.degrees(hf.tip - ref.tip))) < 0.7
    m = step_metrics(hf.t, hf.tip, STEP, alpha=hf.alpha, v_cmd=hf.v_cmd, v_max=4.2)
    m0 = ref.metrics()
    assert m.settling_time_s == pytest.approx(m0.settling_time_s, abs=0.06)
    assert m.overshoot_pct == pytest.approx(m0.overshoot_pct, abs=0.5)
    assert m.iae == pytest.approx(m0.iae, rel=0.01)
    assert m.peak_tip_deflection_deg == pytest.approx(m0.peak_tip_deflection_deg, rel=0.1)


def test_sensors_delay_and_seed_in_the_loop():
    law = cl_law(DAMPED, TABLE1, "compensate")
    am = AssumedModesParams.from_design(TABLE1, n_modes=3, modal_damping=0.01)
    spec = HifiSpec(seed=5)
    a = simulate_high_fidelity(law.K, am, theta_d=STEP, duration=0.5, spec=spec)
    b = simulate_high_fidelity(law.K, am, theta_d=STEP, duration=0.5, spec=spec)
    np.testing.assert_array_equal(a.alpha_meas, b.alpha_meas)
    c = simulate_high_fidelity(
        law.K, am, theta_d=STEP, duration=0.5, spec=dataclasses.replace(spec, seed=6)
    )
    assert np.any(a.gauge_volts != c.gauge_volts)
    # Measured hub angles lie on the encoder grid and within half a count of the truth.
    q = 2 * math.pi / 4096
    np.testing.assert_allclose(a.theta_meas / q, np.round(a.theta_meas / q), atol=1e-9)
    assert np.max(np.abs(a.theta_meas - a.theta)) <= q / 2 + 1e-12
    np.testing.assert_array_equal(a.encoder_counts, np.round(a.theta_meas / q).astype(int))
    # One-sample delay: the held voltage is the previous sample's clamped command.
    d = simulate_high_fidelity(
        law.K, am, theta_d=STEP, duration=0.5, spec=dataclasses.replace(spec, delay_samples=1)
    )
    assert d.v_applied[0] == 0.0
    np.testing.assert_allclose(d.v_applied[1:], np.clip(d.v_cmd[:-1], -4.2, 4.2))
    np.testing.assert_allclose(a.v_applied, np.clip(a.v_cmd, -4.2, 4.2))
    # Filtered velocities follow the true ones after the start-up transient.
    late = slice(200, None)
    assert np.max(np.abs(a.theta_dot_est[late] - a.x[late, 3])) < 0.3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delay_samples": 2}, "delay_samples: expected 0 or 1"),
        ({"velocity": "tacho"}, "velocity: expected one of filter, exact"),
        ({"rate_hz": 0.0}, "rate_hz: must be finite and > 0"),
        ({"rate_hz": 100.0}, "Nyquist"),  # 50 Hz cut-off is 314 rad/s = Nyquist at 100 Hz
        ({"coulomb_Nm": -0.1}, "coulomb_Nm: must be finite and in \\[0, 1\\]"),
        ({"coulomb_smoothing": 0.0}, "coulomb_smoothing: must be finite and > 0"),
        ({"motor_inductance_H": -1e-3}, "motor_inductance_H: must be finite and >= 0"),
        ({"modal_damping": -0.1}, "modal_damping: must be finite and >= 0"),
        ({"n_modes": 0}, "n_modes: expected a whole number between 1 and 100"),
        ({"stiffness_match": "energy"}, "stiffness_match: expected 'frequency' or 'static'"),
        ({"sensors": "ideal"}, "sensors: expected a SensorSpec"),
        ({"seed": 1.5}, "seed: expected a whole number"),
    ],
)
def test_hifi_spec_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        HifiSpec(**kwargs)


def test_simulate_high_fidelity_errors():
    am = AssumedModesParams.from_design(TABLE1, n_modes=1)
    K = np.zeros(4)
    with pytest.raises(ConfigError, match="K: expected 4 finite numbers"):
        simulate_high_fidelity(np.zeros(3), am, theta_d=STEP, duration=1.0)
    with pytest.raises(ConfigError, match="theta_d: must be a finite non-zero step"):
        simulate_high_fidelity(K, am, theta_d=0.0, duration=1.0)
    with pytest.raises(ConfigError, match="duration: must be at least one sample period"):
        simulate_high_fidelity(K, am, theta_d=STEP, duration=1e-4)
    with pytest.raises(ConfigError, match="v_max: must be finite and > 0"):
        simulate_high_fidelity(K, am, theta_d=STEP, duration=1.0, v_max=0.0)
    with pytest.raises(ConfigError, match="plant: expected AssumedModesParams or HifiPlant"):
        simulate_high_fidelity(K, TABLE1, theta_d=STEP, duration=1.0)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="spec: expected a HifiSpec"):
        simulate_high_fidelity(K, am, theta_d=STEP, duration=1.0, spec=SensorSpec())  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="plant matrices: expected A"):
        HifiPlant(np.zeros((3, 3)), np.zeros(2), np.zeros((4, 3)), beta=1.0)
    with pytest.raises(ConfigError, match="am: expected AssumedModesParams"):
        HifiPlant.from_assumed_modes(TABLE1)  # type: ignore[arg-type]
