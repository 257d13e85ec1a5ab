"""Tuning to a specification (tuner.tuning: specification, spec_tuning, spec_job).

Cross-checks: the smooth quantities and their derivatives against finite differences and
against the exact metrics (the KS maximum is never below the true one), the linear shortcut
of the smaller steps against simulating them, and the end-to-end job as a user runs it.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import shutil

import numpy as np
import pytest
from _cli import run_cli as _run
from _configs import TINY_SPEC
from _schema import assert_gains_schema

from plant.errors import ConfigError
from plant.parameters import ACTUATOR_LIMIT_V
from tuner.cli import main
from tuner.control.baselines import lqr_law
from tuner.sim.sampled_loop import discretise, simulate_sampled
from tuner.tuning import shipping
from tuner.tuning.config import load_tune_config
from tuner.tuning.spec_search import tune_to_spec
from tuner.tuning.spec_terms import SpecTerms, _ks
from tuner.tuning.spec_tuning import SpecProblem
from tuner.tuning.spec_tuning import spec_check as spec_check_of
from tuner.tuning.specification import Specification, spec_rows, spec_summary


@pytest.fixture(scope="module")
def cfg(study_config):
    return study_config(TINY_SPEC)


@pytest.fixture(scope="module")
def scenarios(cfg):
    return cfg.box.sample_scenarios(3, seed=cfg.seed)


# --------------------------------------------------------------------------- the spec
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"overshoot_pct_max": -1.0}, r"overshoot_pct_max: must be finite and >= 0"),
        ({"peak_alpha_deg_max": 0.0}, r"peak_alpha_deg_max: must be finite and > 0"),
        ({"settling_s_max": 0.0}, r"settling_s_max: expected a time > 0"),
        ({"band": 1.0}, r"band: must be a fraction in \(0, 1\)"),
        ({"steps_deg": []}, r"steps_deg: expected non-zero step sizes"),
        ({"steps_deg": [50.0, 0.0]}, r"steps_deg: expected non-zero"),
        ({"steps_deg": [30.0, 30.0]}, r"steps_deg: step sizes must differ"),
        ({"steps_deg": 50.0}, r"steps_deg: expected a list"),
        ({"horizon_s": 0.4}, r"horizon_s: must exceed settle_hold_s"),
    ],
)
def test_bad_specifications_name_the_field(changes, message) -> None:
    with pytest.raises(ConfigError, match=message):
        Specification(**changes)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"spec": {"families": ["nope"]}}, r"spec.families: expected one of"),
        ({"spec": {"families": "keep"}}, r"spec.families: expected a list"),
        ({"spec": {"overshoot_pct_max": -2}}, r"spec.overshoot_pct_max: must be finite and >= 0"),
        ({"spec": {"exchange_seed": 1}}, r"spec.exchange_seed: must differ"),
        ({"tune": {"aggregate": "mean"}}, r"tune.aggregate: the spec objective"),
        ({"loop": {"model": "design"}}, r"tune.objective: 'spec' tunes on the sampled loop"),
    ],
)
def test_bad_spec_configs_are_refused(table, message) -> None:
    with pytest.raises(ConfigError, match=message):
        load_tune_config(overrides=table)


def test_steps_are_ordered_largest_first() -> None:
    s = Specification(steps_deg=(30.0, -50.0, 10.0))
    np.testing.assert_allclose(np.degrees(s.steps_rad), [-50.0, 30.0, 10.0])


def test_spec_summary_by_hand() -> None:
    spec = Specification(overshoot_pct_max=5.0, peak_alpha_deg_max=6.0)
    rows = np.array(
        [
            [0.5, 1.0, 3.0, 3.5, 2.0],
            [0.9, 6.0, 5.0, 6.5, 3.0],
            [math.inf, 0.0, 1.0, 1.0, 1.0],
        ]
    )
    s = spec_summary(rows, spec)
    assert not s["met"]
    assert s["worst"]["settling_time_s"] == math.inf
    assert s["median"]["overshoot_pct"] == 1.0
    assert s["settled_fraction"] == pytest.approx(2 / 3)
    text = "; ".join(s["violations"])
    assert "not settled: 1 of 3" in text
    assert "overshoot_pct 6 % > 5 % (1 of 3 records)" in text
    assert "peak_alpha_read_deg 6.5 deg > 6 deg (1 of 3 records)" in text
    assert "peak_tip_deflection_deg" not in text.replace("peak_alpha_read_deg", "")
    assert spec_summary(rows[:1], spec)["met"]


@pytest.mark.slow
def test_smaller_steps_by_the_linear_shortcut_equal_simulating_them(cfg, scenarios) -> None:
    pl = discretise(scenarios, cfg.loop)
    spec = cfg.specification
    for K in (lqr_law(cfg.nominal).K, lqr_law(cfg.nominal).K * 0.3):  # saturating, linear
        fast = spec_rows(K, pl, spec, duration=2.5, v_max=ACTUATOR_LIMIT_V)
        ref = []
        for d in spec.steps_rad:
            rec = simulate_sampled(K, pl, theta_d=float(d), duration=2.5, v_max=ACTUATOR_LIMIT_V)
            m = rec.metrics_rows()
            read = np.degrees(np.max(np.abs(rec.alpha_meas), axis=1))
            ref.append(np.column_stack([m[:, 0], m[:, 1], m[:, 2], read, m[:, 3]]))
        np.testing.assert_allclose(fast, np.vstack(ref), rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- smooth terms
def test_ks_is_an_upper_bound_within_log_n_over_rho() -> None:
    rng = np.random.default_rng(3)
    v = rng.normal(size=(5, 400))
    ks, w = _ks(v, 50.0)
    assert np.all(ks >= v.max(axis=1))
    assert np.all(ks <= v.max(axis=1) + math.log(400) / 50.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)


@pytest.mark.slow
def test_spec_terms_bound_the_exact_quantities(cfg, scenarios) -> None:
    pl = discretise(scenarios, cfg.loop)
    spec = cfg.specification
    terms = SpecTerms(pl, spec, v_max=ACTUATOR_LIMIT_V, smoothness=cfg.smoothness, use_jit=False)
    K = lqr_law(cfg.nominal).K * 0.5
    T = np.full(terms.records, 0.8)
    vals, _, _ = terms(K, T)
    rows = spec_rows(K, pl, spec, duration=spec.horizon_s, v_max=ACTUATOR_LIMIT_V)
    a_max = spec.peak_alpha_deg_max
    assert np.all(vals[1] >= rows[:, 1] - 0.01)  # overshoot KS >= exact (smooth clamp: 0.01 %)
    assert np.all(vals[2] >= (rows[:, 2] / a_max) ** 2 * (1 - 1e-3))
    assert np.all(vals[3] >= (rows[:, 3] / a_max) ** 2 * (1 - 1e-3))
    # band: w >= sigmoid(4) from T on, so KS >= 0.98 max e^2 over the samples after T
    rec = simulate_sampled(
        K, pl, theta_d=float(spec.steps_rad[0]), duration=spec.horizon_s, v_max=ACTUATOR_LIMIT_V
    )
    d = float(spec.steps_rad[0])
    e2 = ((rec.tip - d) / (spec.band * abs(d))) ** 2
    after = rec.t >= 0.8
    assert np.all(vals[0][: pl.size] >= 0.98 * e2[:, after].max(axis=1) * (1 - 1e-6))


@pytest.mark.slow
def test_spec_terms_derivatives_match_finite_differences(cfg, scenarios) -> None:
    pl = discretise(scenarios[:2], cfg.loop)
    terms = SpecTerms(
        pl, cfg.specification, v_max=ACTUATOR_LIMIT_V, smoothness=cfg.smoothness, use_jit=False
    )
    K = lqr_law(cfg.nominal).K * 0.6
    T = np.full(terms.records, 0.7)
    _, dK, dT = terms(K, T)
    for j in range(4):
        h = 1e-6 * max(1.0, abs(K[j]))
        e = np.zeros(4)
        e[j] = h
        fd = (terms(K + e, T)[0] - terms(K - e, T)[0]) / (2 * h)
        np.testing.assert_allclose(dK[:, :, j], fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())
    h = 1e-6
    fd = (terms(K, T + h)[0][0] - terms(K, T - h)[0][0]) / (2 * h)
    np.testing.assert_allclose(dT, fd, rtol=1e-4, atol=1e-8)


@pytest.mark.slow
def test_constraint_jacobian_matches_finite_differences(cfg, scenarios) -> None:
    pr = SpecProblem(cfg, scenarios[:2], friction="compensate")
    z = pr.match(lqr_law(cfg.nominal).K * 0.7)
    assert z is not None
    x = np.append(z, 0.9)
    _, J = pr.constraints(x)
    for i in range(x.size):
        h = 1e-6 * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        fd = (pr.constraints(xp)[0] - pr.constraints(xm)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, rtol=1e-4, atol=1e-6 * max(1.0, np.abs(fd).max()))


# --------------------------------------------------------------------------- solves
@pytest.mark.slow
def test_solve_meets_the_spec_exactly_and_T_is_the_exact_settling_time(cfg, scenarios) -> None:
    pr = SpecProblem(cfg, scenarios, friction="compensate")
    sol = pr.solve(pr.match(lqr_law(cfg.nominal).K))
    assert sol.met, (sol.status, sol.exact["violations"])  # the exact check, not SLSQP's status
    # the smooth band constraint holds from T on: the exact settling time is at most T
    # (to the 1 % the shifted step leaves) and not much below it (T is minimised)
    assert sol.worst_settling_s <= sol.value + 2e-3
    assert sol.worst_settling_s >= sol.value - 0.02
    w = sol.exact["worst"]
    assert w["overshoot_pct"] <= cfg.specification.overshoot_pct_max
    assert max(w["peak_tip_deflection_deg"], w["peak_alpha_read_deg"]) <= 6.0
    # a tighter deflection limit is met exactly (which settling time each local solve
    # reaches is the solver's path: not compared, issue 19)
    tight = dataclasses_replace_spec(cfg, peak_alpha_deg_max=4.0)
    sol4 = SpecProblem(tight, scenarios, friction="compensate").solve(sol.z)
    assert sol4.met, sol4.exact["violations"]
    w4 = sol4.exact["worst"]
    assert max(w4["peak_tip_deflection_deg"], w4["peak_alpha_read_deg"]) <= 4.0


def dataclasses_replace_spec(cfg, **changes):
    import dataclasses

    return dataclasses.replace(cfg, specification=dataclasses.replace(cfg.specification, **changes))


@pytest.mark.slow
def test_cvar_solve_meets_the_spec(cfg, scenarios) -> None:
    # Both aggregates' solves meet the spec exactly; comparing the values two local solves
    # stop at is the solver's path, not a property (issue 19).
    import dataclasses

    c = dataclasses.replace(cfg, aggregate="cvar", cvar_beta=0.5)
    pr = SpecProblem(c, scenarios, friction="compensate")
    z0 = pr.match(lqr_law(cfg.nominal).K)
    sol = pr.solve(z0)
    assert sol.met, sol.exact["violations"]
    assert math.isfinite(sol.value) and sol.worst_settling_s <= cfg.spec.duration


@pytest.mark.slow
def test_the_cl_family_reaches_the_unstructured_optimum(cfg, scenarios) -> None:
    # a1 fixed, (a2, a3, eps, c0) free: z -> K is locally onto, so the CL structure costs
    # nothing against a free K on this problem (docs/tuning.md)
    lqr = lqr_law(cfg.nominal).K
    cl = tune_to_spec(cfg, scenarios, [], friction="compensate", start_K=[lqr])
    free = tune_to_spec(
        cfg, scenarios, [], friction="compensate", structure="unstructured", start_K=[lqr]
    )
    assert cl.met and free.met
    # the property, not two solves' end points (issue 19): the CL family reproduces the
    # unstructured result's gain row, so it reaches whatever a free K reaches
    z = cl.problem.match(free.best.K)
    assert z is not None
    np.testing.assert_allclose(cl.problem.K_of(z)[0], free.best.K, rtol=1e-6)


# --------------------------------------------------------------------------- the job
@pytest.fixture(scope="module")
def tiny_job(tmp_path_factory):
    """The tiny spec tune into a folder that holds a corrupt gains.json (its stderr kept in
    ``stderr.txt`` beside the folder)."""
    d = tmp_path_factory.mktemp("specjob")
    cfg = d / "tiny.toml"
    cfg.write_text(TINY_SPEC, encoding="utf-8")
    out = d / "out"
    out.mkdir()
    (out / "gains.json").write_text("{not json", encoding="utf-8")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["tune", "--config", str(cfg), "--out", str(out)])
    (d / "stderr.txt").write_text(err.getvalue(), encoding="utf-8")
    return code, out


@pytest.mark.slow
def test_spec_tune_reports_and_replaces_an_invalid_gains_json(tiny_job) -> None:
    """One shipping path: like the weighted job (tests/test_tune_cli.py,
    test_tune_writes_every_output), the spec job says that the folder's invalid gains.json
    will be replaced, and replaces it (no gains.new.json)."""
    code, out = tiny_job
    assert code == 0
    stderr = (out.parent / "stderr.txt").read_text(encoding="utf-8")
    assert "tune: existing gains.json is invalid and will be replaced" in stderr
    assert assert_gains_schema(out / "gains.json")["validation"]["verdict"] == "pass"
    assert not (out / "gains.new.json").exists()


@pytest.mark.slow
def test_spec_tune_writes_gains_that_meet_the_spec(tiny_job) -> None:
    code, out = tiny_job
    assert code == 0
    for name in ("gains.json", "metrics.json", "report.md", "envelope.png", "response_nominal.png"):
        assert (out / name).is_file(), name
    gains = assert_gains_schema(out / "gains.json")  # the file the default tune writes
    assert gains["validation"]["verdict"] == "pass"
    assert gains["sampling"]["rate_hz"] == gains["validation"]["loop"]["rate_hz"]
    robust = gains["metrics"]["robust"]
    assert robust["holdout"]["met"] and robust["tuning"]["met"]
    report = (out / "report.md").read_text()
    assert report.splitlines()[2].startswith("| quantity | spec | tuned")
    assert "**use these gains: gains.json**" in report
    m = json.loads((out / "metrics.json").read_text())
    assert m["objective"] == "spec"
    assert set(m["families"]) == {"compensate", "keep"}
    assert m["shipped_family"] in m["families"]


@pytest.mark.slow
def test_the_spec_judge_keeps_a_folders_gains_only_when_they_meet_the_spec_as_fast(
    tiny_job, cfg, scenarios
) -> None:
    """The spec job's comparison on the one shipping path: the folder's validated gains are
    kept when they meet the spec on the tuning scenarios and settle no slower than the new
    result; a faster new result replaces them."""
    from tuner.control.gains_file import load_gains_file
    from tuner.tuning.spec_job import _judge

    code, out = tiny_job
    assert code == 0
    old = load_gains_file(out / "gains.json")
    plants = discretise(scenarios, cfg.loop)
    t_old = spec_check_of(old.K, plants, cfg)
    assert t_old["met"]

    def judge(new_t: float) -> tuple[bool, str]:
        table = {"tuned (keep)": {"tuning": {"worst": {"settling_time_s": new_t}}}}
        return _judge(cfg, {"tuning": plants}, table, "keep")(old)

    slowest = t_old["worst"]["settling_time_s"]
    kept, why = judge(slowest)
    assert kept and why.startswith("kept the existing gains.json: it meets the spec")
    assert judge(slowest - 1e-3) == (False, "")


@pytest.mark.slow
def test_infeasible_spec_exits_4_and_names_the_binding_limit(tmp_path, capsys) -> None:
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        TINY_SPEC.replace("[spec]\n", '[spec]\nfamilies = ["compensate"]\n'), encoding="utf-8"
    )
    out = tmp_path / "out"
    code, stdout, stderr = _run(
        ["tune", "--config", str(cfg), "--out", str(out), "--peak-alpha-max", "0.5"], capsys
    )
    assert code == 4, stderr
    assert not (out / "gains.json").exists()
    assert "the tuner found no gains that meet the specification" in stdout
    assert "peak deflection (gauge and true)" in stdout and "BINDING" in stdout
    # no earlier result: still failed-* names, so a report.md always belongs to a gains.json
    failed_files = {"failed-report.md", "failed-metrics.json"}
    failed_files |= {"failed-envelope.png", "failed-response_nominal.png"}  # the best candidate
    assert {p.name for p in out.iterdir()} == failed_files
    assert f"tune: the failed run's report is {out / 'failed-report.md'}\n" in stderr
    report = (out / "failed-report.md").read_text()
    assert "The tuner found no gains that meet the specification" in report
    assert "(limit 0.5 deg): BINDING" in report
    # every limit with the value reached, the bound and by how much it binds (issue 19)
    assert "Every limit, **compensate** family: its best candidate" in report
    for limit in ("overshoot", "peak deflection (gauge)", "peak deflection (true)"):
        assert f"| {limit} | <= " in report, limit
    assert "| settling time (minimised; must settle in the record) | <= " in report
    assert "| peak command (clamp) | clamped at 4.2 V |" in report
    assert "| decay, tuning scenarios | >= 0.1 1/s |" in report
    assert re.search(r"\| peak deflection \(gauge\) \| <= 0\.5 deg \| [\d.]+ deg \| ", report)
    assert "**yes" in report  # some limit binds; which one is the candidate's: not asserted
    assert "binding (compensate): " in stdout
    limits = json.loads((out / "failed-metrics.json").read_text())["families"]["compensate"]
    rows = {r["limit"]: r for r in limits["limits"]}
    assert rows["peak deflection (true)"]["bound"] == 0.5
    assert rows["peak deflection (gauge)"]["bound"] == 0.5
    assert any(r["binds"] for r in rows.values())
    for r in rows.values():
        assert r["binds"] == (r["kind"] != "clamped at" and not float(r["by"]) <= 1e-9)
    # a failed run draws its best candidate, not shipped, against the paper's gains
    assert "Figures: `failed-envelope.png` (hold-out, largest step) and " in report
    assert "the best candidate (not shipped) against the paper's" in report
    assert json.loads((out / "failed-metrics.json").read_text())["shipped_family"] is None


@pytest.mark.slow
def test_failed_tune_leaves_the_earlier_result_untouched(tiny_job, tmp_path, capsys) -> None:
    # issue 10: a failed tune kept gains.json but overwrote metrics.json and report.md, which
    # then said "no gains file was written" beside the earlier run's gains and plots
    code, earlier = tiny_job
    assert code == 0
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        TINY_SPEC.replace("[spec]\n", '[spec]\nfamilies = ["compensate"]\n'), encoding="utf-8"
    )
    argv = ["tune", "--config", str(cfg), "--out", str(out), "--peak-alpha-max", "0.5"]
    code, stdout, stderr = _run(argv, capsys)
    assert code == 4, stderr
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {k: after[k] for k in before} == before
    assert set(after) - set(before) == {
        "failed-report.md",
        "failed-metrics.json",
        "failed-envelope.png",
        "failed-response_nominal.png",
    }
    named = [ln for ln in stderr.splitlines() if "failed-report.md" in ln]
    assert named == [
        f"tune: the failed run's report is {out / 'failed-report.md'} (gains.json, report.md, "
        "metrics.json, response_nominal.png, envelope.png: an earlier run's, untouched)"
    ]
    failed = (out / "failed-report.md").read_text()
    assert "No gains file was written" in failed and "is an earlier run's" in failed
    assert "**use these gains: gains.json**" in (out / "report.md").read_text()
    assert "(gains.json not written)" in stdout


def test_a_run_that_ships_removes_an_earlier_failed_runs_files(tmp_path) -> None:
    stale = [tmp_path / f"failed-{n}" for n in shipping.RUN_FILES]
    for path in stale:
        path.write_text("old attempt", encoding="utf-8")
    (tmp_path / "failed-notes.txt").write_text("not ours", encoding="utf-8")
    lines: list[str] = []
    shipping.close_folder(tmp_path, failed=False, progress=lines.append)
    assert not any(p.exists() for p in stale)
    assert (tmp_path / "failed-notes.txt").exists()  # only the tune's own names go
    assert lines == []
    shipping.close_folder(tmp_path, failed=True, progress=lines.append)
    assert lines == [f"tune: the failed run's report is {tmp_path / 'failed-report.md'}"]


def test_bad_spec_flags_are_refused(tmp_path, capsys) -> None:
    code, _, err = _run(["tune", "--steps", "50,abc", "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert "--steps: expected step sizes in deg" in err
    code, _, err = _run(["tune", "--overshoot-max", "-3", "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert "spec.overshoot_pct_max: must be finite and >= 0" in err


def test_spec_rows_read_alpha_and_true_alpha_differently(cfg, scenarios) -> None:
    # the gauge reads root strain: its alpha differs from the true tip deflection
    pl = discretise(scenarios, cfg.loop)
    K = lqr_law(cfg.nominal).K
    rows = spec_rows(K, pl, cfg.specification, duration=2.5, v_max=ACTUATOR_LIMIT_V)
    assert np.all(rows[:, 3] != rows[:, 2])


# --------------------------------------------------------------------------- the sweep
@pytest.mark.slow
def test_spec_pareto_is_monotone_and_marks_its_points(tmp_path, capsys) -> None:
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        TINY_SPEC.replace("[spec]\n", '[spec]\nfamilies = ["compensate"]\n'), encoding="utf-8"
    )
    out = tmp_path / "p"
    code, _, stderr = _run(
        ["pareto", "--config", str(cfg), "--alpha-limits", "4,8", "--out", str(out)], capsys
    )
    assert code == 0, stderr
    assert "pareto: 2/2" in stderr and "to go]" in stderr  # progress with an estimate
    doc = json.loads((out / "pareto.json").read_text())
    pts = {p["peak_alpha_deg_max"]: p for p in doc["points"]}
    assert set(pts) == {4.0, 8.0} and all(p["met"] for p in pts.values())
    # a tighter deflection limit cannot settle faster; each point is within its own limit
    assert pts[4.0]["worst_settling_s"] >= pts[8.0]["worst_settling_s"] - 1e-3
    for a, p in pts.items():
        w = p["holdout"]["worst"]
        assert max(w["peak_tip_deflection_deg"], w["peak_alpha_read_deg"]) <= a * 1.02
        assert p["verdict"] in ("pass", "fail")
        # each point's stability: the loop that runs and the same loop with 5 modes
        assert p["hifi_loop_check"]["model"].startswith("sampled 5-mode loop")
        both = (p["loop_check"]["verdict"], p["hifi_loop_check"]["verdict"]) == ("pass", "pass")
        assert p["stable"] is both
        assert p["verdict"] == "fail" or p["stable"]
        # each point's margins on the loop that runs (hold-out and corners) against the spec's
        assert p["margins_met"] is p["margins"]["met"]
        assert p["margins"]["sets"]["corners"] == 4
    assert set(doc["references"]) == {"paper eps=30", "PFL", "LQR"}
    assert (out / "pareto.png").stat().st_size > 10_000
    assert "| 4 |" in (out / "pareto.md").read_text()


def test_pareto_alpha_limits_must_be_numbers(tmp_path, capsys) -> None:
    code, _, err = _run(["pareto", "--alpha-limits", "6,x", "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert "--alpha-limits: expected limits in deg" in err


def test_limit_rows_list_every_limit_with_its_bound_and_margin(cfg) -> None:
    # issue 19: a failed tune's report lists every limit, not only "no stable start"
    from tuner.tuning.report import binding_summary, limit_rows, limits_markdown

    exact = {
        "worst": {
            "settling_time_s": math.inf,
            "overshoot_pct": 7.5,
            "peak_tip_deflection_deg": 5.0,
            "peak_alpha_read_deg": 6.5,
            "peak_command_V": 48.0,
        },
        "slowest_decay_per_s": -0.5,
    }
    gate = {"worst_spectral_radius": {"gauge": 1.0005, "tip": 0.9999}}
    rows = {r["limit"]: r for r in limit_rows(cfg, exact, gate)}
    assert list(rows) == [
        "overshoot",
        "peak deflection (gauge)",
        "peak deflection (true)",
        "settling time (minimised; must settle in the record)",
        "peak command (clamp)",
        "decay, tuning scenarios",
        "spectral radius, hold-out + corners",
    ]
    assert rows["overshoot"]["binds"] and rows["overshoot"]["by"] == pytest.approx(2.5)
    assert rows["peak deflection (gauge)"]["by"] == pytest.approx(0.5)
    assert not rows["peak deflection (true)"]["binds"]
    assert rows["peak deflection (true)"]["by"] == pytest.approx(-1.0)
    settling = rows["settling time (minimised; must settle in the record)"]
    assert settling["binds"] and settling["bound"] == pytest.approx(2.0)  # 2.5 s less the hold
    assert not rows["peak command (clamp)"]["binds"]  # the loop clamps it
    assert rows["decay, tuning scenarios"]["by"] == pytest.approx(0.6)
    assert rows["decay, tuning scenarios"]["spectral_radius"] == pytest.approx(math.exp(5e-4))
    assert rows["spectral radius, hold-out + corners"]["binds"]
    text = "\n".join(limits_markdown(list(rows.values())))
    assert "| overshoot | <= 5 % | 7.5 % | **yes, by 2.5 %** |" in text
    assert "| peak deflection (true) | <= 6 deg | 5 deg | no (margin 1 deg) |" in text
    assert "| <= 2 s | not settled | **yes** |" in text
    assert "| spectral radius, hold-out + corners | < 1 | 1.000500 | **yes, by 0.000500** |" in text
    assert "| decay, tuning scenarios | >= 0.1 1/s | -0.5 1/s (spectral radius 1.000500) |" in text
    assert binding_summary(list(rows.values())).startswith("overshoot 7.5 % (bound <= 5)")
    assert limit_rows(cfg, None) == []
