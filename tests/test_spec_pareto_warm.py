"""Warm starts along the spec Pareto front (tuner.analysis.spec_pareto, issue 23): a point
started from its neighbour's solution is no worse, by the spec's own measure, than the same
point solved cold on the same scenarios."""

from __future__ import annotations

import pytest
from _configs import TINY_SPEC

from tuner.analysis import spec_pareto as sp
from tuner.control.baselines import lqr_law


@pytest.mark.slow
def test_a_warm_started_point_is_no_worse_than_a_cold_one(study_config, monkeypatch):
    monkeypatch.setattr(sp, "PARETO_MAX_EVALUATIONS", None)  # no budget path
    cfg = study_config(TINY_SPEC.replace("[spec]\n", '[spec]\nfamilies = ["compensate"]\n'))
    sets = cfg.scenario_sets()
    checks = sp._make_checks(cfg, sets["holdout"], sets["corners"])
    lqr = lqr_law(cfg.nominal).K
    quiet = lambda _: None  # noqa: E731
    first = sp._solve(
        sp._point_config(cfg, 8.0, None),
        sp._Warm(scenarios=sets["tuning"]),
        sets,
        checks,
        lqr,
        quiet,
    )
    assert first.best is not None and first.best.met
    scenarios, extra = first.problem.scenarios, first.problem.stability_extra
    tight = sp._point_config(cfg, 4.0, first.best.worst_settling_s)
    warm = sp._solve(
        tight,
        sp._Warm(scenarios, extra, z=first.best.z, settling_s=first.best.worst_settling_s),
        sets,
        checks,
        lqr,
        quiet,
    )
    cold = sp._solve(tight, sp._Warm(scenarios, extra), sets, checks, lqr, quiet)
    assert warm.best is not None and warm.best.met
    if cold.best is not None and cold.best.met:
        assert warm.best.worst_settling_s <= cold.best.worst_settling_s + 1e-3
    # each result is within its own limit on its tuning set
    w = warm.best.exact["worst"]
    assert max(w["peak_tip_deflection_deg"], w["peak_alpha_read_deg"]) <= 4.0 + 1e-9
