"""The batched high-fidelity loop (tuner.sim.hifi_loop.simulate_high_fidelity_batch) against
the per-plant loop it replaced (``_run_samples`` as in a14dc33 and main 1560b02, kept below
as the reference: HifiPlant.advance, Sensors.read and SampledController, one plant sample
by sample).

Tolerances: 1e-9 rad on every record, with and without Coulomb friction (measured: 1e-13;
the two differ only in the order of a few floating-point sums and in numpy's tanh against
math.tanh: each plant keeps its own RK4 substep count, so the integrator is the same and
its own tolerance, ~3e-6 per step on the fastest mode, does not enter). A batch of P
equals P batches of one exactly.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _shared import STABLE, STEP, TABLE1, UNSTABLE, V_MAX

from plant.assumed_modes import AssumedModesParams
from plant.errors import ConfigError
from plant.hifi_sim import HifiPlant, HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.sensors import Sensors, SensorSpec
from tuner.control.cl_law import cl_law
from tuner.control.sampled_law import SampledController
from tuner.sim.hifi_loop import HifiResult, simulate_high_fidelity_batch
from tuner.sim.metrics import step_metrics

COLUMNS = (
    "theta_meas",
    "alpha_meas",
    "theta_dot_est",
    "alpha_dot_est",
    "v_cmd",
    "v_applied",
    "gauge_volts",
)
K_STABLE = cl_law(STABLE, TABLE1).K


def reference_loop(K, plant: HifiPlant, spec: HifiSpec, theta_d, duration, v_max=V_MAX):
    """The old per-plant loop (simulate_high_fidelity + _run_samples), columns by name."""
    n = round(duration / spec.dt)
    sensors = Sensors(spec.sensors, plant.L_link, seed=spec.seed)
    ctrl = SampledController(
        K,
        theta_d=theta_d,
        v_max=v_max,
        dt=spec.dt,
        cutoff=spec.filter_cutoff,
        damping=spec.filter_damping,
    )
    names = ("theta_meas", "alpha_meas", "theta_dot_est", "alpha_dot_est", "v_cmd", "v_applied")
    cols = {k: np.zeros(n + 1) for k in (*names, "gauge_volts")}
    counts = np.zeros(n + 1, dtype=np.int64)
    x_true = np.zeros((n + 1, 4))
    exact = spec.velocity == "exact"
    v_prev = 0.0
    plant.reset()
    for k in range(n + 1):
        y = plant.outputs()
        x_true[k] = y
        r = sensors.read(plant.gauge_alpha(), y[1])
        thd, ald = ctrl.velocities(r.theta, r.alpha)
        if exact:
            thd, ald = float(y[3]), float(y[2])
        v_cmd, v_now = ctrl.command(r.theta, r.alpha, thd, ald)
        applied = v_now if spec.delay_samples == 0 else v_prev
        v_prev = v_now
        for name, value in zip(names, (r.theta, r.alpha, thd, ald, v_cmd, applied), strict=True):
            cols[name][k] = value
        cols["gauge_volts"][k] = r.gauge_volts
        counts[k] = r.encoder_counts
        if k < n:
            plant.advance(spec.dt, applied)
    return {**cols, "x": x_true, "encoder_counts": counts}


def _plant(spec: HifiSpec, design: FlexibleLinkParams = TABLE1) -> HifiPlant:
    return HifiPlant.from_spec(design, spec)


def _assert_close(r: HifiResult, ref: dict, tol: float) -> None:
    assert np.max(np.abs(r.x - ref["x"])) <= tol
    for name in COLUMNS:
        # volts and voltages scale ~1 with the angles here; 1e3 leaves room for gains
        assert np.max(np.abs(getattr(r, name) - ref[name])) <= tol * 1e3, name
    # counts: equal except where the true angle sits within tol of a code edge
    assert np.mean(r.encoder_counts != ref["encoder_counts"]) < 1e-3


# five plants at once, each exercising one part of the loop (ideal: every filter and ZOH)
BASE = HifiSpec(n_modes=3, sensors=SensorSpec())
LINEAR_CASES = {
    "nominal": (BASE, TABLE1),
    "noise, quantisation, gain error and offset": (
        dataclasses.replace(
            BASE,
            seed=7,
            modal_damping=0.02,
            sensors=SensorSpec(gauge_noise_V=0.01, gauge_gain_error=0.1, gauge_offset_V=0.003),
        ),
        FlexibleLinkParams(K_st=1.4),
    ),
    "ideal sensors, 5 modes": (
        dataclasses.replace(BASE, n_modes=5, sensors=SensorSpec.ideal()),
        FlexibleLinkParams(J_hub=2.3e-3),
    ),
    "undamped modes (non-settling)": (dataclasses.replace(BASE, modal_damping=0.0), TABLE1),
    "inductance": (dataclasses.replace(BASE, motor_inductance_H=0.18e-3, seed=3), TABLE1),
}


def _batch(K, cases, theta_d=STEP, duration=2.0):
    """The batch and the reference on (spec, design) cases; K one row or one per case."""
    specs = [s for s, _ in cases]
    plants = [s.plant_params(p) for s, p in cases]
    out = simulate_high_fidelity_batch(K, plants, theta_d=theta_d, duration=duration, specs=specs)
    rows = np.broadcast_to(K, (len(cases), 4))
    refs = [
        reference_loop(k, _plant(s, p), s, theta_d, duration)
        for k, (s, p) in zip(rows, cases, strict=True)
    ]
    return out, refs


@pytest.mark.slow
def test_batch_equals_the_per_plant_loop_linear():
    """Mixed state sizes (3 and 5 modes, inductance), noise, quantisation, gain error, and
    an unstable plant (undamped modes under gains that destabilise the second mode: its
    deflection grows and never settles): every record to 1e-9 rad of the reference."""
    K = np.array([K_STABLE, K_STABLE, K_STABLE, cl_law(UNSTABLE, TABLE1).K, K_STABLE])
    out, refs = _batch(K, list(LINEAR_CASES.values()), duration=3.0)
    for r, ref in zip(out, refs, strict=True):
        _assert_close(r, ref, 1e-9)
    peak = [np.max(np.abs(out[3].alpha[k * 1000 : (k + 1) * 1000])) for k in (1, 2)]
    assert peak[1] > 1.3 * peak[0]  # growing: the spillover instability
    r = out[3]
    m = step_metrics(r.t, r.tip, STEP, alpha=r.alpha, v_cmd=r.v_cmd, v_max=r.v_max)
    assert m.settling_time_s == math.inf


@pytest.mark.slow
def test_batch_saturated_with_delay():
    """High gains on a large step (saturated at +-v_max for a long stretch) and a
    one-sample delay: to 1e-9 rad of the reference, the applied voltage the clamped command
    one sample late."""
    spec = dataclasses.replace(BASE, delay_samples=1)
    cases = [(spec, TABLE1), (dataclasses.replace(spec, seed=5), FlexibleLinkParams(K_st=1.9))]
    out, refs = _batch(6.0 * K_STABLE, cases, theta_d=2.0, duration=1.0)
    for r, ref in zip(out, refs, strict=True):
        assert np.mean(np.abs(r.v_applied) == V_MAX) > 0.05
        _assert_close(r, ref, 1e-9)
        assert np.array_equal(r.v_applied[1:], np.clip(r.v_cmd[:-1], -V_MAX, V_MAX))


@pytest.mark.slow
def test_batch_with_friction_equals_the_per_plant_loop():
    """Coulomb friction (RK4 substeps, different counts per plant) beside a linear plant:
    the same substeps as the per-plant loop, so to 1e-9 rad (not only to RK4's tolerance)."""
    fr = dataclasses.replace(BASE, coulomb_Nm=0.02, coulomb_smoothing=0.05)
    cases = [
        (fr, TABLE1),
        (dataclasses.replace(fr, coulomb_Nm=0.05, seed=2), FlexibleLinkParams(K_st=1.9)),
        (BASE, TABLE1),
    ]
    out, refs = _batch(K_STABLE, cases, duration=1.0)
    steps = {_plant(s, p).substeps(s.dt) for s, p in cases[:2]}
    assert len(steps) == 2  # the two friction plants take different substep counts
    for r, ref in zip(out, refs, strict=True):
        _assert_close(r, ref, 1e-9)


def test_batch_of_p_equals_p_batches_of_one():
    friction = dataclasses.replace(BASE, coulomb_Nm=0.02, coulomb_smoothing=0.05)
    cases = [*list(LINEAR_CASES.values())[:3], (friction, TABLE1)]
    specs = [s for s, _ in cases]
    plants = [s.plant_params(p) for s, p in cases]
    kw = {"theta_d": STEP, "duration": 0.3}
    together = simulate_high_fidelity_batch(K_STABLE, plants, specs=specs, **kw)
    for i, (p, s) in enumerate(zip(plants, specs, strict=True)):
        (alone,) = simulate_high_fidelity_batch(K_STABLE, [p], specs=[s], **kw)
        for name in (*COLUMNS, "x", "encoder_counts"):
            assert np.array_equal(getattr(alone, name), getattr(together[i], name)), name


def test_noise_drawn_up_front_equals_the_draws_one_by_one():
    rng, one = np.random.default_rng(11), np.random.default_rng(11)
    assert np.array_equal(rng.standard_normal(500), [one.standard_normal() for _ in range(500)])


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("rate_hz", 500.0),
        ("delay_samples", 1),
        ("velocity", "exact"),
        ("filter_cutoff", 200.0),
        ("filter_damping", 0.7),
    ],
)
def test_batch_refuses_specs_that_differ_in_the_loop(field, value):
    other = dataclasses.replace(BASE, **{field: value})
    am = BASE.plant_params(TABLE1)
    with pytest.raises(ConfigError, match=rf"specs\[1\]\.{field}: every plant"):
        simulate_high_fidelity_batch(
            K_STABLE, [am, am], theta_d=STEP, duration=0.1, specs=[BASE, other]
        )


def test_batch_refuses_bad_lengths_and_types():
    am = BASE.plant_params(TABLE1)
    kw = {"theta_d": STEP, "duration": 0.1}
    with pytest.raises(ConfigError, match="plants: expected at least one plant"):
        simulate_high_fidelity_batch(K_STABLE, [], specs=[], **kw)
    with pytest.raises(ConfigError, match=r"specs: expected one HifiSpec per plant \(2\), got 1"):
        simulate_high_fidelity_batch(K_STABLE, [am, am], specs=[BASE], **kw)
    with pytest.raises(ConfigError, match=r"specs\[0\]: expected a HifiSpec"):
        simulate_high_fidelity_batch(K_STABLE, [am], specs=[{}], **kw)
    with pytest.raises(ConfigError, match=r"gauge_lengths: expected one per plant \(1\), got 2"):
        simulate_high_fidelity_batch(K_STABLE, [am], specs=[BASE], gauge_lengths=[0.4, 0.4], **kw)
    with pytest.raises(ConfigError, match=r"K: expected one for all plants or one per plant \(1\)"):
        simulate_high_fidelity_batch([K_STABLE] * 2, [am], specs=[BASE], **kw)
    with pytest.raises(ConfigError, match=r"theta_d: expected one for all plants or one per"):
        simulate_high_fidelity_batch(K_STABLE, [am], specs=[BASE], theta_d=[1, 2], duration=0.1)
    with pytest.raises(ConfigError, match="theta_d: must be a finite non-zero step"):
        simulate_high_fidelity_batch(
            K_STABLE, [am, am], specs=[BASE] * 2, theta_d=[1, 0], duration=0.1
        )
    with pytest.raises(ConfigError, match="plant: expected AssumedModesParams or HifiPlant"):
        simulate_high_fidelity_batch(K_STABLE, ["x"], specs=[BASE], **kw)
    assert isinstance(am, AssumedModesParams)


def test_hifi_spec_rows_batch_each_case_as_alone():
    """The tune's high-fidelity check (one batch per law and step) gives each case's row as
    its own run would, in the order law -> step -> case."""
    from tuner.sim.hifi_loop import simulate_high_fidelity
    from tuner.tuning.config import load_tune_config
    from tuner.tuning.hifi_check import _spec_row, hifi_cases, hifi_spec_rows

    cfg = load_tune_config(overrides={"experiment": {"duration_s": 0.4}})
    rows = hifi_spec_rows({"a": K_STABLE, "b": 0.5 * K_STABLE}, cfg, 2, 3)
    cases = hifi_cases(cfg, 2, 3)
    for name, K in (("a", K_STABLE), ("b", 0.5 * K_STABLE)):
        want = [
            _spec_row(
                simulate_high_fidelity(
                    K, hs.plant_params(p), theta_d=float(step), duration=0.4, spec=hs
                ),
                cfg.specification,
            )
            for step in cfg.specification.steps_rad
            for p, hs in cases
        ]
        assert rows[name].shape == (2 * 3, len(want[0]))
        np.testing.assert_array_equal(rows[name], np.array(want))


def test_batch_with_exact_velocities_and_ideal_sensors():
    """velocity = "exact" (the law reads the true rates), one plant with ideal sensors."""
    spec = dataclasses.replace(BASE, velocity="exact")
    cases = [(spec, TABLE1), (HifiSpec.ideal(n_modes=2), FlexibleLinkParams(K_st=1.5))]
    out, refs = _batch(K_STABLE, cases, duration=0.5)
    for r, ref in zip(out, refs, strict=True):
        _assert_close(r, ref, 1e-9)
        assert np.array_equal(r.theta_dot_est, r.x[:, 3])
