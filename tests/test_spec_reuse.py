"""Work the spec tuner does once (issue 23): every scenario set is discretised once per loop
over the starts, the exchange rounds and the families (tuner.tuning.spec_tuning.shared_plants),
and a shared set equals a fresh discretisation."""

from __future__ import annotations

import collections

import numpy as np
import pytest
from _configs import TINY_SPEC

from tuner.control.baselines import lqr_law
from tuner.sim.sampled_loop import discretise
from tuner.tuning import spec_tuning
from tuner.tuning.spec_search import tune_to_spec


@pytest.fixture(scope="module")
def cfg(study_config):
    return study_config(TINY_SPEC)


def test_a_shared_set_equals_a_fresh_discretisation(cfg):
    sc = cfg.box.sample_scenarios(4, seed=11)
    shared = spec_tuning.shared_plants(sc, cfg.loop)
    assert spec_tuning.shared_plants(list(sc), cfg.loop) is shared
    assert spec_tuning.shared_plants(sc, cfg.loop.reading("tip")) is not shared
    fresh = discretise(sc, cfg.loop)
    for name in ("F", "G", "Ce", "c_alpha", "c_theta", "c_meas"):
        assert np.array_equal(getattr(shared, name), getattr(fresh, name)), name
    assert shared.scenarios == fresh.scenarios


@pytest.mark.slow
def test_each_scenario_set_is_discretised_once_over_the_search(cfg, monkeypatch):
    """Two families (the second from the first's result and tuning set) with a pool and the
    box corners: no (scenarios, loop) pair is discretised twice."""
    calls: collections.Counter = collections.Counter()

    def counting(scenarios, loop):
        calls[tuple(scenarios), loop] += 1
        return discretise(scenarios, loop)

    monkeypatch.setattr(spec_tuning, "discretise", counting)
    spec_tuning._shared.cache_clear()
    sets = cfg.scenario_sets()
    corners = sets["corners"][:16]
    corner_plants = {s: discretise(corners, cfg.loop.reading(s)) for s in ("gauge", "tip")}
    first = tune_to_spec(
        cfg,
        sets["tuning"],
        sets["pool"],
        friction="compensate",
        start_K=[lqr_law(cfg.nominal).K],
        corners=corners,
        corner_plants=corner_plants,
        diagnose=False,
    )
    assert first.best is not None
    tune_to_spec(
        cfg,
        first.problem.scenarios,
        sets["pool"],
        friction="keep",
        start_K=[first.best.K],
        corners=corners,
        corner_plants=corner_plants,
        stability_extra=first.problem.stability_extra,
        diagnose=False,
    )
    assert calls, "the search discretised nothing through shared_plants"
    assert max(calls.values()) == 1
    pool = tuple(sets["pool"])
    assert {loop.alpha_source for (sc, loop) in calls if sc == pool} == {"gauge", "tip"}


def test_a_gain_rows_exact_check_is_simulated_once_per_plants(cfg, monkeypatch):
    """spec_check for another limit on the same K and plants reads the kept rows; the
    summaries equal those of simulating afresh (spec_rows, spec_summary)."""
    import dataclasses

    from tuner.tuning.specification import spec_rows, spec_summary

    sc = cfg.box.sample_scenarios(3, seed=12)
    plants = discretise(sc, cfg.loop)
    K = lqr_law(cfg.nominal).K
    calls = []
    monkeypatch.setattr(
        spec_tuning, "spec_rows", lambda *a, **k: calls.append(1) or spec_rows(*a, **k)
    )
    loose = spec_tuning.spec_check(K, plants, cfg)
    tight_cfg = dataclasses.replace(
        cfg, specification=dataclasses.replace(cfg.specification, peak_alpha_deg_max=1.0)
    )
    tight = spec_tuning.spec_check(K, plants, tight_cfg)
    assert len(calls) == 1
    fresh = spec_rows(
        K,
        discretise(sc, cfg.loop),
        cfg.specification,
        duration=cfg.spec.duration,
        v_max=cfg.spec.v_max,
    )
    assert loose == spec_summary(fresh, cfg.specification)
    assert tight == spec_summary(fresh, tight_cfg.specification)
    spec_tuning.spec_check(1.01 * K, plants, cfg)  # another gain row is simulated
    assert len(calls) == 2


def test_scenario_margins_of_a_gain_row_are_computed_once_per_plants(cfg, monkeypatch):
    from tuner.tuning import margin_terms as mt

    plants = discretise(cfg.box.sample_scenarios(3, seed=13), cfg.loop)
    K = lqr_law(cfg.nominal).K
    calls = []
    real = mt._scenario_margins
    monkeypatch.setattr(mt, "_scenario_margins", lambda *a: calls.append(1) or real(*a))
    a = mt.scenario_margins(K, plants, disk_min=0.3, delay_min_s=1e-3)
    b = mt.scenario_margins(K, plants, disk_min=0.3, delay_min_s=1e-3)
    assert len(calls) == 1 and a is b
    fresh = real(K, discretise(plants.scenarios, cfg.loop), 0.3, 1e-3)
    assert all(np.array_equal(x, y) for x, y in zip(a, fresh, strict=True))
    with pytest.raises(ValueError):
        a[0][0] = 1.0  # read-only: a caller cannot change what the next one reads
    mt.scenario_margins(K, plants, disk_min=0.5, delay_min_s=1e-3)  # other limits: computed
    assert len(calls) == 2
