"""Tests of the weighted objective on the design model (tuning/optimiser.py, tuning/objective.py,
tuning/gain_map.py, sim/native.py in tuner/).

Cross-checks that do not reuse the code under test:

* the Routh-Hurwitz pole-region conditions against numpy eigenvalues of the design model's
  linearisation, and against loops whose poles are placed by scipy;
* the gain map against the formulas of the module docstring typed here by hand and against
  (40) evaluated here;
* the CL law's scale invariance against cl_law itself at scaled gains;
* the robust aggregates against numbers computed by hand;
* the objective terms against a re-computation from ``simulate`` with the smooth clamp;
* every tuned result against the eigenvalues of every scenario, (40) and, for
  ``no_saturation``, the exact-clamp simulation.

All tuning runs use a 1 s record and 3 scenarios, so each solve takes about a second.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
from _configs import DESIGN_BOX

from plant.design_model import linearise
from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from tuner.control.cl_gains import PAPER_GAINS, CLGains, positivity_violations
from tuner.control.cl_law import cl_law
from tuner.sim.closed_loop import SimulationSpec, simulate
from tuner.sim.native import jit_available
from tuner.tuning.config import TuneConfig, load_tune_config
from tuner.tuning.gain_map import COORDINATES, GainMap
from tuner.tuning.objective import ABS_SMOOTHING, routh_hurwitz_function
from tuner.tuning.optimiser import TuneProblem, build_problem, ipopt_options, tune

TABLE1 = FlexibleLinkParams()
# This module tests the NLP on the continuous design model (Routh-Hurwitz pole region,
# recomputation by tuner.sim.closed_loop.simulate), the weighted objective's one model; the
# sampled loop is tuned by the spec objective (tests/test_spec_tuning.py).
TINY = (
    """
[loop]
model = "design"
"""
    + DESIGN_BOX
    + """[experiment]
duration_s = 1.0
[tune]
objective = "weighted"
scenarios = 3
multistart = 0
holdout_samples = 8
max_iter = 30
jit = "off"
"""
)


def _tiny(tmp_path: Path, extra: dict | None = None) -> TuneConfig:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY, encoding="utf-8")
    return load_tune_config(path, overrides=extra)


def _poles(gains: CLGains, p: FlexibleLinkParams, nominal: FlexibleLinkParams) -> np.ndarray:
    """Eigenvalues of A(p) + B(p) K(gains, nominal): the controller uses the nominal plant."""
    A, B = linearise(p)
    K = cl_law(gains, nominal, "compensate").K
    return np.linalg.eigvals(A + B @ K[None, :])


def _check_40(g: CLGains, margin: float) -> None:
    """(40) and c0 > 0, written out here (not via positivity_violations)."""
    assert g.a1 > margin
    assert g.a3 > margin
    assert g.epsilon > margin
    assert g.a1 + g.a2 > margin
    assert g.a1 * g.a3 - g.a2**2 > margin
    assert g.c0 > margin


@pytest.fixture(scope="module")
def cfg(tmp_path_factory) -> TuneConfig:
    return _tiny(tmp_path_factory.mktemp("cfg"))


@pytest.fixture(scope="module")
def scenarios(cfg) -> list[FlexibleLinkParams]:
    return cfg.box.sample(cfg.scenarios, seed=cfg.seed, method=cfg.sampler)


@pytest.fixture(scope="module")
def problems(cfg, scenarios) -> dict[str, TuneProblem]:
    return {m: build_problem(cfg, scenarios, mode=m) for m in ("epsilon,c0", "all")}


@pytest.fixture(scope="module")
def results(cfg, scenarios, problems):
    ec = tune(cfg, scenarios, mode="epsilon,c0", problem=problems["epsilon,c0"])
    cold = tune(cfg, scenarios, mode="all", problem=problems["all"])
    warm = tune(
        cfg,
        scenarios,
        mode="all",
        problem=problems["all"],
        warm_starts=[ec.gains] if ec.gains else [],
    )
    return {"epsilon,c0": ec, "all": cold, "all warm": warm}


# --------------------------------------------------------------------------- Routh-Hurwitz
def _random_gain_rows(rng: np.random.Generator, n: int) -> np.ndarray:
    """Gain rows scaled like [50, 10, 1, 1] around a stabilising one, ~10% sign flips."""
    K0 = np.array([22.0, -5.5, 1.0, -0.7])
    mag = np.exp(rng.normal(size=(n, 4)))
    sign = np.where(rng.random((n, 4)) < 0.1, -1.0, 1.0)
    return K0 * mag * sign


@pytest.mark.parametrize(("sigma", "speed"), [(0.0, math.inf), (0.5, 150.0), (0.2, 60.0)])
def test_routh_hurwitz_agrees_with_eigenvalues(sigma, speed) -> None:
    rh = routh_hurwitz_function(sigma, speed)
    assert rh.size1_out(0) == (6 if math.isinf(speed) else 12)
    rng = np.random.default_rng(123)
    plants = [TABLE1, *load_tune_config().box.sample(3, seed=9)]
    outcomes = {"in": 0, "out": 0, "stable but too fast": 0}
    checked = 0
    for p in plants:
        A, B = linearise(p)
        for K in _random_gain_rows(rng, 100):
            ev = np.linalg.eigvals(A + B @ K[None, :])
            # numerical boundary cases cannot be decided by either side: skip them
            if np.min(np.abs(ev.real + sigma)) < 1e-6 or np.min(np.abs(np.abs(ev) - speed)) < 1e-6:
                continue
            in_half_plane = bool(np.all(ev.real < -sigma))
            in_disk = bool(np.all(np.abs(ev) < speed))
            expected = in_half_plane and in_disk
            conditions = np.array(rh(K, p.to_vector())).ravel()
            assert bool(np.all(conditions > 0)) == expected, (K, ev, conditions)
            checked += 1
            outcomes["in" if expected else "out"] += 1
            outcomes["stable but too fast"] += in_half_plane and not in_disk
    assert checked > 380
    assert outcomes["in"] > 20 and outcomes["out"] > 20, outcomes
    if math.isfinite(speed):
        assert outcomes["stable but too fast"] > 10, outcomes  # the disk condition matters


@pytest.mark.parametrize(
    "poles",
    [
        [-3 + 4j, -3 - 4j, -10.0, -20.0],
        [-1.5 + 30j, -1.5 - 30j, -8 + 2j, -8 - 2j],
        [-2.0, -5.0, -40.0, -70.0],
    ],
)
def test_routh_hurwitz_at_placed_poles(poles) -> None:
    # Poles placed by scipy: the region test must switch exactly at max Re and max |s|.
    A, B = linearise(TABLE1)
    K = -scipy.signal.place_poles(A, B, poles).gain_matrix.ravel()  # A + B K has the poles
    ev = np.linalg.eigvals(A + B @ K[None, :])
    np.testing.assert_allclose(np.sort_complex(ev), np.sort_complex(np.array(poles)), rtol=1e-8)
    sigma_edge = -max(np.real(poles))
    speed_edge = max(abs(np.array(poles)))
    p = TABLE1.to_vector()

    def inside(sigma: float, speed: float) -> bool:
        return bool(np.all(np.array(routh_hurwitz_function(sigma, speed)(K, p)) > 0))

    assert inside(0.0, math.inf)
    assert inside(0.99 * sigma_edge, math.inf)
    assert not inside(1.01 * sigma_edge, math.inf)
    assert inside(0.0, 1.01 * speed_edge)
    assert not inside(0.0, 0.99 * speed_edge)
    assert inside(0.99 * sigma_edge, 1.01 * speed_edge)
    assert not inside(1.01 * sigma_edge, 1.01 * speed_edge)


def test_routh_hurwitz_refuses_an_unstable_open_loop() -> None:
    # K = 0: the open loop has a pole at 0 (the hub angle) -> not left of any -sigma < 0.
    assert not np.all(
        np.array(routh_hurwitz_function(0.1, 150.0)(np.zeros(4), TABLE1.to_vector())) > 0
    )


# --------------------------------------------------------------------------- gain map
def test_gain_map_sizes() -> None:
    assert GainMap("epsilon,c0", PAPER_GAINS).size == 2
    assert GainMap("all", PAPER_GAINS).size == 4


@pytest.mark.parametrize("coordinates", COORDINATES)
@pytest.mark.parametrize("mode", ["epsilon,c0", "all"])
def test_gain_map_round_trip(mode, coordinates) -> None:
    gm = GainMap(mode, PAPER_GAINS, coordinates)
    rng = np.random.default_rng(5)
    for _ in range(50):
        eps, c0 = np.exp(rng.uniform(-3, 5)), np.exp(rng.uniform(-5, 3))
        if mode == "epsilon,c0":
            g = PAPER_GAINS.replace(epsilon=eps, c0=c0)
        else:
            a1 = PAPER_GAINS.a1
            s, d = np.exp(rng.uniform(-2, 6)), np.exp(rng.uniform(-2, 8))
            a2 = s - a1
            g = CLGains(a1=a1, a2=a2, a3=(a2**2 + d) / a1, epsilon=eps, c0=c0)
        z = gm.from_gains(g)
        assert z.shape == (gm.size,)
        back = gm.to_gains(z)
        np.testing.assert_allclose(back.to_vector(), g.to_vector(), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(gm.from_gains(back), z, rtol=1e-10, atol=1e-10)
    # the start maps to itself exactly enough
    np.testing.assert_allclose(
        gm.to_vector(gm.from_gains(PAPER_GAINS)), PAPER_GAINS.to_vector(), rtol=1e-12
    )


def test_gain_map_all_matches_the_documented_formulas() -> None:
    # z = log(s, d, kappa_theta, kappa_d): a2 = s - a1, a3 = (a2^2 + d)/a1,
    # eps = kappa_theta s / d, c0 = kappa_d d / s.
    gm = GainMap("all", PAPER_GAINS)
    rng = np.random.default_rng(8)
    for z in rng.uniform(-4, 6, size=(30, 4)):
        s, d, kt, kd = np.exp(z)
        a1 = 108.0
        a2 = s - a1
        expected = [a1, a2, (a2**2 + d) / a1, kt * s / d, kd * d / s]
        np.testing.assert_allclose(gm.to_vector(z), expected, rtol=1e-12)


@pytest.mark.parametrize("mode", ["epsilon,c0", "all"])
def test_every_z_in_a_box_gives_gains_satisfying_40(mode) -> None:
    gm = GainMap(mode, PAPER_GAINS)
    z0 = gm.from_gains(PAPER_GAINS)
    rng = np.random.default_rng(17)
    for dz in rng.uniform(-6, 6, size=(300, gm.size)):
        z = z0 + dz
        v = gm.to_vector(z)
        g = CLGains.from_vector(v)  # validates (40) itself
        _check_40(g, 0.0)
        assert positivity_violations(*v) == []
        assert g.a1 == PAPER_GAINS.a1  # a1 fixes the scale in both modes
        if mode == "epsilon,c0":
            assert (g.a2, g.a3) == (PAPER_GAINS.a2, PAPER_GAINS.a3)
            np.testing.assert_allclose([g.epsilon, g.c0], np.exp(z), rtol=1e-14)


def test_plain_coordinates_are_the_gains_and_their_rows_are_40() -> None:
    # z = (a2, a3, ln eps, ln c0); the rows (m - a1 - a2) / a1 and (m - (a1 a3 - a2^2)) / a1^2
    # are <= 0 exactly when (40) holds with the margin m (the spec tuner's SLSQP problem)
    import casadi as ca

    gm = GainMap("all", PAPER_GAINS, "plain")
    rng = np.random.default_rng(3)
    for z in rng.uniform([-200, 0.01, -3, -3], [200, 300, 3, 3], size=(200, 4)):
        v = gm.to_vector(z)
        np.testing.assert_allclose(v, [108.0, z[0], z[1], *np.exp(z[2:])], rtol=1e-14)
        rows = np.array(ca.evalf(gm.positivity_rows(ca.DM(z), 1e-3))).ravel()
        holds = 108.0 + z[0] > 1e-3 and 108.0 * z[1] - z[0] ** 2 > 1e-3
        assert bool(np.all(rows < 0)) == holds
    assert (
        GainMap("epsilon,c0", PAPER_GAINS, "plain").positivity_rows(ca.SX.sym("z", 2), 1e-3).numel()
        == 0
    )


def test_gain_map_boxes_contain_the_start() -> None:
    cfg = load_tune_config()
    for mode, coordinates in itertools.product(("epsilon,c0", "all"), COORDINATES):
        gm = GainMap(mode, cfg.start, coordinates)
        lo, hi = gm.box(cfg.bounds, cfg.margin)
        mlo, mhi = gm.multistart_box(cfg.bounds, cfg.margin)
        z0 = gm.from_gains(cfg.start)
        assert np.all(lo <= mlo) and np.all(mhi <= hi)
        assert np.all(mlo <= z0) and np.all(z0 <= mhi)
        assert np.all(mhi - mlo > 0)
    lo, hi = GainMap("epsilon,c0", cfg.start).box(cfg.bounds, cfg.margin)
    np.testing.assert_allclose(np.exp(lo), [cfg.bounds["epsilon"][0], cfg.bounds["c0"][0]])
    np.testing.assert_allclose(np.exp(hi), [cfg.bounds["epsilon"][1], cfg.bounds["c0"][1]])
    # plain coordinates: the study's bounds themselves (a3 above the margin)
    lo, hi = GainMap("all", cfg.start, "plain").box(cfg.bounds, cfg.margin)
    b = cfg.bounds
    np.testing.assert_allclose(lo, [b["a2"][0], b["a3"][0], *np.log([b["epsilon"][0], b["c0"][0]])])
    np.testing.assert_allclose(hi, [b["a2"][1], b["a3"][1], *np.log([b["epsilon"][1], b["c0"][1]])])


@pytest.mark.parametrize("friction", ["compensate", "keep"])
@pytest.mark.parametrize("scale", [0.1, 0.5, 2.0, 7.0])
def test_cl_law_is_invariant_under_the_documented_scaling(friction, scale) -> None:
    # (a1, a2, a3, eps, c0) -> (l a1, l a2, l a3, eps / l, l c0) leaves K unchanged.
    for g in (PAPER_GAINS, CLGains(a1=50.0, a2=-20.0, a3=30.0, epsilon=4.0, c0=1.5)):
        scaled = CLGains(
            a1=scale * g.a1,
            a2=scale * g.a2,
            a3=scale * g.a3,
            epsilon=g.epsilon / scale,
            c0=scale * g.c0,
        )
        K = cl_law(g, TABLE1, friction).K
        np.testing.assert_allclose(cl_law(scaled, TABLE1, friction).K, K, rtol=1e-10, atol=1e-13)
        # ... and the check has teeth: scaling only the inertia entries changes K.
        partial = g.replace(a1=scale * g.a1, a2=scale * g.a2, a3=scale * g.a3)
        assert not np.allclose(cl_law(partial, TABLE1, friction).K, K, rtol=1e-3)


# --------------------------------------------------------------------------- aggregates
J_HAND = np.array([0.3, 1.2, 0.7, 2.0, 0.1])


@pytest.mark.parametrize(
    ("aggregate", "beta", "expected"),
    [
        ("mean", 0.8, (0.3 + 1.2 + 0.7 + 2.0 + 0.1) / 5),  # 0.86
        ("worst", 0.8, 2.0),
        ("cvar", 0.8, 2.0),  # ceil(0.2 * 5) = 1: the worst one
        ("cvar", 0.6, (2.0 + 1.2) / 2),  # ceil(0.4 * 5) = 2
        # (1 - beta) N = 2.5 is not whole: Rockafellar-Uryasev takes the worst 2.5 values,
        # the third one with weight one half
        ("cvar", 0.5, (2.0 + 1.2 + 0.5 * 0.7) / 2.5),
        ("cvar", 0.0, 0.86),  # beta = 0: all of them, the mean
        ("cvar", 0.99, 2.0),  # ceil(0.05) = 1
    ],
)
def test_aggregate_value_by_hand(cfg, scenarios, aggregate, beta, expected) -> None:
    problem = TuneProblem(
        dataclasses.replace(cfg, cvar_beta=beta), scenarios[:1], aggregate=aggregate
    )
    assert problem.aggregate == aggregate
    assert problem.aggregate_value(J_HAND) == pytest.approx(expected, rel=1e-14)
    # order does not matter
    assert problem.aggregate_value(J_HAND[::-1]) == pytest.approx(expected, rel=1e-14)


def test_cvar_aggregate_equals_the_minimised_rockafellar_uryasev_value(cfg, scenarios) -> None:
    beta = 0.5
    problem = TuneProblem(dataclasses.replace(cfg, cvar_beta=beta), scenarios[:1], aggregate="cvar")
    n = J_HAND.size
    ru = min(eta + np.maximum(J_HAND - eta, 0).sum() / ((1 - beta) * n) for eta in J_HAND)
    assert ru == pytest.approx(0.7 + (1.3 + 0.5) / 2.5)  # 1.42, not 1.3
    assert problem.aggregate_value(J_HAND) == pytest.approx(ru, rel=1e-12)


# --------------------------------------------------------------------------- objective
def _terms_by_hand(K: np.ndarray, p: FlexibleLinkParams, spec: SimulationSpec, peak_p: int):
    """The four documented surrogates, from simulate() with the smooth clamp."""
    r = simulate(dataclasses.replace(cl_law(PAPER_GAINS), K=K), p, spec)
    t, dt, T = r.t[1:], spec.dt, spec.duration
    err = r.tip[1:] - spec.theta_d
    alpha = r.alpha[1:]
    return np.array(
        [
            np.sum(t * np.sqrt(err**2 + ABS_SMOOTHING**2)) * dt,
            (np.sum(alpha**peak_p) * dt / T) ** (1 / peak_p),
            np.sum(alpha**2) * dt,
            np.mean(r.v_cmd[:-1] ** 2),
        ]
    )


def test_objectives_against_a_recomputation_from_simulate(tmp_path) -> None:
    cfg = _tiny(tmp_path, {"objective": {"effort": 0.25}})
    scen = [TABLE1, *cfg.box.sample(2, seed=4)]
    problem = TuneProblem(cfg, scen, mode="all", aggregate="mean")
    w = np.array([1.0, 0.5, 0.5, 0.25])
    spec = cfg.smooth_spec
    K0 = cl_law(cfg.start, cfg.nominal).K
    ref = _terms_by_hand(K0, cfg.nominal, spec, 8)
    assert list(problem.reference_terms.values()) == pytest.approx(ref.tolist(), rel=1e-9)
    g = CLGains(a1=108.0, a2=-88.0, a3=104.0, epsilon=2.0, c0=3.5)
    z = problem.map.from_gains(g)
    K = cl_law(g, cfg.nominal).K
    expected = [float(w @ (_terms_by_hand(K, p, spec, 8) / ref)) for p in scen]
    np.testing.assert_allclose(problem.objectives(z), expected, rtol=1e-8)
    np.testing.assert_allclose(problem.objectives_of_law(K), expected, rtol=1e-8)
    # the start gains on the nominal plant: every normalised term is 1, J = sum of weights
    assert problem.objectives(problem.map.from_gains(cfg.start))[0] == pytest.approx(
        2.25, rel=1e-10
    )


# --------------------------------------------------------------------------- tuning
@pytest.mark.parametrize("mode", ["epsilon,c0", "all"])
@pytest.mark.slow
def test_tiny_tune_succeeds_and_meets_every_constraint(cfg, scenarios, problems, results, mode):
    r = results[mode]
    problem = problems[mode]
    assert r.success, r.message
    assert r.mode == mode and r.aggregate == "worst"
    assert r.gains is not None
    # no worse than the start by the objective's own value (how far IPOPT gets in 30
    # iterations depends on the machine's floating point: not asserted, issue 19)
    assert r.objective <= r.start_objective
    _check_40(r.gains, cfg.margin)
    assert positivity_violations(*r.gains.to_vector(), margin=cfg.margin) == []
    if mode == "epsilon,c0":
        assert (r.gains.a1, r.gains.a2, r.gains.a3) == (108.0, -100.0, 101.0)
    else:
        assert r.gains.a1 == 108.0
    lo_e, hi_e = cfg.bounds["epsilon"]
    lo_c, hi_c = cfg.bounds["c0"]
    assert lo_e * (1 - 1e-9) <= r.gains.epsilon <= hi_e * (1 + 1e-9)
    assert lo_c * (1 - 1e-9) <= r.gains.c0 <= hi_c * (1 + 1e-9)
    for p in scenarios:
        ev = _poles(r.gains, p, cfg.nominal)
        assert np.all(ev.real < -cfg.sigma_min), ev
        # the disk constraint may be active: IPOPT's feasibility tolerance is allowed
        assert np.all(np.abs(ev) < cfg.pole_speed_max * (1 + 1e-6)), ev
    # the reported objective is the aggregate re-evaluated at the result
    z = problem.map.from_gains(r.gains)
    assert r.objective == pytest.approx(problem.aggregate_value(problem.objectives(z)), rel=1e-9)
    assert r.objective == pytest.approx(max(problem.objectives(z)), rel=1e-9)  # worst
    assert r.start_objective == pytest.approx(
        max(problem.objectives(problem.map.from_gains(cfg.start))), rel=1e-12
    )
    # bookkeeping
    assert len(r.starts) == 1
    assert r.iterations == sum(s.iterations for s in r.starts) > 0
    assert r.jit is False
    best = r.starts[0]
    assert best.feasible and best.gains == r.gains and best.objective == r.objective
    assert best.max_real_part == pytest.approx(
        max(_poles(r.gains, p, cfg.nominal).real.max() for p in scenarios), rel=1e-6
    )


@pytest.mark.slow
def test_mode_all_warm_started_is_no_worse_than_epsilon_c0(results) -> None:
    ec, warm = results["epsilon,c0"], results["all warm"]
    assert warm.success
    assert len(warm.starts) == 2  # the start gains, then the warm start
    assert warm.starts[1].start_gains == pytest.approx(ec.gains.to_dict(), rel=1e-10)
    assert warm.objective <= ec.objective * (1 + 1e-9)
    assert warm.objective <= results["all"].objective * (1 + 1e-9)


@pytest.mark.slow
def test_mode_all_keeps_a_feasible_warm_start_when_ipopt_stops_early(tmp_path) -> None:
    cfg = _tiny(tmp_path, {"tune": {"aggregate": "cvar"}})
    scen = cfg.box.sample(cfg.scenarios, seed=cfg.seed)
    ec = tune(cfg, scen, mode="epsilon,c0")
    assert ec.success
    warm = tune(cfg, scen, mode="all", warm_starts=[ec.gains])
    assert warm.success, warm.message
    assert warm.objective <= ec.objective * (1 + 1e-9)


@pytest.mark.slow
def test_aggregates_each_run_and_are_consistent(tmp_path) -> None:
    cfg = _tiny(tmp_path)
    scen = cfg.box.sample(cfg.scenarios, seed=cfg.seed)
    out = {}
    for aggregate in ("mean", "worst", "cvar"):
        problem = build_problem(cfg, scen, mode="epsilon,c0", aggregate=aggregate)
        r = tune(cfg, scen, mode="epsilon,c0", aggregate=aggregate, problem=problem)
        assert r.success, (aggregate, r.message)
        assert r.aggregate == aggregate
        assert r.objective <= r.start_objective
        J = problem.objectives(problem.map.from_gains(r.gains))
        assert r.objective == pytest.approx(problem.aggregate_value(J), rel=1e-9)
        out[aggregate] = (problem, J)
    # 3 scenarios, beta = 0.8: ceil(0.6) = 1, CVaR is the worst case, at every result (a
    # property of the aggregates, not of where each local solve stopped)
    for _, J in out.values():
        assert out["cvar"][0].aggregate_value(J) == pytest.approx(np.max(J), rel=1e-9)
        assert out["mean"][0].aggregate_value(J) <= out["worst"][0].aggregate_value(J)


@pytest.mark.slow
def test_multistart_adds_starts_and_keeps_the_best(tmp_path) -> None:
    cfg = _tiny(tmp_path, {"tune": {"multistart": 1}})
    scen = cfg.box.sample(cfg.scenarios, seed=cfg.seed)
    r = tune(cfg, scen, mode="epsilon,c0")
    assert r.success
    assert len(r.starts) == 2
    assert [s.index for s in r.starts] == [0, 1]
    assert r.starts[1].start_gains != r.starts[0].start_gains
    assert r.starts[0].start_gains == pytest.approx(cfg.start.to_dict())
    assert r.objective == min(s.objective for s in r.starts if s.feasible)
    assert r.iterations == sum(s.iterations for s in r.starts)


@pytest.mark.slow
def test_no_saturation_keeps_the_commanded_voltage_within_the_limit(tmp_path) -> None:
    cfg = _tiny(tmp_path, {"tune": {"voltage": "no_saturation", "max_iter": 80}})
    scen = cfg.box.sample(cfg.scenarios, seed=cfg.seed)
    r = tune(cfg, scen, mode="all")
    assert r.success, r.message
    law = cl_law(r.gains, cfg.nominal)
    assert cfg.spec.clamp == "exact"
    for p in scen:
        res = simulate(law, p, cfg.spec)
        assert np.max(np.abs(res.v_cmd)) <= cfg.spec.v_max * (1 + 2e-3)
        np.testing.assert_allclose(res.v_applied, res.v_cmd, atol=0.02 * cfg.spec.v_max)
    # the constraint matters: the paper's gains command ~48 V at the step
    start_law = cl_law(cfg.start, cfg.nominal)
    assert np.max(np.abs(simulate(start_law, scen[0], cfg.spec).v_cmd)) > 10 * cfg.spec.v_max


@pytest.mark.slow
def test_infeasible_problem_is_reported_not_hidden(tmp_path) -> None:
    cfg = _tiny(tmp_path, {"tune": {"sigma_min": 60.0}})  # no gains put every pole there
    scen = cfg.box.sample(cfg.scenarios, seed=cfg.seed)
    r = tune(cfg, scen, mode="epsilon,c0")
    assert not r.success
    assert r.gains is None
    assert r.objective == math.inf
    assert r.status == "no feasible start"
    assert "no start reached a feasible point" in r.message
    assert math.isfinite(r.start_objective)
    assert all(not s.feasible for s in r.starts)


@pytest.mark.slow
def test_jit_auto_gives_the_same_optimum_as_the_vm(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # CasADi's shell compiler writes its sources to the cwd
    scen_cfg = _tiny(tmp_path)
    scen = scen_cfg.box.sample(scen_cfg.scenarios, seed=scen_cfg.seed)
    vm = tune(scen_cfg, scen, mode="epsilon,c0")
    cfg_auto = _tiny(tmp_path, {"tune": {"jit": "auto"}})
    problem = build_problem(cfg_auto, scen, mode="epsilon,c0")
    assert problem.use_jit is jit_available()
    jit = tune(cfg_auto, scen, mode="epsilon,c0", problem=problem)
    assert jit.jit is jit_available()
    assert vm.jit is False
    assert jit.success and vm.success
    assert jit.objective <= jit.start_objective and vm.objective <= vm.start_objective
    # the same NLP: the compiled and the VM functions agree at the start and at both
    # results (where each solve stops is the solver's path, not compared: issue 19)
    vm_problem = build_problem(scen_cfg, scen, mode="epsilon,c0")
    for g in (cfg_auto.start, vm.gains, jit.gains):
        z = problem.map.from_gains(g)
        np.testing.assert_allclose(problem.objectives(z), vm_problem.objectives(z), rtol=1e-10)
    assert jit.start_objective == pytest.approx(vm.start_objective, rel=1e-10)


def test_jit_off_never_compiles(cfg, scenarios, monkeypatch) -> None:
    import tuner.tuning.optimiser as opt

    def boom() -> bool:
        raise AssertionError("jit_available must not be consulted with jit = off")

    monkeypatch.setattr(opt, "jit_available", boom)
    problem = TuneProblem(cfg, scenarios, mode="epsilon,c0")
    assert problem.use_jit is False


def test_jit_unavailable_falls_back_to_the_vm(cfg, scenarios, monkeypatch) -> None:
    import tuner.tuning.optimiser as opt

    monkeypatch.setattr(opt, "jit_available", lambda: False)
    problem = TuneProblem(dataclasses.replace(cfg, jit="auto"), scenarios, mode="epsilon,c0")
    assert problem.use_jit is False


# --------------------------------------------------------------------------- [tune.ipopt]
def test_ipopt_options_are_the_study_keys_and_the_table(cfg) -> None:
    assert ipopt_options(cfg) == {
        "print_time": False,
        "ipopt.max_iter": cfg.max_iter,
        "ipopt.hessian_approximation": cfg.hessian,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.tol": 1e-5,
        "ipopt.acceptable_tol": 1e-3,
        "ipopt.acceptable_iter": 5,
        "ipopt.mu_strategy": "adaptive",
    }


def test_an_ipopt_option_reaches_the_solver(tmp_path, scenarios, monkeypatch) -> None:
    import casadi as ca

    seen: list[tuple[str, dict]] = []
    nlpsol = ca.nlpsol

    def spy(name, plugin, nlp, opts):
        seen.append((name, dict(opts)))
        return nlpsol(name, plugin, nlp, opts)

    monkeypatch.setattr(ca, "nlpsol", spy)
    cfg = _tiny(tmp_path, {"tune": {"ipopt": {"max_wall_time": 1e-9, "tol": 1e-7}}})
    problem = TuneProblem(cfg, scenarios, mode="epsilon,c0")
    opts = dict(seen)["cltune"]
    assert opts["ipopt.tol"] == 1e-7 and opts["ipopt.max_wall_time"] == 1e-9
    assert opts["ipopt.acceptable_iter"] == 5  # the default table's options stay
    # IPOPT itself honours it: no time for a single iteration
    result = problem.solve_from(problem.map.from_gains(cfg.start))
    assert result.status.startswith("Maximum_WallTime_Exceeded")
    assert result.iterations == 0


def test_an_option_ipopt_does_not_know_is_refused_naming_it(tmp_path, scenarios) -> None:
    cfg = _tiny(tmp_path, {"tune": {"ipopt": {"no_such_option": 1}}})
    with pytest.raises(ConfigError, match=r"tune\.ipopt\.no_such_option: IPOPT refuses 1"):
        build_problem(cfg, scenarios, mode="epsilon,c0")
    cfg = _tiny(tmp_path, {"tune": {"ipopt": {"tol": "tight"}}})
    with pytest.raises(ConfigError, match=r"tune\.ipopt\.tol: IPOPT refuses 'tight'"):
        build_problem(cfg, scenarios, mode="epsilon,c0")


def test_the_weighted_problem_refuses_the_sampled_loop(cfg, scenarios) -> None:
    """TuneProblem is the design model's NLP: a study on the sampled loop (built past the
    config's check) is refused naming the fields, before any build."""
    sampled = dataclasses.replace(cfg, loop_model="sampled")
    with pytest.raises(ConfigError, match=r"^tune\.objective: 'weighted' with loop\.model"):
        build_problem(sampled, scenarios)
