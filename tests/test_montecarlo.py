"""Monte Carlo validation (tuner/analysis/montecarlo.py).

Cross-checks: the Clopper-Pearson bound against its closed form (k = 0) and against the
binomial distribution it inverts (k > 0); the vectorised box map against
``UncertaintyBox.at_unit``; the Monte Carlo metrics against ``simulate(...).metrics()`` per
sample; the yield against a mask computed here.
"""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import scipy.stats

from plant.errors import ConfigError
from plant.uncertainty import UncertaintyBox
from tuner.analysis.montecarlo import (
    Candidate,
    box_matrix,
    run_monte_carlo,
    summary_markdown,
    violation_bound,
    write_monte_carlo,
)
from tuner.control.baselines import lqr_law
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.sim.closed_loop import SimulationSpec, simulate
from tuner.sim.metrics import METRIC_NAMES
from tuner.sim.sampled_loop import LoopModel
from tuner.sim.validation_cases import iid_unit_samples
from tuner.tuning.specification import SPEC_COLUMNS, Specification

SPEC = SimulationSpec(duration=1.0)
BOX = UncertaintyBox.default()


# --------------------------------------------------------------------------- the bound
@pytest.mark.parametrize("n", [1, 10, 59, 1000, 10000])
@pytest.mark.parametrize("conf", [0.9, 0.95, 0.99, 0.999])
def test_zero_violations_closed_form(n, conf):
    assert violation_bound(0, n, conf) == pytest.approx(1 - (1 - conf) ** (1 / n), rel=1e-12)


def test_classic_rule_of_three():
    # k = 0, 95% confidence: eps ~ 3 / N for large N
    assert violation_bound(0, 3000, 0.95) == pytest.approx(3 / 3000, rel=2e-3)


@pytest.mark.parametrize(("k", "n"), [(1, 10), (3, 100), (82, 1000), (500, 1000), (9, 10)])
@pytest.mark.parametrize("conf", [0.9, 0.99])
def test_bound_inverts_the_binomial(k, n, conf):
    eps = violation_bound(k, n, conf)
    # the bound is the eps at which seeing <= k violations has probability 1 - conf
    assert scipy.stats.binom.cdf(k, n, eps) == pytest.approx(1 - conf, rel=1e-8)
    assert k / n < eps < 1


def test_bound_monotone_and_edges():
    bounds = [violation_bound(k, 100, 0.99) for k in range(101)]
    assert all(a < b for a, b in itertools.pairwise(bounds))
    assert bounds[-1] == 1.0


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((0, 0, 0.9), r"samples: expected a whole number >= 1, got 0"),
        ((0, -5, 0.9), r"samples: expected a whole number >= 1, got -5"),
        ((11, 10, 0.9), r"violations: expected a whole number between 0 and 10, got 11"),
        ((-1, 10, 0.9), r"violations: expected a whole number between 0 and 10"),
        ((0, 10, 1.0), r"confidence: must be finite and in \(0, 1\), got 1.0"),
        ((0, 10, 0.0), r"confidence: must be finite and in \(0, 1\)"),
    ],
)
def test_bound_errors(args, match):
    with pytest.raises(ConfigError, match=match):
        violation_bound(*args)


# --------------------------------------------------------------------------- the spec
def test_specification_mask_on_design_metrics():
    """The one Specification judges the design model's metrics: settled, overshoot, peak tip
    deflection and (when given) the settling time; the gauge's column it lacks is not judged."""
    spec = Specification(settling_s_max=1.5, peak_alpha_deg_max=10.0, overshoot_pct_max=5.0)
    M = np.zeros((5, len(METRIC_NAMES)))
    ts, pa = METRIC_NAMES.index("settling_time_s"), METRIC_NAMES.index("peak_tip_deflection_deg")
    M[:, ts] = [1.0, 1.5, 1.6, math.inf, 1.0]
    M[:, pa] = [10.0, 3.0, 3.0, 3.0, 3.0]
    M[4, METRIC_NAMES.index("overshoot_pct")] = 5.5
    np.testing.assert_array_equal(spec.passed(M, METRIC_NAMES), [True, True, False, False, False])


def test_specification_mask_on_sampled_columns():
    """On the sampled loop's columns the gauge's reading is judged too, and a record that
    never settles fails even without a settling-time limit."""
    spec = Specification()
    rows = np.array(
        [
            [0.8, 1.0, 5.0, 5.9, 9.0],
            [0.8, 1.0, 5.0, 6.1, 9.0],  # the gauge reads more than 6 deg
            [math.inf, 1.0, 5.0, 5.0, 9.0],  # not settled
            [9.0, 4.9, 6.0, 6.0, 99.0],  # slow but inside every limit (no settling limit)
        ]
    )
    np.testing.assert_array_equal(spec.passed(rows, SPEC_COLUMNS), [True, False, False, True])


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"settling": 1.0}, r"spec: unknown field\(s\) settling; known: band"),
        ({"overshoot_pct_max": -1}, r"spec.overshoot_pct_max: must be finite and >= 0, got -1"),
        ("x", r"spec: expected a table of specification fields"),
    ],
)
def test_specification_from_dict_errors(table, match):
    with pytest.raises(ConfigError, match=match):
        Specification.from_dict(table)


def test_specification_round_trip_of_a_gains_file_record():
    spec = Specification(settling_s_max=1.2, steps_deg=(40.0,))
    assert Specification.from_dict(spec.to_dict()) == spec
    assert Specification.from_dict(Specification().to_dict()).settling_s_max == math.inf


# --------------------------------------------------------------------------- sampling
def test_box_matrix_equals_at_unit():
    u = iid_unit_samples(BOX.dimension, 25, seed=3)
    P = box_matrix(BOX, u)
    ref = np.array([p.to_vector() for p in BOX.at_unit(u)])
    np.testing.assert_array_equal(P, ref)
    # the tie K_t = K_m holds in every row
    from plant.parameters import PARAM_NAMES

    np.testing.assert_array_equal(P[:, PARAM_NAMES.index("K_t")], P[:, PARAM_NAMES.index("K_m")])


def test_box_matrix_ignores_the_loop_quantities():
    """modal_damping and gauge_gain are box dimensions but not design parameters: moving
    them changes no design-model parameter row (and the map does not fail on them)."""
    names = [iv.name for iv in BOX.intervals]
    assert names[-2:] == ["modal_damping", "gauge_gain"]
    u = iid_unit_samples(BOX.dimension, 5, seed=1)
    v = u.copy()
    v[:, -2:] = 1.0 - v[:, -2:]
    np.testing.assert_array_equal(box_matrix(BOX, u), box_matrix(BOX, v))
    loop_only = UncertaintyBox.from_spec({"modal_damping": {"min": 0.005, "max": 0.02}})
    np.testing.assert_array_equal(
        box_matrix(loop_only, np.array([[0.0], [1.0]])),
        np.tile(loop_only.nominal.to_vector(), (2, 1)),
    )
    with pytest.raises(ConfigError, match=r"u: expected 11 columns, got shape \(5, 9\)"):
        box_matrix(BOX, u[:, :9])


def test_iid_samples_seeded_and_uniform():
    a = iid_unit_samples(9, 4000, seed=11)
    np.testing.assert_array_equal(a, iid_unit_samples(9, 4000, seed=11))
    assert not np.array_equal(a, iid_unit_samples(9, 4000, seed=12))
    # each coordinate uniform on [0, 1): Kolmogorov-Smirnov at 0.1%
    for j in range(9):
        assert scipy.stats.kstest(a[:, j], "uniform").pvalue > 1e-3


@pytest.mark.parametrize("n", [0, -1])
def test_iid_samples_need_n_positive(n):
    with pytest.raises(ConfigError, match=rf"samples: expected a whole number >= 1, got {n}"):
        iid_unit_samples(3, n, seed=0)


def test_box_without_volume_is_refused():
    with pytest.raises(ConfigError, match=r"uncertainty.K_st: bounds must satisfy 0 < min < max"):
        UncertaintyBox.from_spec({"K_st": {"min": 1.5, "max": 1.5}})


# --------------------------------------------------------------------------- the run
@pytest.fixture(scope="module")
def mc():
    tuned = cl_law(CLGains(epsilon=2.2, c0=2.8))
    cands = [
        Candidate("tuned", tuned, SPEC),
        Candidate("paper", cl_law(), SPEC),
        Candidate("lqr", lqr_law(), SimulationSpec(duration=1.0, v_max=6.0)),
    ]
    spec = Specification(settling_s_max=0.9, peak_alpha_deg_max=10.0, overshoot_pct_max=1e3)
    return run_monte_carlo(cands, BOX, samples=24, seed=4, specification=spec, confidence=0.95)


@pytest.mark.slow
def test_metrics_equal_single_simulations(mc):
    plants = BOX.at_unit(mc.unit)
    for name, c in mc.controllers.items():
        law = {"tuned": cl_law(CLGains(epsilon=2.2, c0=2.8)), "paper": cl_law(), "lqr": lqr_law()}[
            name
        ]
        spec = SPEC if name != "lqr" else SimulationSpec(duration=1.0, v_max=6.0)
        for i in (0, 7, 23):
            m = simulate(law, plants[i], spec).metrics()
            ref = np.array([getattr(m, k) for k in METRIC_NAMES])
            fin = np.isfinite(ref)
            np.testing.assert_array_equal(np.isfinite(c.metrics[i]), fin)
            np.testing.assert_allclose(c.metrics[i][fin], ref[fin], rtol=1e-9, atol=1e-12)
        assert c.v_max == spec.v_max


@pytest.mark.slow
def test_yield_and_bound_consistent(mc):
    ts = METRIC_NAMES.index("settling_time_s")
    pa = METRIC_NAMES.index("peak_tip_deflection_deg")
    for c in mc.controllers.values():
        ok = np.isfinite(c.metrics[:, ts]) & (c.metrics[:, ts] <= 0.9) & (c.metrics[:, pa] <= 10)
        np.testing.assert_array_equal(c.passed, ok)
        assert c.violations == int((~ok).sum())
        assert c.yield_fraction == pytest.approx(ok.mean())
        assert c.bound == pytest.approx(violation_bound(c.violations, 24, 0.95))
    # the paper's gains never settle in 1 s: no plant passes
    assert mc.controllers["paper"].yield_fraction == 0.0
    assert mc.controllers["paper"].bound == 1.0


@pytest.mark.slow
def test_same_seed_same_plants_and_numbers(mc):
    again = run_monte_carlo(
        [Candidate("tuned", cl_law(CLGains(epsilon=2.2, c0=2.8)), SPEC)],
        BOX,
        samples=24,
        seed=4,
        specification=mc.specification,
        confidence=0.95,
    )
    np.testing.assert_array_equal(again.P, mc.P)
    np.testing.assert_array_equal(
        again.controllers["tuned"].metrics, mc.controllers["tuned"].metrics
    )


@pytest.mark.slow
def test_files_and_summary(mc, tmp_path):
    files = write_monte_carlo(mc, tmp_path)
    for f in files:
        assert (tmp_path / f).stat().st_size > 0
    doc = json.loads((tmp_path / "montecarlo.json").read_text())
    assert doc["samples"] == 24 and doc["seed"] == 4
    assert set(doc["controllers"]) == {"tuned", "paper", "lqr"}
    assert doc["controllers"]["paper"]["metrics"]["settling_time_s"]["worst"] == "inf"
    assert doc["spec"]["settling_s_max"] == 0.9 and doc["model"] == mc.model
    assert doc["verdict"]["passed"] is (mc.controllers["tuned"].violations == 0)
    data = np.load(tmp_path / "montecarlo_samples.npz")
    np.testing.assert_array_equal(data["metrics_lqr"], mc.controllers["lqr"].metrics)
    text = summary_markdown(mc)
    assert "| tuned:" in text and "Clopper-Pearson" in text


def test_run_errors():
    c = Candidate("a", cl_law(), SPEC)
    with pytest.raises(ConfigError, match=r"controllers: expected at least one"):
        run_monte_carlo([], BOX, samples=3)
    with pytest.raises(ConfigError, match=r"controllers: names must be distinct"):
        run_monte_carlo([c, c], BOX, samples=3)
    with pytest.raises(ConfigError, match=r"samples: expected a whole number >= 1, got 0"):
        run_monte_carlo([c], BOX, samples=0)
    with pytest.raises(ConfigError, match=r"^confidence: must be finite and in \(0, 1\)"):
        run_monte_carlo([c], BOX, samples=3, confidence=1.5)


# --------------------------------------------------------------------------- sampled loop
def test_sampled_loop_judges_every_step_by_the_spec():
    """On the sampled loop each plant's metrics are the worst over the spec's steps of the
    tune's hold-out records (spec_rows), and the verdict is the spec on them."""
    from tuner.sim.sampled_loop import discretise
    from tuner.tuning.specification import spec_rows

    law = cl_law(CLGains(epsilon=2.2, c0=2.8))
    spec = Specification(steps_deg=(50.0, 20.0))
    exp = SimulationSpec(duration=3.0)
    loop = LoopModel(n_modes=2)
    res = run_monte_carlo(
        [Candidate("tuned", law, exp)], BOX, specification=spec, loop=loop, samples=6, seed=5
    )
    c = res.controllers["tuned"]
    assert c.columns == SPEC_COLUMNS and c.metrics.shape == (6, len(SPEC_COLUMNS))
    plants = discretise(BOX.scenarios_at_unit(res.unit), loop)
    rows = spec_rows(law.K, plants, spec, duration=3.0, v_max=exp.v_max).reshape(2, 6, -1)
    np.testing.assert_allclose(c.metrics, rows.max(axis=0))
    np.testing.assert_array_equal(c.passed, spec.passed(c.metrics))
    assert res.model == loop.label and res.passed is (c.violations == 0)
    assert "sampled 2-mode loop" in summary_markdown(res).splitlines()[0]


def test_metric_summary_is_the_one_table():
    """tuner.sim.metrics.metric_summary: worst, median, best, mean (inf with a non-finite
    value) and the settled share; the spec summary's worst and median are its numbers."""
    from tuner.sim.metrics import metric_summary
    from tuner.tuning.specification import spec_summary

    rows = np.array([[1.0, 2.0, 3.0, 4.0, 5.0], [math.inf, 0.0, 1.0, 2.0, 3.0], [2.0] * 5])
    t = metric_summary(rows, SPEC_COLUMNS)
    assert t["count"] == 3 and t["settled_fraction"] == pytest.approx(2 / 3)
    assert t["settling_time_s"] == {"worst": math.inf, "median": 2.0, "best": 1.0, "mean": math.inf}
    assert t["overshoot_pct"]["mean"] == pytest.approx(4 / 3)
    s = spec_summary(rows, Specification())
    assert s["worst"] == {k: t[k]["worst"] for k in SPEC_COLUMNS}
    assert s["median"] == {k: t[k]["median"] for k in SPEC_COLUMNS}


def test_the_montecarlo_defaults_are_the_default_study_table():
    """[montecarlo] of default_study.toml is the one source of validate's defaults; the
    library's constants agree with it."""
    from tuner.analysis import montecarlo
    from tuner.tuning.config import default_config_document, montecarlo_settings

    table = montecarlo_settings(default_config_document()["montecarlo"])
    assert table == {
        "samples": montecarlo.DEFAULT_SAMPLES,
        "seed": montecarlo.DEFAULT_SEED,
        "confidence": montecarlo.DEFAULT_CONFIDENCE,
    }
