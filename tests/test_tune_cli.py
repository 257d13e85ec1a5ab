"""Tests of ``cltune tune`` (tuner/cli/tune.py, tuner/tuning/job.py, tuner/tuning/shipping.py)
with the weighted objective on the design model (the spec job: tests/test_spec_tuning.py).

``tuner.cli.main`` runs in-process on a tiny study (1 s record, 3 scenarios, 8 hold-out
samples, no multistart, VM). Outputs are cross-checked against the library called directly
(K by the closed form of eq. (23) for the design model, nominal metrics by ``simulate``,
scenarios by ``UncertaintyBox.sample``); bad input must exit 2 with one stderr line naming the
field and write nothing; an existing gains.json is never replaced by a worse or failed result;
the weighted objective on the sampled loop is not a tuning path and is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _cli import run_cli as _run
from _configs import TINY_WEIGHTED
from _schema import assert_gains_schema

from plant.parameters import FlexibleLinkParams
from tuner.cli import main
from tuner.control.cl_gains import PAPER_GAINS, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.sim.closed_loop import SimulationSpec, simulate
from tuner.tuning.config import load_tune_config
from tuner.tuning.optimiser import build_problem

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
OUTPUTS = {"gains.json", "metrics.json", "report.md", "response_nominal.png", "envelope.png"}
LAWS = {"paper eps=20", "paper eps=30", "tuned eps,c0", "tuned all", "PFL", "LQR"}
TABLE1 = FlexibleLinkParams()
SPEC_1S = SimulationSpec(duration=1.0)


def _design_nominal(g: CLGains) -> dict[str, float]:
    """Exact metrics of the CL law of ``g`` on the nominal design model, 1 s (the tune's
    model)."""
    return simulate(cl_law(g, TABLE1), TABLE1, SPEC_1S).metrics().to_dict()


# A narrow box (K_st +-2 %, modal damping 1-2 %: 4 corners) and a one-mode loop that runs, on
# which gains tuned on the design model pass the shipping check, so the job's outputs can be
# checked; the 3-mode loop's refusal is test_default_box_refuses_spillover_unstable_gains.
TINY = TINY_WEIGHTED


def _merged(text: str, extra: str) -> str:
    """``text`` + ``extra``, where a table of ``extra`` that ``text`` has already goes into
    it (its keys replacing the same keys of ``text``): TOML allows each table once."""
    rest = []
    for block in re.split(r"(?m)^(?=\[)", extra):
        head, _, body = block.partition("\n")
        lines = text.split("\n")
        if not head.startswith("[") or head not in lines:
            rest.append(block)
            continue
        i = j = lines.index(head)
        while j + 1 < len(lines) and not lines[j + 1].startswith("["):
            j += 1
        new = [ln for ln in body.split("\n") if ln.strip()]
        keys = {ln.split("=")[0].strip() for ln in new}
        old = [ln for ln in lines[i + 1 : j + 1] if ln.split("=")[0].strip() not in keys]
        text = "\n".join(lines[: i + 1] + new + old + lines[j + 1 :])
    return text + "".join(rest)


def _config(folder: Path, extra: str = "", replace: dict[str, str] | None = None) -> Path:
    """The tiny study, with ``replace`` applied to its text and ``extra`` appended (the text
    ends inside [tune], so bare keys land there; tables may follow, :func:`_merged`)."""
    folder.mkdir(parents=True, exist_ok=True)
    text = TINY
    for old, new in (replace or {}).items():
        assert old in text
        text = text.replace(old, new)
    path = folder / "tiny.toml"
    path.write_text(_merged(text, extra), encoding="utf-8")
    return path


def _run_quiet(argv: list[str]) -> tuple[int, str, str]:
    """As _run, for module-scoped fixtures (no capsys there)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _read_json(path: Path) -> Any:
    def reject(name: str) -> Any:
        raise ValueError(f"non-strict JSON constant {name}")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=reject)


def _closed_form_K(g: CLGains, friction: str = "compensate") -> np.ndarray:
    """Eq. (23) for the design model with Table 1, by hand (see tests/test_gains_file.py)."""
    m, L, J_hub, K_st, B_eq = 0.065, 16.5 * 0.0254, 2.086e-3, 1.66, 0.004
    eta_m, eta_g, K_t, K_m, K_g, R_m = 0.69, 0.9, 0.00767, 0.00767, 70.0, 2.6
    beta = eta_m * eta_g * K_t * K_g / R_m
    D_eq = B_eq + eta_m * eta_g * K_t * K_g**2 * K_m / R_m
    J_l = m * L**2 / 3.0
    a1, a2, a3, eps, c0 = g.a1, g.a2, g.a3, g.epsilon, g.c0
    d, s = a1 * a3 - a2**2, a1 + a2
    r, c = (a2 + a3) / s, beta / (J_hub * d)
    m21 = J_l * a1 + (J_l + J_hub) * a2
    return np.array(
        [
            -(m21 * K_st / (s * J_l) - eps * J_hub * d * r / s) / beta,
            -eps * J_hub * d / (beta * s),
            c0 * c * (a2 + a3),
            -c0 * c * s + (D_eq / beta if friction == "compensate" else 0.0),
        ]
    )


def _same_metrics(stored: dict[str, Any], direct: dict[str, float]) -> None:
    assert set(stored) == set(direct)
    for key, value in direct.items():
        if value == math.inf:
            assert stored[key] == "inf", key
        else:
            assert stored[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> dict[str, Any]:
    """One tiny default-mode run into a folder that already holds a corrupt gains.json."""
    root = tmp_path_factory.mktemp("base")
    cfg_path = _config(root / "cfg")
    out = root / "out"
    out.mkdir()
    (out / "gains.json").write_text("{not json", encoding="utf-8")
    code, stdout, stderr = _run_quiet(["tune", "--config", str(cfg_path), "--out", str(out)])
    return {"code": code, "stdout": stdout, "stderr": stderr, "out": out, "config": cfg_path}


# --------------------------------------------------------------------------- the main run
@pytest.mark.slow
def test_tune_writes_every_output(base_run) -> None:
    out = base_run["out"]
    assert base_run["code"] == 0, base_run["stderr"]
    assert {p.name for p in out.iterdir()} == OUTPUTS  # no gains.new.json, no temp files
    assert f"wrote {out}/" in base_run["stdout"]
    assert "(gains.json not written)" not in base_run["stdout"]
    for png in ("response_nominal.png", "envelope.png"):
        data = (out / png).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, png
    # progress went to stderr, and the corrupt old file was replaced, not kept
    assert "tune:" in base_run["stderr"]
    assert "existing gains.json is invalid and will be replaced" in base_run["stderr"]


@pytest.mark.slow
def test_tune_gains_file_is_consistent(base_run) -> None:
    out = base_run["out"]
    loaded = load_gains_file(
        out / "gains.json", require_validation=False
    )  # validates (40), schema and K
    metrics = _read_json(out / "metrics.json")
    g = loaded.gains
    assert g.a1 == 108.0  # mode all keeps a1
    assert g.to_dict() == pytest.approx(metrics["solver"]["all"]["gains"], rel=1e-15)
    np.testing.assert_allclose(loaded.K, _closed_form_K(g), rtol=1e-10)
    doc = assert_gains_schema(out / "gains.json")
    np.testing.assert_allclose(doc["state_feedback"]["K"], _closed_form_K(g), rtol=1e-10)
    np.testing.assert_allclose(metrics["comparison"]["tuned all"]["K"], loaded.K, rtol=1e-12)
    assert loaded.friction == "compensate"
    assert loaded.voltage_limit_V == 4.2
    assert loaded.params == TABLE1
    prov = doc["provenance"]
    assert prov["seed"] == 1
    assert prov["solver_status"] == metrics["solver"]["all"]["status"]
    assert prov["config"]["document"]["tune"]["scenarios"] == 3
    assert prov["config"]["document"]["experiment"]["duration_s"] == 1.0
    # the file's nominal metrics are the exact metrics of its own law on the design model,
    # recomputed here; the file records the passed check on the loop that runs
    _same_metrics(doc["metrics"]["nominal"], _design_nominal(g))
    assert doc["validation"]["verdict"] == "pass"
    assert doc["validation"]["scenarios"] == {"holdout": 8, "corners": 4}
    assert max(doc["validation"]["worst_spectral_radius"].values()) < 1.0
    assert load_gains_file(out / "gains.json").validation == doc["validation"]
    assert doc["metrics"]["robust"]["tuning"]["count"] == 3
    assert doc["metrics"]["robust"]["holdout"]["count"] == 8


@pytest.mark.slow
def test_tune_metrics_compare_every_controller(base_run) -> None:
    metrics = _read_json(base_run["out"] / "metrics.json")
    assert metrics["mode"] == "all"
    assert metrics["aggregate"] == "worst"
    table = metrics["comparison"]
    assert set(table) == LAWS
    for name, entry in table.items():
        assert {"nominal", "tuning", "holdout"} <= set(entry), name
        assert entry["tuning"]["count"] == 3
        assert entry["holdout"]["count"] == 8
        assert len(entry["K"]) == 4
    # the paper's gains, recomputed here
    for eps in (20.0, 30.0):
        law_gains = PAPER_GAINS.replace(epsilon=eps, c0=0.2)
        law = cl_law(law_gains, TABLE1)
        np.testing.assert_allclose(table[f"paper eps={eps:g}"]["K"], law.K, rtol=1e-12)
        _same_metrics(table[f"paper eps={eps:g}"]["nominal"], _design_nominal(law_gains))
    # the tuning scenarios are the config's samples
    cfg = load_tune_config(base_run["config"])
    expected = [p.to_dict() for p in cfg.box.sample(3, seed=1)]
    assert [s["parameters"] for s in metrics["tuned_per_scenario"]] == expected
    # both modes ran; the tuned gains improved on the start
    for mode in ("epsilon,c0", "all"):
        s = metrics["solver"][mode]
        assert s["success"] is True
        assert s["objective"] <= s["start_objective"]
    assert metrics["solver"]["all"]["objective"] <= metrics["solver"]["epsilon,c0"]["objective"]
    report = (base_run["out"] / "report.md").read_text(encoding="utf-8")
    assert report.startswith("# cltune tune report (all, worst)")
    assert "**use these gains: gains.json**" in report
    for name in LAWS:
        assert name in report


def _shipped_gains_file(out: Path, stdout: str, before: bytes) -> Path:
    """The file that holds this run's gains under the shipping policy: ``gains.json`` when
    the run replaced the folder's file, else ``gains.new.json`` beside the untouched one
    (``(gains.json not written)`` on stdout says which)."""
    if "(gains.json not written)" in stdout:
        assert (out / "gains.json").read_bytes() == before
        assert {p.name for p in out.iterdir()} == OUTPUTS | {"gains.new.json"}
        return out / "gains.new.json"
    assert {p.name for p in out.iterdir()} == OUTPUTS
    return out / "gains.json"


@pytest.mark.slow
def test_tune_flags_are_honoured(tmp_path, capsys) -> None:
    # Properties only (issue 19): the flags' effects, a feasible result no worse than the
    # start by the objective's own value, and a gains file under the name the shipping policy
    # gives it. Whether IPOPT moves from the paper's gains in 30 iterations depends on the
    # machine's floating point (on one machine it ends at Maximum_Iterations_Exceeded and the
    # start is kept); both outcomes are valid and both are checked.
    out = tmp_path / "out"
    out.mkdir()
    write_gains_file(out / "gains.json", PAPER_GAINS, TABLE1)  # an existing, unvalidated file
    before = (out / "gains.json").read_bytes()
    argv = ["tune", "--config", str(_config(tmp_path)), "--out", str(out)]
    argv += ["--mode", "epsilon,c0", "--aggregate", "cvar", "--scenarios", "2", "--seed", "3"]
    code, stdout, stderr = _run(argv, capsys)
    assert code == 0, stderr
    metrics = _read_json(out / "metrics.json")
    # the flags are recorded ...
    assert metrics["mode"] == "epsilon,c0"
    assert metrics["aggregate"] == "cvar"
    assert (
        (out / "report.md")
        .read_text(encoding="utf-8")
        .startswith("# cltune tune report (epsilon,c0, cvar)")
    )
    # ... and used: only that mode is tuned (without it, the weighted job tunes both),
    # from the paper's gains, on the 2 scenarios of seed 3
    assert set(metrics["solver"]) == {"epsilon,c0"}
    assert "tuned all" not in metrics["comparison"] and "tuned eps,c0" in metrics["comparison"]
    assert "tune [epsilon,c0" in stderr and "tune [all" not in stderr
    solve = metrics["solver"]["epsilon,c0"]
    assert solve["starts"][0]["start_gains"] == pytest.approx(PAPER_GAINS.to_dict())
    for entry in metrics["comparison"].values():
        assert entry["tuning"]["count"] == 2
    flags = {"mode": "epsilon,c0", "aggregate": "cvar", "scenarios": 2, "seed": 3}
    cfg = load_tune_config(tmp_path / "tiny.toml", overrides={"tune": flags})
    scenarios = cfg.box.sample_scenarios(2, seed=3)
    expected = [p.to_dict() for p in cfg.box.sample(2, seed=3)]
    assert [s["parameters"] for s in metrics["tuned_per_scenario"]] == expected
    # the result: feasible, a1..a3 kept, no worse than the start by the cvar objective the
    # NLP minimises (recomputed here on the same scenarios)
    assert solve["success"] is True and solve["gains"] is not None
    path = _shipped_gains_file(out, stdout, before)
    loaded = load_gains_file(path, require_validation=False)  # (40), schema, K
    assert (loaded.gains.a1, loaded.gains.a2, loaded.gains.a3) == (108.0, -100.0, 101.0)
    assert loaded.gains.to_dict() == pytest.approx(solve["gains"], rel=1e-12)
    assert loaded.document["validation"]["verdict"] == "pass"
    assert max(loaded.document["validation"]["worst_spectral_radius"].values()) < 1.0
    problem = build_problem(cfg, scenarios, mode="epsilon,c0")
    assert problem.aggregate == "cvar"
    J_new = problem.aggregate_value(problem.objectives_of_law(loaded.K))
    J_start = problem.aggregate_value(problem.objectives_of_law(cl_law(PAPER_GAINS, TABLE1).K))
    assert J_new == pytest.approx(solve["objective"], rel=1e-9)
    assert J_start == pytest.approx(solve["start_objective"], rel=1e-9)
    assert J_new <= J_start * (1 + 1e-12)
    prov = loaded.document["provenance"]
    assert prov["seed"] == 3
    tune_doc = prov["config"]["document"]["tune"]
    assert (tune_doc["mode"], tune_doc["aggregate"], tune_doc["scenarios"], tune_doc["seed"]) == (
        "epsilon,c0",
        "cvar",
        2,
        3,
    )


# --------------------------------------------------------------------------- bad input
VLIM = "duration_s = 1.0"
BAD_INPUT = [
    (["--scenarios", "0"], {}, "", r"--scenarios: expected a whole number >= 1, got 0"),
    (
        [],
        {},
        "[loop]\nn_modes = 11\n",
        r"loop\.n_modes: expected a whole number between 1 and 10, got 11",
    ),
    (
        [],
        {},
        "[loop]\nn_modes = 0\n",
        r"loop\.n_modes: expected a whole number between 1 and 10, got 0",
    ),
    ([], {}, "[loop]\nrate_hz = 90.0\n", r"loop\.filter_cutoff_hz: must be below the Nyquist"),
    (
        [],
        {},
        "[loop]\ngauge_position = 1.5\n",
        r"loop\.gauge_position \(x/L, from the clamp\): must be finite and in \[0, 0\.9\]",
    ),
    ([], {}, "[loop]\nmodel = 'fast'\n", r"loop\.model: expected one of sampled, design"),
    (["--model", "sampled"], {}, "", r"^cltune tune: error: tune\.objective: 'weighted' with"),
    (
        [],
        {"modal_damping = { min = 0.01, max = 0.02 }": "modal_damping = { min = 0.1, max = 0.3 }"},
        "",
        r"uncertainty\.modal_damping: the range must lie within \[0, 0\.2\]",
    ),
    (["--model", "fe"], {}, "", r"--model"),
    (["--scenarios", "x"], {}, "", r"--scenarios"),
    (["--mode", "a2"], {}, "", r"--mode"),
    (["--aggregate", "max"], {}, "", r"--aggregate"),
    ([], {}, "bogus = 1\n", r"unknown key\(s\) in \[tune\]: bogus"),
    ([], {}, "[tunes]\nmode = 'all'\n", r"unknown table \[tunes\]"),
    (
        [],
        {},
        "[bounds]\nepsilon = [100.0, 1.0]\n",
        r"bounds\.epsilon: must be finite with min < max",
    ),
    ([], {}, "[bounds]\nepsilon = [5.0, 5.0]\n", r"bounds\.epsilon: must be finite with min < max"),
    ([], {}, "[start]\na2 = -110.0\n", r"start: .*a1 \+ a2 > 0"),
    (
        [],
        {VLIM: VLIM + "\nvoltage_limit_V = 0.0"},
        "",
        r"error: experiment.*must be finite and in \(0, 24\]",
    ),
    (
        [],
        {VLIM: VLIM + "\nvoltage_limit_V = -4.2"},
        "",
        r"error: experiment.*must be finite and in \(0, 24\]",
    ),
    (
        [],
        {},
        "[objective]\nitae = 0.0\nalpha_peak = 0.0\nalpha_ise = 0.0\neffort = 0.0\n",
        r"error: objective: all weights are zero",
    ),
    ([], {}, "holdout_seed = 1\n", r"tune\.holdout_seed: must differ"),
    ([], {}, "[tune\n", r"tiny\.toml: config file is not valid TOML"),
]


@pytest.mark.parametrize(("flags", "replace", "extra", "field"), BAD_INPUT)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(
    tmp_path, capsys, flags, replace, extra, field
) -> None:
    cfg = _config(tmp_path / "cfg", extra, replace)
    out = tmp_path / "out"
    code, stdout, stderr = _run(["tune", "--config", str(cfg), "--out", str(out), *flags], capsys)
    assert code == 2
    line = _one_error_line(stderr)
    assert line.startswith("cltune tune: error: "), line
    assert re.search(field, line), line
    assert stdout == ""
    assert not out.exists()


def test_missing_config_file_exits_2(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    argv = ["tune", "--config", str(tmp_path / "no.toml"), "--out", str(out)]
    code, _, stderr = _run(argv, capsys)
    assert code == 2
    assert "no.toml: config file not found" in _one_error_line(stderr)
    assert not out.exists()


def test_bad_voltage_limit_line_names_the_config_field(tmp_path, capsys) -> None:
    cfg = _config(tmp_path / "cfg", replace={VLIM: VLIM + "\nvoltage_limit_V = 0.0"})
    code, _, stderr = _run(["tune", "--config", str(cfg), "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert "experiment.voltage_limit_V" in _one_error_line(stderr)


# --------------------------------------------------------------------------- never overwrite
@pytest.mark.slow
def test_better_existing_gains_are_kept_byte_identical(base_run, tmp_path, capsys) -> None:
    # Same scenarios, restricted search (a1..a3 frozen): the mode-all gains already in the
    # folder are better on the new problem, so they stay and the new ones go aside.
    out = tmp_path / "out"
    shutil.copytree(base_run["out"], out)
    before = (out / "gains.json").read_bytes()
    argv = ["tune", "--config", str(base_run["config"]), "--out", str(out), "--mode", "epsilon,c0"]
    code, stdout, stderr = _run(argv, capsys)
    assert code == 0, stderr
    assert (out / "gains.json").read_bytes() == before
    assert "kept the existing gains.json" in stderr
    assert "(gains.json not written)" in stdout
    new = load_gains_file(out / "gains.new.json", require_validation=False)
    old = load_gains_file(out / "gains.json", require_validation=False)
    assert (new.gains.a2, new.gains.a3) == (-100.0, 101.0)
    # the claim holds: on the new problem the kept gains are at least as good
    cfg = load_tune_config(base_run["config"], overrides={"tune": {"mode": "epsilon,c0"}})
    problem = build_problem(cfg, cfg.box.sample_scenarios(3, seed=1), mode="epsilon,c0")
    J_old = problem.aggregate_value(problem.objectives_of_law(old.K))
    J_new = problem.aggregate_value(problem.objectives_of_law(new.K))
    assert J_old <= J_new
    assert _read_json(out / "metrics.json")["solver"]["epsilon,c0"]["objective"] == pytest.approx(
        J_new, rel=1e-9
    )
    assert "NOT replaced" in (out / "report.md").read_text(encoding="utf-8")


def _contents(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.mark.slow
def test_failed_solve_exits_4_and_keeps_the_earlier_result_untouched(
    base_run, tmp_path, capsys
) -> None:
    # The folder holds an earlier run's whole result (gains, report, metrics, figures); a
    # failed run leaves every one of those files byte-identical (it used to overwrite
    # report.md and metrics.json, which then said "no gains file was written" beside the
    # kept gains) and writes its own report and metrics under failed-* names.
    out = tmp_path / "out"
    shutil.copytree(base_run["out"], out)
    before = _contents(out)
    # no gains put every scenario's poles left of -60 1/s: infeasible
    cfg = _config(tmp_path / "cfg", "sigma_min = 60.0\n")
    code, stdout, stderr = _run(["tune", "--config", str(cfg), "--out", str(out)], capsys)
    assert code == 4, stderr
    after = _contents(out)
    assert {k: after[k] for k in before} == before
    assert set(after) - set(before) == {"failed-report.md", "failed-metrics.json"}
    assert "FAILED" in stderr
    assert "(gains.json not written)" in stdout
    named = [ln for ln in stderr.splitlines() if "failed-report.md" in ln]
    assert named == [
        f"tune: the failed run's report is {out / 'failed-report.md'} (gains.json, report.md, "
        "metrics.json, response_nominal.png, envelope.png: an earlier run's, untouched)"
    ]
    metrics = _read_json(out / "failed-metrics.json")
    assert metrics["solver"]["all"]["success"] is False
    assert "tuned all" not in metrics["comparison"]
    report = (out / "failed-report.md").read_text(encoding="utf-8")
    assert "No feasible gains" in report
    assert "carry the prefix `failed-`" in report.splitlines()[2]


@pytest.mark.slow
def test_failed_solve_into_an_empty_folder_writes_no_gains(tmp_path, capsys, monkeypatch) -> None:
    # force the failure: every start is reported infeasible
    import tuner.tuning.optimiser as opt

    real = opt.TuneProblem.solve_from

    def never_feasible(self, z0, index=0):
        return dataclasses.replace(real(self, z0, index), feasible=False)

    monkeypatch.setattr(opt.TuneProblem, "solve_from", never_feasible)
    out = tmp_path / "out"
    cfg = _config(tmp_path / "cfg", replace={"max_iter = 30": "max_iter = 3"})
    code, stdout, stderr = _run(["tune", "--config", str(cfg), "--out", str(out)], capsys)
    assert code == 4, stderr
    assert not (out / "gains.json").exists()
    assert not (out / "gains.new.json").exists()
    assert "(gains.json not written)" in stdout
    # report.md always belongs to a gains.json: a failed run's files are failed-*
    assert {p.name for p in out.iterdir()} == {"failed-report.md", "failed-metrics.json"}
    assert f"tune: the failed run's report is {out / 'failed-report.md'}\n" in stderr


@pytest.mark.slow
def test_existing_gains_infeasible_for_the_new_study_are_not_kept(tmp_path, capsys):
    # The folder holds validated gains (the paper's) whose design-model poles are not left of
    # -sigma_min on the tiny study's scenarios: they break the study's constraints, so they
    # are replaced, and the tune says so; the new gains meet the constraint.
    from tuner.sim.closed_loop import max_real_part

    out = tmp_path / "out"
    out.mkdir()
    write_gains_file(
        out / "gains.json", PAPER_GAINS, TABLE1, validation={"verdict": "pass", "model": "t"}
    )
    cfg = _config(tmp_path / "cfg")
    study = load_tune_config(cfg)
    scenarios = study.box.sample(3, seed=1)
    assert max_real_part(cl_law(PAPER_GAINS, TABLE1).K, scenarios) > -study.sigma_min  # premise
    code, _, stderr = _run(["tune", "--config", str(cfg), "--out", str(out)], capsys)
    assert code == 0, stderr
    assert "existing gains.json breaks this study's constraints" in stderr
    kept = load_gains_file(out / "gains.json")
    assert kept.gains != PAPER_GAINS
    assert not (out / "gains.new.json").exists()
    assert max_real_part(kept.K, scenarios) <= -study.sigma_min * (1 - 1e-6)


@pytest.mark.slow
def test_default_box_refuses_spillover_unstable_gains(tmp_path, capsys) -> None:
    # Tuned on the one-mode design model, the gains are unstable on the sampled 3-mode loop
    # at some box corners (spillover): the job must exit 4, write no gains file, and say
    # which scenario binds.
    cfg = tmp_path / "design.toml"
    cfg.write_text(
        '[loop]\nmodel = "design"\n[experiment]\nduration_s = 2.0\n'
        '[tune]\nobjective = "weighted"\nscenarios = 4\nmultistart = 0\n'
        "holdout_samples = 8\nmax_iter = 40\n",
        encoding="utf-8",
    )
    out = tmp_path / "out"
    code, stdout, stderr = _run(["tune", "--config", str(cfg), "--out", str(out)], capsys)
    assert code == 4, stderr
    assert not (out / "gains.json").exists()
    assert not (out / "gains.new.json").exists()
    assert "(gains.json not written)" in stdout
    # the run's files, figures of the unstable tuned law included, carry the failed- prefix
    written = {p.name for p in out.iterdir()}
    assert written == {f"failed-{name}" for name in OUTPUTS - {"gains.json"}}
    report = (out / "failed-report.md").read_text(encoding="utf-8")
    assert "No tuned gains pass the check on the loop that runs" in report
    assert "Figures: `failed-response_nominal.png`, `failed-envelope.png`." in report
    assert re.search(r"spectral radius 1\.\d+ \(decay -[\d.]+ 1/s\) at corners #\d+", report)
    metrics = _read_json(out / "failed-metrics.json")
    assert metrics["shipped_mode"] is None
    for key in ("tuned all", "tuned eps,c0"):
        assert metrics["comparison"][key]["loop_check"]["verdict"] == "fail"


@pytest.mark.parametrize(
    ("text", "modes"),
    [
        ("all", ["all"]),
        ("epsilon,c0", ["epsilon,c0"]),
        ("epsilon,c0,all", ["epsilon,c0", "all"]),
        ("all,epsilon,c0", ["all", "epsilon,c0"]),
        (" all , epsilon,c0 ", ["all", "epsilon,c0"]),
    ],
)
def test_mode_takes_a_mode_or_a_comma_list(text, modes) -> None:
    from tuner.cli.tune import parse_modes

    assert parse_modes(text) == modes


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("epsilon", "unknown mode 'epsilon'"),
        ("c0", "unknown mode 'c0'"),
        ("all,bogus", "unknown mode 'bogus'"),
        ("", "unknown mode ''"),
        ("all,all", "given twice 'all'"),
        ("epsilon,c0,epsilon,c0", "given twice 'epsilon,c0'"),
    ],
)
def test_mode_refuses_unknown_names_listing_the_valid_ones(text, why) -> None:
    import argparse

    from tuner.cli.tune import parse_modes

    with pytest.raises(
        argparse.ArgumentTypeError, match=rf"^{why} in .*; valid: epsilon,c0 or all"
    ):
        parse_modes(text)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--mode", "all,epsilon,c0"],
            "cltune tune: error: --mode: the spec objective tunes one mode, got all and "
            "epsilon,c0 (more than one needs tune.objective = 'weighted')",
        ),
    ],
)
def test_the_spec_objective_tunes_one_mode(tmp_path, capsys, argv, message) -> None:
    code, stdout, stderr = _run(["tune", *argv, "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and stdout == ""
    assert _one_error_line(stderr) == message
    assert not (tmp_path / "o").exists()


def test_the_job_refuses_modes_that_leave_out_the_preferred_one(tmp_path) -> None:
    from plant.errors import ConfigError
    from tuner.tuning.job import run_tune_job

    cfg = load_tune_config(_config(tmp_path))  # weighted, mode all
    with pytest.raises(ConfigError, match=r"^mode: the modes tuned \(epsilon,c0\) leave out 'all'"):
        run_tune_job(cfg, tmp_path / "o", modes=["epsilon,c0"])
    with pytest.raises(ConfigError, match=r"^mode: unknown mode 'both'"):
        run_tune_job(cfg, tmp_path / "o", modes=["all", "both"])
    assert not (tmp_path / "o").exists()


WEIGHTED_ON_SAMPLED = (
    "cltune tune: error: tune.objective: 'weighted' with loop.model = 'sampled' is not a "
    "tuning path: the weighted objective tunes the design model (loop.model = 'design'); the "
    "sampled loop is tuned by objective = 'spec'"
)


@pytest.mark.parametrize(
    ("argv", "config"),
    [
        (["--objective", "weighted", "--model", "sampled"], None),
        ([], '[tune]\nobjective = "weighted"\n'),  # the default loop.model is sampled
        (["--model", "sampled"], '[tune]\nobjective = "weighted"\n[loop]\nmodel = "design"\n'),
    ],
)
def test_the_weighted_objective_on_the_sampled_loop_is_refused(
    tmp_path, capsys, argv, config
) -> None:
    """One tuning path per model: the flags or a config asking for the weighted objective
    on the sampled loop exit 2 with one line naming both fields and the rule."""
    if config is not None:
        (tmp_path / "c.toml").write_text(config, encoding="utf-8")
        argv = [*argv, "--config", str(tmp_path / "c.toml")]
    code, stdout, stderr = _run(["tune", *argv, "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and stdout == ""
    assert _one_error_line(stderr) == WEIGHTED_ON_SAMPLED
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("argv", "tables"),
    [
        (
            ["--objective", "weighted"],
            {"tune": {"objective": "weighted"}, "loop": {"model": "design"}},
        ),
        (["--model", "design"], {"tune": {"objective": "weighted"}, "loop": {"model": "design"}}),
        (["--objective", "spec"], {"tune": {"objective": "spec"}}),
        ([], {"tune": {}}),
    ],
)
def test_each_tuning_flag_implies_its_model_or_objective(argv, tables) -> None:
    from tuner.cli import build_parser
    from tuner.cli.tune import _overrides

    args = build_parser().parse_args(["tune", *argv])
    assert _overrides(args) == tables


def test_one_shipping_path_for_both_objectives(tmp_path) -> None:
    """tuner.tuning.shipping.ship, the path of both jobs (each passes only its own judge):
    an invalid existing gains.json is reported and replaced; a better one (by the judge) is
    kept and the new gains go to gains.new.json; no candidate writes nothing and says why."""
    from tuner.tuning import shipping

    cfg = load_tune_config(_config(tmp_path / "cfg"))
    record = {"verdict": "pass", "model": "test", "loop": cfg.loop.to_dict()}
    candidate = shipping.Candidate(
        gains=CLGains(a1=108.0, a2=-75.33, a3=104.08, epsilon=0.3463, c0=0.9606),
        friction="compensate",
        metrics={"nominal": {}, "robust": {}},
        solver_status="test",
        validation=record,
    )
    lines: list[str] = []
    calls: list[object] = []

    def ship(folder: Path, better: bool, cand=candidate) -> tuple[bool, str]:
        def judge(old):
            calls.append(old)
            return (True, "kept the existing gains.json: better") if better else (False, "")

        return shipping.ship(
            folder, cfg, cand, judge=judge, refusal="nothing met the bar", progress=lines.append
        )

    out = tmp_path / "out"
    out.mkdir()
    (out / "gains.json").write_text("{not json", encoding="utf-8")
    assert ship(out, better=True) == (True, "")  # an invalid file is never judged
    assert lines == [lines[0]] and lines[0].startswith(
        "tune: existing gains.json is invalid and will be replaced ("
    )
    assert calls == [] and load_gains_file(out / "gains.json").format.validated
    before = (out / "gains.json").read_bytes()
    lines.clear()
    assert ship(out, better=True) == (False, "kept the existing gains.json: better")
    assert (out / "gains.json").read_bytes() == before and (out / "gains.new.json").is_file()
    assert lines == [
        "tune: kept the existing gains.json: better; the new gains are in gains.new.json"
    ]
    assert ship(out, better=False) == (True, "")
    lines.clear()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert ship(empty, better=False, cand=None) == (False, "")
    assert lines == ["tune: FAILED: nothing met the bar; no gains file written"]
    assert list(empty.iterdir()) == []


def test_tuner_tune_loads_the_study_as_the_command_does(tmp_path) -> None:
    """``tuner.tune`` is ``cltune tune`` as a function: the same study checks (here the
    refused weighted objective on the default sampled loop), before anything is written."""
    import tuner
    from plant.errors import ConfigError

    with pytest.raises(ConfigError, match=r"^tune\.objective: 'weighted' with loop\.model"):
        tuner.tune(tmp_path / "o", overrides={"tune": {"objective": "weighted"}})
    assert not (tmp_path / "o").exists()
