"""Pareto sweep (tuner/analysis/pareto.py) and the epsilon-constraint hook of TuneProblem.

Checks: the dominance filter on hand-made points; every epsilon-constrained point meets its
bound; the surrogate front is monotone; anchors are the extremes; the exact metrics in
pareto.json equal fresh simulations of each point's gains; the front in the file is
non-dominated and monotone; warm starts need fewer iterations than cold ones; the paths of
a study config are relative to the study's folder.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from _configs import DESIGN_BOX

from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from tuner.analysis.pareto import (
    ParetoConfig,
    build_sweep_problem,
    non_dominated,
    run_pareto,
    sweep,
)
from tuner.analysis.study_kinds import pareto_config_from_mapping
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import write_gains_file
from tuner.sim.closed_loop import DESIGN_MODEL_LABEL, simulate
from tuner.tuning.objective import ObjectiveWeights
from tuner.tuning.optimiser import FEAS_TOL

# The sweep's machinery, on the continuous design model and its box (the sampled loop is
# the default model of `cltune pareto`; its NLP is tested in tests/test_tune_cli.py).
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
scenarios = 2
multistart = 0
max_iter = 60
jit = "off"
holdout_samples = 0
"""
)
PCFG = ParetoConfig(
    points=5, modes=("epsilon,c0",), grid=3, grid_scenarios=2, optimum="none", max_iter=60
)


@pytest.fixture(scope="module")
def cfg(study_config):
    return study_config(TINY)


@pytest.fixture(scope="module")
def scenarios(cfg):
    return cfg.box.sample(cfg.scenarios, seed=cfg.seed)


@pytest.fixture(scope="module")
def problem(cfg, scenarios):
    return build_sweep_problem(cfg, scenarios, PCFG, "epsilon,c0")


@pytest.fixture(scope="module")
def warm(cfg, scenarios, problem):
    return sweep(cfg, scenarios, PCFG, "epsilon,c0", problem=problem, warm=True)


@pytest.fixture(scope="module")
def long_cfg(study_config):
    """TINY with 2 s records: settled means 0.5 s inside the band before the record ends."""
    return study_config(TINY.replace("duration_s = 1.0", "duration_s = 2.0"))


@pytest.fixture(scope="module")
def run(long_cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("pareto")
    doc = run_pareto(long_cfg, PCFG, out)
    return out, doc


# --------------------------------------------------------------------------- dominance
def test_non_dominated_by_hand():
    pts = [(1.0, 5.0), (2.0, 3.0), (2.5, 3.5), (3.0, 1.0), (1.0, 6.0), (math.inf, 0.1), (4.0, 1.0)]
    # (2.5, 3.5) is beaten by (2, 3); (1, 6) by (1, 5); (4, 1) by (3, 1); inf never kept
    assert non_dominated(pts) == [0, 1, 3]
    assert non_dominated([(1.0, 1.0), (1.0, 1.0)]) == [0]  # exact ties: one kept
    assert non_dominated([]) == []


# --------------------------------------------------------------------------- the sweep
@pytest.mark.slow
def test_every_point_meets_its_bound(warm):
    assert len(warm.points) == PCFG.points
    assert len(warm.epsilons) == PCFG.points - 2
    for p in warm.points[1:-1]:
        assert p.feasible, p.status
        assert p.f2 <= p.epsilon * (1 + 1e-6) + 1e-9


@pytest.mark.slow
def test_surrogate_front_is_monotone(warm):
    pts = [p for p in warm.points if p.feasible]
    f1 = [p.f1 for p in pts]
    f2 = [p.f2 for p in pts]
    # tighter deflection bounds can only cost settling (local solutions: small slack)
    assert all(b >= a * (1 - 1e-3) for a, b in itertools.pairwise(f1))
    assert all(b <= a * (1 + 1e-3) for a, b in itertools.pairwise(f2))
    # anchors are the extremes
    assert pts[0].f1 <= min(f1) * (1 + 1e-3)
    assert pts[-1].f2 <= min(f2) * (1 + 1e-3)


@pytest.mark.slow
def test_warm_and_cold_sweeps_solve_the_same_bounds(cfg, scenarios, problem, warm):
    # Properties only (issue 19): the same bounds, every feasible point within its bound and
    # its f1, f2 the problem's own values at its gains. How many iterations each sweep takes
    # and which local optimum each solve reaches are the solver's path: not compared.
    cold = sweep(
        cfg, scenarios, PCFG, "epsilon,c0", problem=problem, warm=False, epsilons=warm.epsilons
    )
    assert [p.epsilon for p in cold.points[1:-1]] == warm.epsilons
    assert cold.iterations == sum(p.iterations for p in cold.points)
    for p in cold.points[1:-1]:
        if p.feasible:  # within the bound up to the solver's feasibility tolerance
            assert p.f2 <= p.epsilon + FEAS_TOL
    for p in (*warm.points, *cold.points):
        if p.feasible:
            z = problem.map.from_gains(p.gains)
            assert p.f1 == pytest.approx(problem.aggregate_value(problem.objectives(z)), rel=1e-9)


@pytest.mark.slow
def test_hook_leaves_the_plain_problem_alone(cfg, scenarios, problem):
    """(1, 0) weights and no bound: the plain min-ITAE problem of the same config."""
    from dataclasses import replace

    from tuner.tuning.optimiser import TuneProblem

    plain = TuneProblem(replace(cfg, weights=PCFG.primary), scenarios, mode="epsilon,c0")
    z0 = plain.map.from_gains(cfg.start)
    a = plain.solve_from(z0)
    # the same objective, compared at the same points (not where two solves stop: issue 19)
    for z in (z0, plain.map.from_gains(a.gains)):
        assert plain.evaluate(z)[1] == pytest.approx(problem.evaluate(z)[1], rel=1e-10)
    with pytest.raises(ConfigError, match=r"secondary_objectives: this problem has no"):
        plain.secondary_objectives(z0)


# --------------------------------------------------------------------------- the file
@pytest.mark.slow
def test_pareto_json_front_is_non_dominated_and_monotone(run):
    out, _ = run
    on_disk = json.loads((out / "pareto.json").read_text())
    assert on_disk["points"], "no point on the front"
    pts = [
        (
            p["exact_worst"]["worst_settling_time_s"],
            p["exact_worst"]["worst_peak_tip_deflection_deg"],
        )
        for p in on_disk["points"]
    ]
    assert all(math.isfinite(x) for x, _ in pts)
    for i, (x, y) in enumerate(pts):
        for j, (qx, qy) in enumerate(pts):
            if i != j:
                assert not (qx <= x and qy <= y and (qx < x or qy < y))
    xs = [x for x, _ in pts]
    ys = [y for _, y in pts]
    assert xs == sorted(xs)
    assert all(b < a for a, b in itertools.pairwise(ys))
    for p in on_disk["points"]:
        assert set(p["gains"]) == {"a1", "a2", "a3", "epsilon", "c0"}
        assert p["objectives"]["deflection_surrogate_f2"] > 0
    assert (out / "pareto.png").stat().st_size > 10_000
    assert (out / "heatmaps.png").stat().st_size > 10_000
    assert on_disk["settings"]["model"] == DESIGN_MODEL_LABEL


@pytest.mark.slow
def test_exact_metrics_are_fresh_simulations(run, long_cfg, scenarios):
    _, doc = run
    cfg = long_cfg
    for p in doc["points"][:2]:
        law = cl_law(CLGains(**p["gains"]), cfg.nominal, cfg.friction)
        ms = [simulate(law, s, cfg.spec).metrics() for s in scenarios]
        assert p["exact_worst"]["worst_settling_time_s"] == pytest.approx(
            max(m.settling_time_s for m in ms), rel=1e-12
        )
        assert p["exact_worst"]["worst_peak_tip_deflection_deg"] == pytest.approx(
            max(m.peak_tip_deflection_deg for m in ms), rel=1e-9
        )
    paper = doc["paper"]["paper ε=30"]["exact_worst"]
    assert paper["worst_settling_time_s"] == math.inf  # the paper's gains do not settle


@pytest.mark.slow
def test_heatmap_grid(run, cfg):
    out, _ = run
    hm = json.loads((out / "heatmaps.json").read_text())
    assert len(hm["epsilon"]) == 3 and len(hm["c0"]) == 3
    grid = np.array(hm["worst_peak_command_V"], dtype=float)
    assert grid.shape == (3, 3)
    # the commanded voltage at t = 0 grows with epsilon (the law's K_theta ~ epsilon)
    assert np.all(np.diff(grid, axis=1) > 0)


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"points": 1}, r"pareto.points: expected a whole number >= 2, got 1"),
        ({"modes": ["eps"]}, r"pareto.modes: expected one or more of all, epsilon,c0"),
        ({"grid": 1}, r"pareto.grid: expected 0 or a whole number >= 2"),
        ({"grid_c0": [1.0, 0.1]}, r"pareto.grid_c0: expected \[min, max\] with 0 < min < max"),
        ({"colour": "red"}, r"pareto: unknown key\(s\) colour"),
        ({"primary": {"settling": 1.0}}, r"pareto.primary: unknown term\(s\) settling"),
        ({"secondary": {"itae": 0.0}}, r"pareto.secondary: objective: all weights are zero"),
        ({"anchor_weight": 0.0}, r"pareto.anchor_weight: must be finite and in \(0, 1\)"),
    ],
)
def test_config_errors(table, match):
    with pytest.raises(ConfigError, match=match):
        pareto_config_from_mapping(table)


def test_secondary_peak_p_must_match(cfg, scenarios):
    from tuner.tuning.optimiser import TuneProblem

    with pytest.raises(ConfigError, match=r"secondary objective: peak_p must equal"):
        TuneProblem(cfg, scenarios, secondary=ObjectiveWeights(alpha_peak=1.0, peak_p=4))


def test_the_weighted_sweep_runs_on_the_design_model(cfg, scenarios):
    """One tuning path per model: the sweep's NLP is the design model's. A study on the
    sampled loop (the default study's loop.model) is moved there by run_pareto
    (on_design_model), and the NLP refuses it as it is."""
    import dataclasses

    from tuner.analysis.pareto import on_design_model

    sampled = dataclasses.replace(cfg, objective="spec", loop_model="sampled")
    with pytest.raises(ConfigError, match=r"^tune\.objective: 'weighted' with loop\.model"):
        build_sweep_problem(sampled, scenarios, PCFG, "epsilon,c0")
    moved = on_design_model(sampled)
    assert (moved.objective, moved.loop_model) == ("weighted", "design")
    assert dataclasses.replace(moved, objective=cfg.objective) == cfg  # nothing else changes


def test_run_pareto_default_paths(tmp_path: Path):
    assert PCFG.modes == ("epsilon,c0",)
    assert ParetoConfig().points == 15


# --------------------------------------------------------------------------- studies
def _study_folder(tmp_path: Path, text: str) -> Path:
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "config.toml").write_text(text, encoding="utf-8")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    return folder


@pytest.mark.slow  # 8 s: the heat map's fast corner is sub-stepped (closed_loop.rk4_substeps)
def test_study_paths_are_relative_to_the_study_folder(tmp_path, monkeypatch):
    """``[pareto] optimum = "gains.json"`` is the study folder's file, whatever the current
    folder; its (epsilon, c0) is marked on the heat maps."""
    from tuner.analysis.studies import run_study

    folder = _study_folder(
        tmp_path,
        '[study]\nkind = "pareto"\n[pareto]\npoints = 2\nmodes = ["epsilon,c0"]\ngrid = 2\n'
        'grid_scenarios = 1\nmax_iter = 60\noptimum = "gains.json"\n' + TINY,
    )
    write_gains_file(folder / "gains.json", CLGains(epsilon=2.6, c0=5.0), FlexibleLinkParams())
    monkeypatch.chdir(tmp_path / "elsewhere")
    run_study(str(folder), tmp_path / "out")
    hm = json.loads((tmp_path / "out" / "heatmaps.json").read_text())
    assert hm["optimum"] == {"epsilon": 2.6, "c0": 5.0}


def test_study_gains_file_is_looked_up_in_the_study_folder(tmp_path, monkeypatch):
    from tuner.analysis.studies import run_study

    folder = _study_folder(tmp_path, '[study]\nkind = "sensitivity"\ngains = "nope.json"\n' + TINY)
    (tmp_path / "elsewhere" / "nope.json").write_text("{}", encoding="utf-8")  # not this one
    monkeypatch.chdir(tmp_path / "elsewhere")
    with pytest.raises(ConfigError, match=re.escape(str(folder / "nope.json"))):
        run_study(str(folder), tmp_path / "out")


# --------------------------------------------------------------------------- spec sweep margins
def test_spec_pareto_references_report_margins_on_the_loop_that_runs(study_config):
    """Each reference (and each point, by the same call in ``_checked``) carries the margins of
    its gains on the hold-out set and the corners, equal to margin_check's; an unstable
    reference reports none; the table shows them."""
    from _configs import TINY_SPEC

    from tuner.analysis import spec_pareto
    from tuner.control.baselines import lqr_law
    from tuner.tuning.margin_terms import margin_check

    cfg = study_config(TINY_SPEC)
    holdout = cfg.box.sample_scenarios(2, seed=cfg.holdout_seed, method=cfg.sampler)
    checks = spec_pareto._make_checks(cfg, holdout, cfg.scenario_sets()["corners"])
    lqr = lqr_law(cfg.nominal).K
    refs = spec_pareto._references(cfg, lqr, checks)
    spec = cfg.specification
    for r in refs.values():
        m = r["margins"]
        assert m["sets"] == {"holdout": 2, "corners": 4}
        assert all("sampled 3-mode loop" in v for v in m["models"].values())
        check = margin_check(
            np.array(r["K"]),
            checks.gate,
            disk_min=spec.disk_margin_min,
            delay_min_s=spec.delay_margin_s_min,
        )
        assert m["met"] is check["met"]
        for src, w in check["worst"].items():
            v = w["disk"]["value"]
            assert m["worst"][src]["disk"]["value"] == v
    for r in refs.values():  # an unstable reference (PFL here) reports no margin
        disk = min(w["disk"]["value"] for w in r["margins"]["worst"].values())
        assert (disk == 0) is (not r["stable"])
        assert r["stable"] or not r["margins"]["met"]
    doc = {
        "model": cfg.loop.label,
        "spec": spec.to_dict(),
        "family": cfg.families[0],
        "points": [{"peak_alpha_deg_max": 4.0, "met": False}],
        "references": refs,
        "time_s": 1.0,
    }
    text = spec_pareto.spec_pareto_markdown(doc)
    assert "worst disk / delay margin" in text and "disk_margin_min 0.3" in text
    for name, r in refs.items():
        row = next(ln for ln in text.splitlines() if ln.startswith(f"| {name} |"))
        assert ("unstable: none" in row) is (not r["stable"])
