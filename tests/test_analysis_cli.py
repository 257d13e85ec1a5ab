"""The analysis commands (certify, validate, robustness, pareto) and study kinds.

Every documented error is one line on stderr with exit code 2; certify exits 0 when
certified and 3 when not (the sampled loop by default, the design model with --model
design); validate --fidelity high exits 0 on a pass and 3 on a fail. Both read gains files
without (or with a failed) validation record.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant._io import atomic_write_bytes
from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from tuner.cli import main
from tuner.cli._common import ExitCode
from tuner.control.cl_gains import CLGains
from tuner.control.gains_file import write_gains_file

TINY = """
[experiment]
duration_s = 1.0
[uncertainty]
B_eq = { min = 0.002, max = 0.015 }
K_t = { rel = 0.1, tie = ["K_m"] }
R_m = { rel = 0.1 }
"""
GOOD = CLGains(epsilon=2.16248, c0=2.8296)
BAD = CLGains(epsilon=2.0, c0=0.05)
CERT_FLAGS = ["--samples", "2", "--validation-samples", "20"]
DESIGN = ["--model", "design"]


def _certify(files, tmp_path, gains, *flags):
    """``cltune certify`` of a test gains file with the tiny study, into tmp_path."""
    argv = ["certify", str(files / gains), "--config", str(files / "tiny.toml"), *flags]
    return main([*argv, "--out", str(tmp_path)])


STABLE = CLGains(a1=100.0, a2=-65.0, a3=65.0, epsilon=3.6, c0=2.4)
"""Stable on the sampled 3-mode loop over the whole default box (both readings)."""
UNSTABLE = CLGains(a1=108.0, a2=-82.24441757, a3=158.2637876, epsilon=0.22473565, c0=3.33722938)
"""K = [14.04, -1.466, 1.510, 0.0565]: unstable on the sampled 3-mode loop."""
HIFI = """
[experiment]
duration_s = 3.0
[uncertainty]
B_eq = { min = 0.002, max = 0.015 }
R_m = { rel = 0.1 }
modal_damping = { min = 0.005, max = 0.02 }
"""
FAILED_RECORD = {"verdict": "fail", "model": "sampled 3-mode loop", "reason": "unstable"}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("files")
    (d / "tiny.toml").write_text(TINY, encoding="utf-8")
    write_gains_file(d / "good.json", GOOD, FlexibleLinkParams())
    write_gains_file(d / "bad.json", BAD, FlexibleLinkParams())
    (d / "hifi.toml").write_text(HIFI, encoding="utf-8")
    # no validation record, and a failed one: the checking commands read both
    write_gains_file(d / "stable.json", STABLE, FlexibleLinkParams())
    write_gains_file(d / "unstable.json", UNSTABLE, FlexibleLinkParams(), validation=FAILED_RECORD)
    # --compare loads with the shipping rule (tuner.analysis.study_kinds): a passed record
    write_gains_file(
        d / "other.json",
        BAD,
        FlexibleLinkParams(),
        validation={"verdict": "pass", "model": "sampled 3-mode loop"},
    )
    doc = json.loads((d / "good.json").read_text())
    doc["state_feedback"]["K"][0] += 1.0
    (d / "edited.json").write_text(json.dumps(doc))
    (d / "flat.toml").write_text(
        TINY.replace("B_eq = { min = 0.002, max = 0.015 }", "B_eq = { min = 0.004, max = 0.004 }"),
        encoding="utf-8",
    )
    return d


def _one_line_error(capsys, command: str, match: str) -> None:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"cltune {command}: error: ")
    assert match in err[0], err[0]


# --------------------------------------------------------------------------- certify
@pytest.mark.slow
def test_certify_design_certified_exits_0(files, tmp_path, capsys):
    code = _certify(files, tmp_path, "good.json", *DESIGN, *CERT_FLAGS)
    assert code == 0
    out = capsys.readouterr().out
    assert "**CERTIFIED on the design model (continuous, one link mode" in out
    assert "decay rate" in out
    doc = json.loads((tmp_path / "certificate.json").read_text())
    assert doc["certified"] and doc["scenarios"]["count"] == 8 + 2
    for f in ("certificate.md", "certificate_poles.png", "certificate_roa.png"):
        assert (tmp_path / f).stat().st_size > 0


@pytest.mark.slow
def test_certify_design_destabilising_gains_exit_3(files, tmp_path, capsys):
    code = _certify(files, tmp_path, "bad.json", *DESIGN, *CERT_FLAGS)
    assert code == ExitCode.NOT_CERTIFIED == 3
    assert "**NOT CERTIFIED on the design model" in capsys.readouterr().out
    assert not json.loads((tmp_path / "certificate.json").read_text())["certified"]


@pytest.mark.slow
def test_certify_sampled_is_the_default_and_certifies(files, tmp_path, capsys):
    """The tiny box moves no mode frequency: a common quadratic Lyapunov function exists."""
    code = _certify(files, tmp_path, "stable.json", *CERT_FLAGS)
    assert code == 0
    out = capsys.readouterr().out
    first = out.splitlines()[0]
    assert first.startswith(
        "**CERTIFIED on the sampled 3-mode loop, 1 kHz ZOH, 50 Hz derivative filters, alpha "
        "from the strain gauge and alpha from the tip angle: decay >= "
    )
    assert "8 box vertices (all 3 dimensions) + 2 Sobol samples" in first
    doc = json.loads((tmp_path / "certificate.json").read_text())
    assert doc["model"] == "sampled" and doc["certified"]
    assert doc["scenarios"]["count"] == 8 + 2
    for reading in ("gauge", "tip"):
        r = doc["readings"][reading]
        assert r["status"] == "certified"
        assert 0 < r["decay_rate_per_s"] <= r["eigenvalue_bound_per_s"] * (1 + 1e-9)
        assert r["validation"]["samples"] == 20 and r["validation"]["not_covered"] == 0
    for f in ("certificate.md", "certificate_poles.png"):
        assert (tmp_path / f).stat().st_size > 0


@pytest.mark.slow
def test_certify_sampled_unstable_exit_3(files, tmp_path, capsys):
    """A failed validation record does not stop the check; unstable gains exit 3."""
    code = _certify(files, tmp_path, "unstable.json", *CERT_FLAGS)
    assert code == ExitCode.NOT_CERTIFIED
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("**NOT CERTIFIED on the sampled 3-mode loop, 1 kHz ZOH")
    assert "gauge: unstable at 10 of 10 checked scenarios by eigenvalues" in first
    doc = json.loads((tmp_path / "certificate.json").read_text())
    assert doc["readings"]["gauge"]["status"] == "unstable" and not doc["certified"]


@pytest.mark.slow
def test_certify_default_box_stable_but_not_certified(files, tmp_path, capsys):
    """The default box: every vertex stable, no common quadratic Lyapunov function."""
    code = main(
        [
            "certify",
            str(files / "stable.json"),
            "--samples",
            "0",
            "--validation-samples",
            "0",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == ExitCode.NOT_CERTIFIED
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("**NOT CERTIFIED on the sampled 3-mode loop")
    assert "both readings: stable at every checked point" in first
    assert "but no common quadratic Lyapunov function" in first
    assert "2048 box vertices (all 11 dimensions, modal_damping and gauge_gain included)" in first


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--samples", "-1"], "--samples: expected a whole number >= 0, got -1"),
        (["--validation-samples", "-5"], "--validation-samples: expected a whole number >= 0"),
        (["--no-vertices", "--samples", "0"], "--no-vertices: needs --samples >= 1"),
        ([*DESIGN, "--roa-decay", "0"], "certificate.roa_decay: must be finite and > 0"),
        (["--roa-decay", "0.1"], "--roa-decay: only with --model design"),
        (["--solver", "SCS", "--seed", "-2"], "--seed: expected a whole number >= 0, got -2"),
    ],
)
def test_certify_bad_flags(files, tmp_path, capsys, extra, match):
    code = _certify(files, tmp_path, "good.json", *extra)
    assert code == 2
    _one_line_error(capsys, "certify", match)


def test_certify_refuses_an_edited_gains_file(files, tmp_path, capsys):
    assert main(["certify", str(files / "edited.json"), "--out", str(tmp_path)]) == 2
    _one_line_error(capsys, "certify", "state_feedback.K")


def test_box_without_volume_is_one_line(files, tmp_path, capsys):
    code = main(
        [
            "certify",
            str(files / "good.json"),
            "--config",
            str(files / "flat.toml"),
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 2
    _one_line_error(capsys, "certify", "uncertainty.B_eq: bounds must satisfy 0 < min < max")


# --------------------------------------------------------------------------- validate
def json_unit(folder):
    """The unit-cube points of a Monte Carlo run (montecarlo_samples.npz)."""
    with np.load(folder / "montecarlo_samples.npz") as z:
        return z["unit"]


@pytest.mark.slow
def test_validate_with_compare(files, tmp_path, capsys):
    code = main(
        [
            "validate",
            str(files / "good.json"),
            "--config",
            str(files / "tiny.toml"),
            "--fidelity",
            "design",
            "--samples",
            "16",
            "--seed",
            "3",
            "--spec-settling",
            "0.9",
            "--spec",
            "overshoot_pct_max=30",
            "--compare",
            "paper",
            "lqr",
            str(files / "other.json"),
            "--workers",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    out = capsys.readouterr().out
    doc = json.loads((tmp_path / "montecarlo.json").read_text())
    assert code == (0 if doc["verdict"]["passed"] else ExitCode.VALIDATION_FAILED)
    assert "| good:" in out and "| paper:" in out and "| lqr:" in out and "| other:" in out
    # the verdict names its model and the spec it judges: the config's [spec] (the file
    # records none) with the flags' fields on top (issue 21)
    first = out.splitlines()[0]
    assert first.startswith(("**PASS on the design model (continuous", "**FAIL on the design"))
    assert "settling <= 0.9 s, overshoot <= 30%, peak tip deflection <= 6 deg" in first
    assert (
        f"the [spec] of {files / 'tiny.toml'} (the gains file records no spec), with "
        "settling_s_max = 0.9, overshoot_pct_max = 30"
    ) in first
    assert doc["model"].startswith("design model (continuous") and "spec_source" in doc
    assert doc["samples"] == 16
    assert doc["spec"]["settling_s_max"] == 0.9 and doc["spec"]["overshoot_pct_max"] == 30.0
    assert list(doc["controllers"]) == ["good", "paper", "lqr", "other"]
    # the margins of the gains under test on the loop that runs, over the same 16 plants
    from tuner.analysis.margin_study import margin_summary
    from tuner.analysis.study_kinds import analysis_config, box_for
    from tuner.control.gains_file import load_gains_file

    loaded = load_gains_file(files / "good.json", require_validation=False)
    cfg = analysis_config(files / "tiny.toml")
    box = box_for(cfg, loaded)
    plants = box.scenarios_at_unit(np.array(json_unit(tmp_path)))
    again = margin_summary(loaded.K, cfg, {"samples": plants})
    m = doc["margins"]
    assert m["sets"] == {"samples": 16} and set(m["worst"]) == {"gauge", "tip"}
    for src in ("gauge", "tip"):
        for metric in ("disk", "delay_s"):
            assert m["worst"][src][metric]["value"] == again["worst"][src][metric]["value"]
    assert "Stability margins of good on the loop that runs" in out
    assert "margins on the sampled 3-mode loop" in out and "spec margins (disk >= 0.3" in out
    for f in ("montecarlo_hist.png", "montecarlo_ecdf.png", "montecarlo_yield.png"):
        assert (tmp_path / f).stat().st_size > 10_000


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--samples", "0"], "--samples: expected a whole number >= 1, got 0"),
        (["--samples", "-4"], "--samples: expected a whole number >= 1, got -4"),
        (["--spec", "settling=1"], "--spec: unknown field(s) settling; known: overshoot_pct_max"),
        (["--spec", "overshoot_pct"], "--spec: expected FIELD=VALUE, got 'overshoot_pct'"),
        (["--spec", "overshoot_pct_max=abc"], "--spec: overshoot_pct_max: expected a number"),
        (["--spec-alpha-deg", "-1"], "--spec: peak_alpha_deg_max: must be finite and > 0"),
        (["--confidence", "1.5"], "--confidence: must be finite and in (0, 1), got 1.5"),
        (["--compare", "nowhere.json"], "nowhere.json: gains file not found"),
        (["--compare", "paper", "paper"], "--compare: 'paper' is given twice"),
        (["--fidelity", "design", "--workers", "0"], "--workers: expected a whole number >= 1"),
        (
            ["--fidelity", "high", "--compare", "lqr"],
            "--compare: only with --fidelity sampled or design",
        ),
    ],
)
def test_validate_errors(files, tmp_path, capsys, extra, match):
    code = main(
        [
            "validate",
            str(files / "good.json"),
            "--config",
            str(files / "tiny.toml"),
            "--samples",
            "4",
            *extra,
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 2
    _one_line_error(capsys, "validate", match)


@pytest.mark.parametrize(
    ("target", "message", "shown"),
    [
        (
            "tuner.sim.parallel.make_executor",
            "workers: expected a whole number >= 1, got 0",
            "--workers: expected a whole number >= 1, got 0",
        ),
        (
            "tuner.sim.parallel.make_executor",
            "scheduler: cannot connect to 'tcp://nowhere:1' (refused)",
            "--scheduler: cannot connect to 'tcp://nowhere:1' (refused)",
        ),
        (
            "tuner.analysis.montecarlo.run_monte_carlo",
            "confidence: must be finite and in (0, 1), got 1.5",
            "--confidence: must be finite and in (0, 1), got 1.5",
        ),
        (
            "tuner.analysis.montecarlo.run_monte_carlo",
            "samples: expected a whole number >= 1, got 0",
            "--samples: expected a whole number >= 1, got 0",
        ),
        (
            "tuner.analysis.montecarlo.run_monte_carlo",
            "montecarlo.confidence: must be finite and in (0, 1), got 1.5",
            "error: montecarlo.confidence: must be finite",
        ),
    ],
)
def test_validate_shows_library_fields_as_flags(
    files, tmp_path, capsys, monkeypatch, target, message, shown
):
    """The library names fields (``workers: ...``); validate shows the flag."""

    def refuse(*args, **kwargs):
        raise ConfigError(message)

    monkeypatch.setattr(target, refuse)
    argv = ["validate", str(files / "good.json"), "--config", str(files / "tiny.toml")]
    argv += ["--fidelity", "design", "--samples", "4", "--workers", "1"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "validate", shown)
    assert not (tmp_path / "o").exists()


def test_pareto_objective_table_is_not_the_objective_flag(tmp_path, capsys, monkeypatch):
    """A bare ``objective`` in a message is the [objective] table: no flag in front."""

    def refuse(*args, **kwargs):
        raise ConfigError("objective: all weights are zero")

    monkeypatch.setattr("tuner.analysis.study_kinds.analysis_config", refuse)
    assert main(["pareto", "--objective", "weighted", "--out", str(tmp_path)]) == 2
    _one_line_error(capsys, "pareto", "error: objective: all weights are zero")


def test_validate_high_fidelity_passes_the_flags_on(files, tmp_path, capsys, monkeypatch):
    calls = {}

    def validate_high_fidelity(
        loaded,
        *,
        box,
        samples,
        seed,
        spec,
        out,
        progress,
        hifi,
        limits,
        confidence,
        margins,
        executor,
    ):
        calls.update(loaded=loaded, box=box, samples=samples, seed=seed, spec=spec, out=out)
        calls.update(hifi=hifi, limits=limits, confidence=confidence, margins=margins)
        calls.update(executor=executor.describe())
        return {"verdict": {"passed": False}, "markdown": "**FAIL on the fake loop**"}

    monkeypatch.setattr(
        "tuner.analysis.high_fidelity.validate_high_fidelity", validate_high_fidelity
    )
    code = main(
        [
            "validate",
            str(files / "good.json"),
            "--config",
            str(files / "tiny.toml"),
            "--fidelity",
            "high",
            "--samples",
            "7",
            "--seed",
            "9",
            "--spec-settling",
            "2.5",
            "--spec",
            "overshoot_pct_max=4",
            "--confidence",
            "0.9",
            "--workers",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == ExitCode.VALIDATION_FAILED
    assert calls["samples"] == 7 and calls["seed"] == 9
    assert calls["executor"] == "in-process (1 worker)"  # --workers 1
    assert calls["loaded"].gains == GOOD
    assert calls["box"].dimension == 3 and calls["spec"].duration == 1.0
    assert calls["limits"].settling_s_max == 2.5 and calls["limits"].overshoot_pct_max == 4.0
    assert calls["confidence"] == 0.9
    assert calls["hifi"].n_modes == 3 and calls["hifi"].gauge_position == 0.0
    assert calls["hifi"].sensors.counts_per_rev == 4096  # the rig's sensors, not ideal ones
    # the margins on the loop that runs, over the nominal plant and the same 7 samples
    assert calls["margins"]["sets"] == {"nominal": 1, "samples": 7}
    assert all("sampled 3-mode loop" in m for m in calls["margins"]["models"].values())
    assert capsys.readouterr().out.startswith("**FAIL on the fake loop**")


@pytest.mark.slow
def test_validate_high_fidelity_stable_passes(files, tmp_path, capsys):
    argv = ["validate", str(files / "stable.json"), "--config", str(files / "hifi.toml")]
    code = main([*argv, "--fidelity", "high", "--samples", "3", "--out", str(tmp_path)])
    assert code == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].startswith(
        "**PASS on the high-fidelity 3-mode loop, 1 kHz ZOH, 4096-count encoder, 12-bit gauge "
        "ADC, 50 Hz derivative filters, alpha from the strain gauge: nominal + 3 iid box "
        "samples, every case stable, settled (2% band, 0.5 s hold), overshoot <= 5%, peak tip "
        "deflection <= 6 deg"  # the default study's [spec]: the file records none
    )
    assert "failure probability over the box <= 78.5% at 99% confidence" in lines[0]
    assert lines[2].startswith("Yield over the 3 box samples (stable, settled (2% band, 0.5 s")
    assert "deflection <= 6 deg): 100.0% (0 " in lines[2]
    assert "| case | spectral radius |" in out and out.count("| pass |") == 4
    doc = json.loads((tmp_path / "hifi_metrics.json").read_text())
    assert doc["verdict"]["passed"] and len(doc["per_sample"]) == 3
    assert doc["margins"]["sets"] == {"nominal": 1, "samples": 3}
    assert doc["margins"]["worst"]["gauge"]["disk"]["value"] > 0
    assert "Stability margins on the loop that runs" in out
    assert (tmp_path / "hifi_summary.md").read_text().startswith("# High-fidelity validation")


@pytest.mark.slow
def test_validate_high_fidelity_spec_and_confidence_are_honoured(files, tmp_path, capsys):
    argv = ["validate", str(files / "stable.json"), "--config", str(files / "hifi.toml")]
    code = main(
        [
            *argv,
            "--fidelity",
            "high",
            "--samples",
            "2",
            "--spec-settling",
            "1.0",
            "--confidence",
            "0.9",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == ExitCode.VALIDATION_FAILED
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("**FAIL on the high-fidelity 3-mode loop")
    assert "3 of 3 cases fail (0 unstable, 0 not settled, 3 outside the spec" in first
    assert "required: stable, settled (2% band, 0.5 s hold), settling <= 1 s" in first
    assert "failure probability over the box <= 100% at 90% confidence" in first


@pytest.mark.slow
def test_validate_high_fidelity_reports_the_yield_and_its_bound(files, tmp_path, capsys):
    # issue 10: --spec and --confidence with --fidelity high gave no yield in the output. The
    # hold-out settling times of these cases are 2.303 (nominal), 2.288, 2.335 and 2.315 s:
    # a 2.325 s limit fails sample 1 only, so the yield is 2 of 3 box samples.
    from scipy.optimize import brentq
    from scipy.stats import binom

    argv = ["validate", str(files / "stable.json"), "--config", str(files / "hifi.toml")]
    flags = ["--fidelity", "high", "--samples", "3", "--spec", "settling_s_max=2.325"]
    code = main([*argv, *flags, "--confidence", "0.9", "--out", str(tmp_path)])
    assert code == ExitCode.VALIDATION_FAILED
    lines = capsys.readouterr().out.splitlines()
    # the Clopper-Pearson bound by its definition: P(Binomial(3, eps) <= 1) = 1 - 0.9
    eps = brentq(lambda e: binom.cdf(1, 3, e) - 0.1, 1e-9, 1 - 1e-9)
    assert lines[2] == (  # 2/3 = 66.67 %, rounded down: a yield never rounds up
        "Yield over the 3 box samples (stable, settled (2% band, 0.5 s hold), settling <= "
        "2.325 s, overshoot <= 5%, peak tip deflection <= 6 deg): 66.6% "
        f"(1 violate); P(violation) ≤ {100 * eps:.3g}% at 90% confidence (Clopper-Pearson)."
    )
    doc = json.loads((tmp_path / "hifi_metrics.json").read_text())
    passed = [r["check"]["passed"] for r in doc["per_sample"]]
    assert passed == [True, False, True]
    assert doc["verdict"]["yield"] == pytest.approx(2 / 3)
    assert doc["verdict"]["bound"] == pytest.approx(eps, rel=1e-6)
    assert doc["confidence"] == 0.9 and doc["limits"]["settling_s_max"] == 2.325


@pytest.mark.slow
def test_validate_high_fidelity_unstable_fails(files, tmp_path, capsys):
    argv = ["validate", str(files / "unstable.json"), "--config", str(files / "hifi.toml")]
    code = main([*argv, "--fidelity", "high", "--samples", "2", "--out", str(tmp_path)])
    assert code == ExitCode.VALIDATION_FAILED
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith(
        "**FAIL on the high-fidelity 3-mode loop, 1 kHz ZOH, 4096-count encoder"
    )
    assert "3 of 3 cases fail (3 unstable" in out and "FAIL: unstable (spectral radius 1.0" in out
    doc = json.loads((tmp_path / "hifi_metrics.json").read_text())
    assert not doc["verdict"]["passed"] and not doc["margins"]["met"]
    assert doc["margins"]["worst"]["gauge"]["disk"]["value"] == 0  # unstable: no margin
    assert "no margin" in out


# --------------------------------------------------------------------------- robustness
@pytest.mark.slow
def test_robustness_command(files, tmp_path, capsys):
    cfg = files / "rob.toml"
    cfg.write_text(TINY + "\n[certificate]\nsamples = 1\nvalidation_samples = 10\n")
    code = main(
        [
            "robustness",
            str(files / "good.json"),
            "--config",
            str(cfg),
            "--samples",
            "8",
            "--workers",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    text = (tmp_path / "summary.md").read_text()
    assert "## Certificate (paper)" in text and "## Monte Carlo" in text
    for f in ("certificate.json", "certificate_paper.json", "montecarlo.json"):
        assert (tmp_path / f).exists()
    margins = json.loads((tmp_path / "montecarlo.json").read_text())["margins"]
    assert margins["sets"] == {"samples": 8} and "met" in margins
    assert "margins on the sampled 3-mode loop" in text


# --------------------------------------------------------------------------- pareto
@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--points", "1"], "--points: expected a whole number >= 2, got 1"),
        (["--grid", "1"], "--grid: expected 0 (no heat maps) or a whole number >= 2, got 1"),
        (["--grid", "-2"], "--grid: expected a whole number >= 0, got -2"),
    ],
)
def test_pareto_bad_flags(tmp_path, capsys, extra, match):
    assert main(["pareto", *extra, "--out", str(tmp_path)]) == 2
    _one_line_error(capsys, "pareto", match)


def test_pareto_config_errors_name_the_table(tmp_path, capsys):
    cfg = tmp_path / "p.toml"
    cfg.write_text("[pareto]\npoints = 3\nshade = 1\n")
    assert main(["pareto", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "pareto", "pareto: unknown key(s) shade")


# --------------------------------------------------------------------------- studies
def test_study_kinds_are_registered():
    from tuner.analysis.studies import study_kinds

    assert {"robustness", "pareto", "sensitivity"} <= set(study_kinds())


def _study(tmp_path: Path, text: str) -> Path:
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "config.toml").write_text(text, encoding="utf-8")
    return folder


@pytest.mark.slow
def test_robustness_study_tiny(files, tmp_path):
    from tuner.analysis.studies import run_study

    folder = _study(
        tmp_path,
        f"""
[study]
kind = "robustness"
gains = "{files / "good.json"}"
compare = ["lqr"]
certify_also = []
workers = 1
[montecarlo]
samples = 8
seed = 5
[spec]
settling_s_max = 0.9
[certificate]
samples = 1
validation_samples = 10
{TINY}""",
    )
    out = tmp_path / "out"
    text = run_study(str(folder), out)
    assert "CERTIFIED" in text
    assert (out / "summary.md").read_text().startswith("# Study `robustness`")
    doc = json.loads((out / "montecarlo.json").read_text())
    assert doc["spec"]["settling_s_max"] == 0.9 and doc["spec_source"] == "the study's [spec]"
    assert doc["samples"] == 8 and doc["seed"] == 5


@pytest.mark.slow
def test_sensitivity_study_tiny(files, tmp_path):
    from tuner.analysis.studies import run_study

    folder = _study(
        tmp_path,
        f"""
[study]
kind = "sensitivity"
gains = "{files / "good.json"}"
compare_paper = false
{TINY}""",
    )
    out = tmp_path / "out"
    run_study(str(folder), out)
    doc = json.loads((out / "sensitivity.json").read_text())
    assert list(doc) == ["tuned"]
    assert [p["name"] for p in doc["tuned"]["parameters"]] == ["B_eq", "K_t (= K_m)", "R_m"]
    assert (out / "sensitivity_tuned.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('[study]\nkind = "robustness"\ngains = 3\n', r"study.gains: expected \"tune\" or a gains"),
        ('[study]\nkind = "robustness"\nfoo = 1\n', r"study: unknown key\(s\) foo"),
        (
            '[study]\nkind = "sensitivity"\n[sensitivity]\nclamp = "soft"\ngains = "x"\n',
            r"sensitivity: unknown key\(s\) gains",
        ),
        (
            '[study]\nkind = "robustness"\n[montecarlo]\nspec = { foo = 1 }\n',
            r"\[montecarlo\] spec: the Monte Carlo yield is judged by the \[spec\] table",
        ),
        ('[study]\nkind = "pareto"\n[tune]\nbogus = 1\n', r"unknown key\(s\) in \[tune\]: bogus"),
    ],
)
def test_study_config_errors(tmp_path, text, match):
    from tuner.analysis.studies import run_study

    folder = _study(tmp_path, text)
    with pytest.raises(ConfigError, match=match):
        run_study(str(folder), tmp_path / "out")


# --------------------------------------------------------------------------- study file names
def _sweeps_config(group_name: str, extra: str = "") -> str:
    """A one-case paper_sweeps config (0.2 s) with one [[group]] named ``group_name``, every
    character outside [A-Za-z0-9] written as a TOML escape (any string can be tried)."""
    escaped = "".join(c if c.isascii() and c.isalnum() else f"\\U{ord(c):08X}" for c in group_name)
    return (
        '[study]\nkind = "paper_sweeps"\n[experiment]\nduration_s = 0.2\n'
        "[[case]]\nfigure = 2\nepsilon = 30.0\nc0 = 0.2\n"
        f'[[group]]\nname = "{escaped}"\nfigures = [2]\n{extra}'
    )


def _files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def _run_sweeps(root: Path, config: str, capsys) -> tuple[int, str, Path, set[Path]]:
    """``cltune study`` of ``config`` (in root/study) into root/a/b/out; returns the exit
    code, stderr, the out folder and every file the run created under root."""
    from _cli import run_cli

    folder = root / "study"
    folder.mkdir()
    (folder / "config.toml").write_text(config, encoding="utf-8")
    before = _files_under(root)
    out = root / "a" / "b" / "out"
    code, _, err = run_cli(["study", str(folder), "--out", str(out)], capsys)
    return code, err, out, _files_under(root) - before


@pytest.mark.parametrize(
    "name",
    ["../../x", "{root}/abs", "a/b", "..", ".hidden", "-rf", "", "x" * 65, "a\\b", "é"],
)
def test_group_names_that_are_not_file_stems_are_refused(tmp_path, capsys, name):
    # issue 10: name = "../../x" or an absolute path wrote the figure outside --out (exit 0)
    name = name.format(root=tmp_path)  # the absolute path points into tmp_path
    code, err, _, created = _run_sweeps(tmp_path, _sweeps_config(name), capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("cltune study: error: group[0].name: expected a file-name stem")
    assert lines[0].endswith(f"got {name!r}")
    assert created == set() and not (tmp_path / "a").exists()  # no file, no folder


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("", r"group\[0\].name: 'fig02' is the name of another figure of the study"),
        (
            '[[group]]\nname = "fig02x"\nfigures = [2]\n'
            '[[group]]\nname = "fig02x"\nfigures = [2]\n',
            r"group\[2\].name: 'fig02x' is the name of another figure",
        ),
        ("[[group]]\nname = 3\nfigures = [2]\n", r"group\[1\].name: expected a file-name stem"),
        ('[[group]]\nname = "y"\nfigures = [5]\n', r"group\[1\].figures: \[5\] match no"),
        (  # a typo in a group's list left that figure out silently
            '[[group]]\nname = "y"\nfigures = [2, 99]\n',
            r"group\[1\].figures: \[99\] is no \[\[case\]\] figure \(the cases: \[2\]\)",
        ),
        ('[[group]]\nname = "y"\nfile = "z"\n', r"group\[1\]: unknown key\(s\) file"),
        ("[[case]]\nfigure = 2\n", r"case\[1\].figure: figure 2 is given twice"),
        ("[[case]]\nfigure = true\n", r"case\[1\].figure: expected the paper's figure number"),
    ],
)
def test_study_file_names_must_not_clash(tmp_path, capsys, extra, message):
    # each clash would overwrite one figure with another silently
    import re

    text = _sweeps_config("fig02" if not extra else "ok", extra)
    code, err, _, created = _run_sweeps(tmp_path, text, capsys)
    assert code == 2, err
    assert re.search(message, err), err
    assert created == set() and not (tmp_path / "a").exists()


SAFE_LOOKING = st.sampled_from(
    ["ok", "a.b", "A_b-9", "x" * 64, "..x", "x..", "fig2", "a/../b", "~", "$HOME", "con", "nul"]
)
PATH_LIKE = st.lists(
    st.sampled_from(["..", ".", "/", "\\", "a", "x.y", "-", "_", "~", " ", "\x00", "/tmp"]),
    max_size=6,
).map("".join)
"""Names built from path pieces: traversals, absolute paths, separators, NUL."""


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    name=st.one_of(
        st.text(st.characters(blacklist_categories=("Cs",)), max_size=70),
        st.from_regex(r"\A[A-Za-z0-9._/\\-]{0,70}\Z"),
        PATH_LIKE,
        SAFE_LOOKING,
    )
)
def test_any_group_name_is_refused_or_stays_inside_out(capsys, monkeypatch, name):
    # figures are written by the study's own save_figure path, without rendering them (the
    # rendering is test_cli.py::test_study_paper_sweeps's): only where files go matters here
    monkeypatch.setattr("tuner.analysis.studies.plot_paper_layout", lambda *a, **k: None)
    monkeypatch.setattr(
        "tuner.analysis.studies.save_figure", lambda _, path: atomic_write_bytes(path, b"png")
    )
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        code, err, out, created = _run_sweeps(root, _sweeps_config(name), capsys)
        if code == 2:
            assert err.startswith("cltune study: error: group[0].name: "), err
            assert len(err.strip().splitlines()) == 1
            assert created == set()
        else:
            assert code == 0, err
            resolved_out = out.resolve()
            assert all(resolved_out in p.resolve().parents for p in created), created
            assert (out / f"{name}.png").is_file()


# --------------------------------------------------------------------------- issue 21
def _spec_file(folder: Path, name: str, **spec) -> Path:
    """A gains file (STABLE) whose validation record carries a specification, as the spec
    tune writes it (validation.spec)."""
    from tuner.tuning.specification import Specification

    record = {"verdict": "pass", "model": "sampled 3-mode loop"}
    record["spec"] = Specification(**spec).to_dict()
    write_gains_file(folder / name, STABLE, FlexibleLinkParams(), validation=record)
    return folder / name


@pytest.mark.parametrize(
    ("spec", "code", "head"),
    [
        ({"peak_alpha_deg_max": 0.5}, ExitCode.VALIDATION_FAILED, "**FAIL"),
        (
            {"overshoot_pct_max": 100.0, "peak_alpha_deg_max": 90.0, "disk_margin_min": 0.0}
            | {"delay_margin_s_min": 0.0},
            ExitCode.OK,
            "**PASS",
        ),
    ],
)
def test_validate_judges_the_file_spec_on_the_sampled_loop_by_default(
    files, tmp_path, capsys, spec, code, head
):
    """No --fidelity: the sampled 3-mode loop, judged by the gains file's own spec; a spec
    the gains miss exits VALIDATION_FAILED (the old default: the design model against
    validate's own 1.5 s / 10 deg, exit 0 whatever the yield)."""
    gains = _spec_file(tmp_path, "spec.json", **spec)
    argv = ["validate", str(gains), "--config", str(files / "hifi.toml"), "--samples", "6"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == code
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith(f"{head} on the sampled 3-mode loop, 1 kHz ZOH")
    assert "the gains file's spec (validation.spec)" in first
    assert f"peak tip deflection <= {spec['peak_alpha_deg_max']:g} deg" in first
    doc = json.loads((tmp_path / "o" / "montecarlo.json").read_text())
    assert doc["model"].startswith("sampled 3-mode loop") and doc["samples"] == 6
    assert doc["spec"]["peak_alpha_deg_max"] == spec["peak_alpha_deg_max"]
    assert doc["verdict"]["passed"] is (code == ExitCode.OK)


def test_validate_reads_the_montecarlo_table(files, tmp_path, capsys):
    """[montecarlo] of --config sets validate's samples, seed and confidence."""
    cfg = tmp_path / "mc.toml"
    cfg.write_text(
        (files / "hifi.toml").read_text() + "[montecarlo]\nsamples = 5\nseed = 11\n"
        "confidence = 0.9\n",
        encoding="utf-8",
    )
    gains = _spec_file(tmp_path, "g.json", peak_alpha_deg_max=90.0, overshoot_pct_max=100.0)
    main(["validate", str(gains), "--config", str(cfg), "--out", str(tmp_path / "o")])
    first = capsys.readouterr().out.splitlines()[0]
    assert ": tuned" not in first and "5 iid box samples" in first and "90% confidence" in first
    doc = json.loads((tmp_path / "o" / "montecarlo.json").read_text())
    assert (doc["samples"], doc["seed"], doc["confidence"]) == (5, 11, 0.9)


def test_montecarlo_spec_key_points_to_the_spec_table(files, tmp_path, capsys):
    cfg = tmp_path / "old.toml"
    cfg.write_text("[montecarlo]\nspec = { settling_time_s = 1.5 }\n", encoding="utf-8")
    argv = ["validate", str(files / "good.json"), "--config", str(cfg)]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "validate", "[montecarlo] spec: the Monte Carlo yield is judged by")
    assert not (tmp_path / "o").exists()


def test_certify_reads_the_certificate_table(files, tmp_path, monkeypatch):
    """[certificate] of --config sets certify's options; a flag wins over the table."""
    seen = {}

    def certify_sampled(K, box, *, loop, options, nominal, progress):
        seen["options"] = options
        raise ConfigError("stop here")

    monkeypatch.setattr("tuner.analysis.certificate.certify_sampled", certify_sampled)
    cfg = tmp_path / "cert.toml"
    cfg.write_text(
        TINY + "[certificate]\nsamples = 3\nseed = 5\nvalidation_samples = 7\n", encoding="utf-8"
    )
    argv = ["certify", str(files / "good.json"), "--config", str(cfg), "--seed", "9"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    opts = seen["options"]
    assert (opts.samples, opts.seed, opts.validation_samples) == (3, 9, 7)
