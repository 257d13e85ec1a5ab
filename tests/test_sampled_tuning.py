"""The NLP on the sampled loop (tuner.tuning.optimiser with loop.model = "sampled")."""

from __future__ import annotations

import numpy as np
import pytest
from _configs import TINY_SAMPLED

from tuner.control.baselines import lqr_law
from tuner.sim.sampled_loop import discretise, spectral_radius
from tuner.tuning.optimiser import build_problem, tune

TINY = TINY_SAMPLED


@pytest.fixture(scope="module")
def setup(study_config):
    cfg = study_config(TINY)
    scenarios = cfg.box.sample_scenarios(cfg.scenarios, seed=cfg.seed)
    problem = build_problem(cfg, scenarios, mode="all")
    return cfg, scenarios, problem


@pytest.mark.slow
def test_the_cl_family_reaches_the_lqr_gain_row(setup) -> None:
    cfg, _, problem = setup
    K = lqr_law(cfg.nominal).K
    z = problem.match_gains(K)
    assert z is not None
    np.testing.assert_allclose(np.array(problem.K_fn(z)).ravel(), K, rtol=1e-6)
    assert problem.map.to_gains(z).a1 == cfg.start.a1  # (40) holds: to_gains validates


@pytest.mark.slow
def test_tuned_gains_decay_at_sigma_min_on_every_scenario_and_reading(setup) -> None:
    cfg, scenarios, problem = setup
    res = tune(cfg, scenarios, mode="all", problem=problem)
    assert res.success, res.message
    K = np.array(problem.K_fn(problem.map.from_gains(res.gains))).ravel()
    for src in ("gauge", "tip"):
        rho = spectral_radius(K, discretise(scenarios, cfg.loop.reading(src)))
        rate = -np.log(rho) * cfg.loop.rate_hz
        assert np.all(rate >= cfg.sigma_min * (1 - 1e-6)), (src, rate)
    assert res.objective <= res.start_objective  # no worse than the start (issue 19)


@pytest.mark.slow
def test_unstable_gains_violate_the_problem(setup) -> None:
    from tuner.control.cl_gains import CLGains

    _, _, problem = setup
    g = CLGains(a1=108, a2=-82.24441757, a3=158.2637876, epsilon=0.22473565, c0=3.33722938)
    from tuner.control.cl_law import cl_law

    K = cl_law(g, problem.cfg.nominal, problem.cfg.friction).K
    assert problem.slowest_rate(K) < 0
    assert problem.law_violation(g, K) > problem.cfg.sigma_min
