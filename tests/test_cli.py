"""Tests of the ``cltune`` command line (tuner/cli/, docs/design.md section 6).

``tuner.cli.main`` runs in-process (capsys) for speed; the installed ``cltune`` console script
runs through subprocess for the help text and one bad-input case. Outputs are checked against
the library called directly (tuner.sim.closed_loop.simulate + metrics), and every bad input must
exit non-zero with exactly one non-empty stderr line naming the field, writing nothing.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _cli import run_cli as _run

from plant.parameters import FlexibleLinkParams
from tuner.cli import build_parser, main
from tuner.cli._common import (
    EXIT_MEANINGS,
    ExitCode,
    FieldFlags,
    Parser,
    finite_float,
    positive_float,
    probability,
    whole_number,
)
from tuner.control.baselines import DEFAULT_LQR_Q, DEFAULT_LQR_R, lqr_law, pfl_law
from tuner.control.cl_gains import PAPER_GAINS, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.control.linear_law import LinearLaw
from tuner.sim.closed_loop import SimulationSpec, simulate
from tuner.sim.metrics import METRIC_NAMES

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
METRIC_KEYS = {
    "settling_time_s",
    "overshoot_pct",
    "peak_tip_deflection_deg",
    "peak_command_V",
    "saturated_fraction",
    "iae",
    "ise",
    "itae",
}
TABLE1 = FlexibleLinkParams()


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-strict JSON constant {name}")


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_constant)


def _assert_same_metrics(stored: dict[str, Any], law: LinearLaw, spec: SimulationSpec) -> None:
    """metrics.json == the metrics of simulate() called directly; inf stored as "inf"; a
    metrics.json of simulate names its model and that it judges no spec (issue 19)."""
    direct = simulate(law, TABLE1, spec).metrics().to_dict()
    if "model" in stored:
        assert stored["model"].startswith("design model (continuous, one link mode")
        assert stored["spec"] is None
        stored = {k: v for k, v in stored.items() if k not in ("model", "spec")}
    assert set(stored) == set(direct)
    for key, value in direct.items():
        if value == math.inf:
            assert stored[key] == "inf", key
        else:
            assert stored[key] == pytest.approx(value, rel=1e-12, abs=1e-15), key


def _files(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


# --------------------------------------------------------------------------- simulate
@pytest.mark.slow
def test_simulate_defaults_are_the_paper_gains(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    code, stdout, stderr = _run(["simulate", "--out", str(out)], capsys)
    assert code == 0, stderr
    assert _files(out) == {"metrics.json", "gains.json", "response.png"}

    metrics = _read_json(out / "metrics.json")
    assert set(metrics) == METRIC_KEYS | {"model", "spec"}
    assert tuple(metrics) == (*METRIC_NAMES, "model", "spec")
    assert "model: design model (continuous, one link mode, eqs. 28-33), 50 deg step" in stdout
    assert "spec: none (simulate reports the metrics, it judges no spec)" in stdout
    _assert_same_metrics(metrics, cl_law(PAPER_GAINS, TABLE1, "compensate"), SimulationSpec())

    loaded = load_gains_file(out / "gains.json", require_validation=False)
    assert loaded.gains == CLGains(a1=108.0, a2=-100.0, a3=101.0, epsilon=30.0, c0=0.2)
    assert loaded.friction == "compensate"
    assert loaded.voltage_limit_V == 4.2
    assert loaded.params == TABLE1
    # The gains file carries the same nominal metrics as metrics.json.
    nominal = {k: v for k, v in metrics.items() if k not in ("model", "spec")}
    assert loaded.document["metrics"]["nominal"] == nominal

    assert (out / "response.png").read_bytes()[:8] == PNG_MAGIC
    assert (out / "response.png").stat().st_size > 10_000

    # The metrics table: every row label and its value as printed.
    for label in (
        "settling time (2% band)",
        "overshoot",
        "peak tip deflection",
        "peak commanded voltage",
        "fraction of time saturated",
        "IAE",
        "ISE",
        "ITAE",
    ):
        assert label in stdout
    for key in METRIC_NAMES:
        v = metrics[key]
        assert ("inf (not settled)" if v == "inf" else f"{v:.4f}") in stdout
    assert str(out) in stdout


@pytest.mark.slow
def test_simulate_stores_inf_as_a_string(tmp_path, capsys) -> None:
    # 0.2 s is far too short for the lightly damped loop to settle: settling time is inf.
    out = tmp_path / "short"
    code, stdout, _ = _run(["simulate", "--duration", "0.2", "--out", str(out)], capsys)
    assert code == 0
    text = (out / "metrics.json").read_text(encoding="utf-8")
    assert "Infinity" not in text and "NaN" not in text
    metrics = _read_json(out / "metrics.json")
    assert metrics["settling_time_s"] == "inf"
    assert "inf (not settled)" in stdout
    _assert_same_metrics(
        metrics, cl_law(PAPER_GAINS, TABLE1, "compensate"), SimulationSpec(duration=0.2)
    )


@pytest.mark.slow
def test_an_unsettled_run_is_inf_in_every_json_it_writes(tmp_path, capsys) -> None:
    # The paper's gains do not settle in the default 4 s record (zeta 0.007, the first
    # mode's envelope e^(-0.093 t) is still 69 % at 4 s), nor on the 4 box plants below.
    code, stdout, _ = _run(["simulate", "--out", str(tmp_path / "sim")], capsys)
    assert code == 0 and "inf (not settled)" in stdout
    sim = _read_json(tmp_path / "sim" / "metrics.json")
    assert sim["settling_time_s"] == "inf"
    gains = tmp_path / "sim" / "gains.json"
    argv = ["validate", str(gains), "--fidelity", "design", "--samples", "4", "--workers", "1"]
    # never settled: outside any spec, so the validation fails (and says so), files written
    code = _run([*argv, "--quiet", "--out", str(tmp_path / "mc")], capsys)[0]
    assert code == ExitCode.VALIDATION_FAILED
    mc = _read_json(tmp_path / "mc" / "montecarlo.json")
    settling = mc["controllers"]["tuned"]["metrics"]["settling_time_s"]
    assert settling == {"worst": "inf", "median": "inf", "best": "inf", "mean": "inf"}
    tuned = mc["controllers"]["tuned"]
    assert tuned["settled_fraction"] == 0.0 and tuned["violations"] == tuned["samples"] == 4


@pytest.mark.slow
def test_simulate_flags_reach_the_simulation(tmp_path, capsys) -> None:
    out = tmp_path / "flags"
    argv = ["simulate", "--epsilon", "20", "--c0", "0.25", "--friction", "keep"]
    argv += ["--voltage-limit", "5", "--step-deg", "-30", "--duration", "2", "--dt", "0.002"]
    code, _, stderr = _run([*argv, "--out", str(out)], capsys)
    assert code == 0, stderr
    gains = PAPER_GAINS.replace(epsilon=20.0, c0=0.25)
    spec = SimulationSpec(theta_d=math.radians(-30.0), duration=2.0, dt=0.002, v_max=5.0)
    _assert_same_metrics(_read_json(out / "metrics.json"), cl_law(gains, TABLE1, "keep"), spec)
    loaded = load_gains_file(out / "gains.json", require_validation=False)
    assert loaded.gains == gains
    assert loaded.friction == "keep"
    assert loaded.voltage_limit_V == 5.0


@pytest.mark.parametrize(
    ("controller", "law"),
    [
        ("pfl", pfl_law(TABLE1, zeta=0.6, omega_n=6.5, friction="compensate")),
        ("lqr", lqr_law(TABLE1, Q=DEFAULT_LQR_Q, R=DEFAULT_LQR_R)),
    ],
)
@pytest.mark.slow
def test_simulate_baselines_write_no_gains_file(tmp_path, capsys, controller, law) -> None:
    out = tmp_path / controller
    code, stdout, stderr = _run(["simulate", "--controller", controller, "--out", str(out)], capsys)
    assert code == 0, stderr
    assert _files(out) == {"metrics.json", "response.png"}
    _assert_same_metrics(_read_json(out / "metrics.json"), law, SimulationSpec())
    assert (out / "response.png").read_bytes()[:8] == PNG_MAGIC
    assert "settling time (2% band)" in stdout


@pytest.mark.slow
def test_simulate_reuses_a_gains_file(tmp_path, capsys) -> None:
    first = tmp_path / "first"
    argv = ["simulate", "--epsilon", "15", "--c0", "0.5", "--friction", "keep"]
    code, _, _ = _run([*argv, "--voltage-limit", "6", "--out", str(first)], capsys)
    assert code == 0
    second = tmp_path / "second"
    code, _, stderr = _run(["simulate", str(first / "gains.json"), "--out", str(second)], capsys)
    assert code == 0, stderr
    # Gains, friction and voltage limit all come from the file: same metrics.
    assert _read_json(second / "metrics.json") == _read_json(first / "metrics.json")
    a, b = (
        load_gains_file(first / "gains.json", require_validation=False),
        load_gains_file(second / "gains.json", require_validation=False),
    )
    assert (a.gains, a.friction, a.voltage_limit_V, a.params) == (
        b.gains,
        b.friction,
        b.voltage_limit_V,
        b.params,
    )
    np.testing.assert_array_equal(a.K, b.K)


@pytest.mark.slow
def test_simulate_default_out_folder_is_under_runs(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    code, stdout, _ = _run(["simulate", "--duration", "0.5"], capsys)
    assert code == 0
    (folder,) = (tmp_path / "runs").iterdir()
    assert folder.name.startswith("simulate-")
    assert _files(folder) == {"metrics.json", "gains.json", "response.png"}
    assert f"wrote {Path('runs') / folder.name}/" in stdout


# --------------------------------------------------------------------------- bad input
def _good_gains(tmp_path: Path) -> str:
    return str(write_gains_file(tmp_path / "in" / "good.json", PAPER_GAINS, TABLE1))


def _malformed_gains(tmp_path: Path) -> str:
    path = tmp_path / "in" / "broken.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('{"schema_version": 1, "gains": {', encoding="utf-8")
    return str(path)


def _edited_gains(tmp_path: Path) -> str:
    path = Path(_good_gains(tmp_path))
    doc = json.loads(path.read_text(encoding="utf-8"))
    doc["gains"]["epsilon"] = 45.0  # K no longer matches
    path.write_text(json.dumps(doc), encoding="utf-8")
    return str(path)


def _bad_params_toml(tmp_path: Path) -> str:
    path = tmp_path / "in" / "p.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("[parameters]\nK_stiff = 1.3\n", encoding="utf-8")
    return str(path)


Argv = Callable[[Path], list[str]]
BAD_INPUTS: list[tuple[str, Argv, str]] = [
    ("unknown-flag", lambda p: ["simulate", "--bogus", "1"], r"unrecognized arguments: --bogus"),
    ("dt-abc", lambda p: ["simulate", "--dt", "abc"], r"--dt.*expected a real number.*'abc'"),
    ("dt-nan", lambda p: ["simulate", "--dt", "nan"], r"--dt.*must be finite"),
    ("dt-inf", lambda p: ["simulate", "--dt", "inf"], r"--dt.*must be finite"),
    ("dt-negative", lambda p: ["simulate", "--dt", "-1"], r"\bdt\b.*> 0"),
    (
        "dt-above-duration",
        lambda p: ["simulate", "--dt", "5", "--duration", "1"],
        r"error: --dt: must be <= duration",
    ),
    ("duration-zero", lambda p: ["simulate", "--duration", "0"], r"\bduration\b.*> 0"),
    (
        "voltage-limit-zero",
        lambda p: ["simulate", "--voltage-limit", "0"],
        r"voltage.limit.*in \(0, 24\]",
    ),
    ("step-zero", lambda p: ["simulate", "--step-deg", "0"], r"error: --step-deg: .*non-zero"),
    ("a2-breaks-40", lambda p: ["simulate", "--a2", "-200"], r"a1 \+ a2 > 0.*a1\*a3 - a2\^2 > 0"),
    ("c0-zero", lambda p: ["simulate", "--c0", "0"], r"c0 > 0"),
    ("controller", lambda p: ["simulate", "--controller", "pid"], r"--controller.*invalid choice"),
    ("friction", lambda p: ["simulate", "--friction", "none"], r"--friction.*invalid choice"),
    (
        "gains-missing",
        lambda p: ["simulate", str(p / "missing.json")],
        r"missing\.json: gains file not found",
    ),
    (
        "gains-malformed",
        lambda p: ["simulate", _malformed_gains(p)],
        r"broken\.json: not valid JSON",
    ),
    (
        "gains-K-disagrees",
        lambda p: ["simulate", _edited_gains(p)],
        r"state_feedback\.K .* disagrees",
    ),
    (
        "gains-with-epsilon",
        lambda p: ["simulate", _good_gains(p), "--epsilon", "20"],
        r"gains: a gains file cannot be combined .*--epsilon",
    ),
    (
        "params-missing",
        lambda p: ["simulate", "--params", str(p / "nope.toml")],
        r"nope\.toml: parameters file not found",
    ),
    (
        "params-unknown-name",
        lambda p: ["simulate", "--params", _bad_params_toml(p)],
        r"unknown parameter\(s\) K_stiff",
    ),
    ("no-command", lambda p: [], r"required: COMMAND"),
    ("unknown-command", lambda p: ["simulatee"], r"invalid choice: 'simulatee'"),
]


@pytest.mark.parametrize(("argv", "pattern"), [pytest.param(a, m, id=i) for i, a, m in BAD_INPUTS])
def test_bad_input_exits_with_one_line_and_writes_nothing(
    tmp_path, capsys, argv: Argv, pattern: str
) -> None:
    out = tmp_path / "out"
    args = argv(tmp_path)
    code, stdout, stderr = _run([*args, "--out", str(out)] if args else [], capsys)
    assert code == 2
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].strip()
    assert lines[0].startswith("cltune")
    assert re.search(pattern, lines[0]), lines[0]
    assert "Traceback" not in stderr
    assert "wrote" not in stdout
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.slow
def test_bad_input_after_a_good_run_leaves_the_outputs_alone(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert _run(["simulate", "--duration", "0.5", "--out", str(out)], capsys)[0] == 0
    before = {name: (out / name).read_bytes() for name in _files(out)}
    code, _, stderr = _run(["simulate", "--a2", "-200", "--out", str(out)], capsys)
    assert code == 2 and len(stderr.splitlines()) == 1
    assert {name: (out / name).read_bytes() for name in _files(out)} == before


def _non_utf8(tmp_path: Path, name: str) -> str:
    path = tmp_path / "in" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\xff\xfe{\x00}")
    return str(path)


def _a_folder(tmp_path: Path) -> str:
    path = tmp_path / "in" / "params.toml"
    path.mkdir(parents=True)
    return str(path)


@pytest.mark.parametrize(
    ("argv", "pattern"),
    [
        pytest.param(
            lambda p: ["simulate", _non_utf8(p, "g.json")],
            r"g\.json",
            id="gains-not-utf8",
        ),
        pytest.param(
            lambda p: ["simulate", "--params", _non_utf8(p, "p.toml")],
            r"p\.toml",
            id="params-not-utf8",
        ),
        pytest.param(
            lambda p: ["simulate", "--params", _a_folder(p)],
            r"params\.toml",
            id="params-is-a-folder",
        ),
    ],
)
def test_unreadable_input_files_exit_with_one_line(tmp_path, capsys, argv, pattern) -> None:
    out = tmp_path / "out"
    code, _, stderr = _run([*argv(tmp_path), "--out", str(out)], capsys)
    assert code == 2
    assert len(stderr.splitlines()) == 1
    assert re.search(pattern, stderr)
    assert not out.exists()


def test_out_naming_an_existing_file_exits_with_one_line(tmp_path, capsys) -> None:
    taken = tmp_path / "taken"
    taken.write_text("keep me", encoding="utf-8")
    code, _, stderr = _run(["simulate", "--duration", "0.1", "--out", str(taken)], capsys)
    assert code == 2
    assert len(stderr.splitlines()) == 1 and "out" in stderr
    assert taken.read_text(encoding="utf-8") == "keep me"


# --------------------------------------------------------------------------- console script
def _console_script() -> str:
    exe = shutil.which("cltune")
    assert exe is not None, "the cltune console script is not installed (pip install -e .)"
    return exe


@pytest.mark.slow
def test_console_script_help_lists_subcommands() -> None:
    proc = subprocess.run(
        [_console_script(), "--help"], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0
    assert "simulate" in proc.stdout and "study" in proc.stdout


@pytest.mark.slow
def test_console_script_bad_input_exits_2_with_one_line(tmp_path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run(
        [_console_script(), "simulate", "--dt", "abc", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "--dt" in lines[0]
    assert proc.stdout == ""
    assert not out.exists()


@pytest.mark.slow
def test_console_script_simulate_runs(tmp_path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run(
        [_console_script(), "simulate", "--duration", "0.5", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert _files(out) == {"metrics.json", "gains.json", "response.png"}
    _assert_same_metrics(
        _read_json(out / "metrics.json"),
        cl_law(PAPER_GAINS, TABLE1, "compensate"),
        SimulationSpec(duration=0.5),
    )


# --------------------------------------------------------------------------- study
STUDY_FILES = {
    "metrics.json",
    "metrics.csv",
    "summary.md",
    *(f"fig{k:02d}.png" for k in range(2, 12)),
    "epsilon_sweep.png",
    "c0_sweep.png",
    "damping_vs_c0.png",
}


@pytest.mark.slow
def test_study_paper_sweeps(tmp_path, capsys) -> None:
    out = tmp_path / "study"
    code, stdout, stderr = _run(["study", "paper_sweeps", "--out", str(out)], capsys)
    assert code == 0, stderr
    assert STUDY_FILES <= _files(out)
    for name in STUDY_FILES:
        if name.endswith(".png"):
            assert (out / name).read_bytes()[:8] == PNG_MAGIC, name

    doc = _read_json(out / "metrics.json")
    cases = doc["cases"]
    assert len(cases) == 10
    assert [c["case"] for c in cases] == [f"Fig. {k}" for k in range(2, 12)]
    for c in cases:
        assert METRIC_KEYS <= set(c)

    # Fig. 2 is the paper's main gains: the same numbers as `cltune simulate` computes.
    _assert_same_metrics(
        {k: cases[0][k] for k in METRIC_KEYS},
        cl_law(PAPER_GAINS, TABLE1, "compensate"),
        SimulationSpec(),
    )
    # Fig. 11 is PFL (zeta 0.6, omega_n 6.5).
    _assert_same_metrics(
        {k: cases[9][k] for k in METRIC_KEYS},
        pfl_law(TABLE1, zeta=0.6, omega_n=6.5, friction="compensate"),
        SimulationSpec(),
    )

    with (out / "metrics.csv").open(encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["case"] for r in rows] == [c["case"] for c in cases]
    assert float(rows[0]["overshoot_pct"]) == pytest.approx(cases[0]["overshoot_pct"], rel=1e-12)

    summary = (out / "summary.md").read_text(encoding="utf-8")
    assert sum(line.startswith("| Fig. ") for line in summary.splitlines()) == 10
    assert "Fig. 11" in stdout
    assert str(out) in stdout


def test_unknown_study_exits_2_naming_the_known_ones(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, stderr = _run(["study", "nosuchstudy"], capsys)
    assert code == 2
    lines = stderr.splitlines()
    assert len(lines) == 1
    assert "nosuchstudy" in lines[0] and "known: paper_sweeps" in lines[0]
    assert list(tmp_path.iterdir()) == []  # no runs/ folder was created


# --------------------------------------------------------------------------- shared parts
COMMANDS = {
    "tune",
    "simulate",
    "study",
    "migrate",
    "export",
    "certify",
    "validate",
    "robustness",
    "pareto",
    "margins",
    "rig",
    "identify",
}


def _commands() -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_every_command_is_registered() -> None:
    assert set(_commands()) == COMMANDS


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_flag_has_help_and_shows_its_default_once(command) -> None:
    parser = _commands()[command]
    text = parser.format_help()
    assert "(default: None)" not in text and "(default: False)" not in text
    formatter = parser._get_formatter()
    for action in parser._actions:
        if not action.option_strings or action.dest == "help":
            continue
        assert action.help, f"{command} {action.option_strings[0]} has no help"
        shown = formatter._expand_help(action) if action.help else ""
        assert shown.count("(default") <= 1, (command, action.option_strings[0], shown)
    for action in parser._actions:  # a default to show is shown (a switch is off, [] none)
        default = action.default
        if default in (None, argparse.SUPPRESS, False) or default == []:
            continue
        name = (action.option_strings or [action.dest])[0]
        assert f"(default: {default})" in formatter._expand_help(action), (command, name)


def test_tune_and_rig_help_explain_the_values() -> None:
    commands = _commands()
    tune = " ".join(commands["tune"].format_help().split())
    for text in (
        "'all' (a2, a3, epsilon and c0; a1 stays the start's)",
        "'epsilon,c0' (only those two",
        "comma list ('epsilon,c0,all')",
        "worst (the largest over the scenarios)",
        "cvar (the mean over the worst 1 - tune.cvar_beta share of them: with the default "
        "cvar_beta 0.8, the worst 20 %)",
        "mean (the average; weighted objective only)",
        "N samples of the uncertainty box",
        "the same seed gives the same scenarios",
        "--quiet",
    ):
        assert text in tune, text
    rig = " ".join(commands["rig"].format_help().split())
    for text in (
        "tip-deflection limit: the run stops (0 V, exit 12)",
        "hub-angle limit: the run stops (0 V, exit 12)",
        "more than N misses stop the run (0 V, exit 13)",
        "clamped at the gains file's voltage limit (voltage_limit_V, 4.2 V by default)",
        "watchdog, armed when sampling starts, sets the motor to 0 V when no write comes for "
        "10 sample periods (at least 50 ms",
    ):
        assert text in rig, text


@pytest.mark.parametrize("command", ["tune", "validate", "certify", "pareto", "study"])
def test_the_long_commands_take_quiet(command) -> None:
    help_text = _commands()[command].format_help()
    assert "-q, --quiet" in help_text and "no progress on stderr" in help_text


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (["tune", "--bogus"], "cltune tune: error: unrecognized arguments: --bogus"),
        (["--bogus", "tune"], "cltune tune: error: unrecognized arguments: --bogus"),
        (["tune", "extra"], "cltune tune: error: unrecognized arguments: extra"),
        (
            ["validate", "g.json", "--bogus", "3"],
            "cltune validate: error: unrecognized arguments: --bogus 3",
        ),
        (["certify"], "cltune certify: error: the following arguments are required: gains"),
        (
            ["pareto", "--points", "1"],
            "cltune pareto: error: argument --points: expected a whole number >= 2, got 1",
        ),
        (
            ["rig", "--backend", "sim"],
            "cltune rig: error: gains: a gains file is required (cltune rig GAINS ...)",
        ),
        (
            ["tune", "--mode", "epsilon"],
            "cltune tune: error: argument --mode: unknown mode 'epsilon' in 'epsilon'; valid: "
            "epsilon,c0 or all, or both as a comma list (epsilon,c0,all)",
        ),
        (["nope"], "cltune: error: argument COMMAND: invalid choice: 'nope'"),
    ],
)
def test_usage_errors_name_the_subcommand(argv, line, capsys) -> None:
    assert main(argv) == ExitCode.ERROR
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.splitlines()) == 1 and err.startswith(line), err


def test_help_texts_show_the_defaults(capsys) -> None:
    assert main(["tune", "--help"]) == 0
    tune = " ".join(capsys.readouterr().out.split())  # the text as read, not as wrapped
    for text in ("(default: 32)", "(default: worst)", "(default: 50,30)", "(default: sampled)"):
        assert text in tune, text
    assert main(["rig", "--help"]) == 0
    rig = " ".join(capsys.readouterr().out.split())
    assert "(default: 4.0)" in rig and "(default: q2_usb)" in rig and "Exit codes: 0" in rig
    assert "(default: the gains file's sampling.rate_hz)" in rig
    assert main(["--help"]) == 0
    top = " ".join(capsys.readouterr().out.split())
    assert "Exit codes: 0 done" in top and "130 interrupted" in top


def test_usage_errors_return_2_and_help_returns_0(capsys) -> None:
    assert main(["simulate", "--bogus"]) == ExitCode.ERROR == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
    assert main(["simulate", "--help"]) == ExitCode.OK == 0


def test_each_exit_code_has_one_meaning_and_is_in_the_help(capsys) -> None:
    from tuner.cli._common import RIG_EXIT
    from tuner.hardware.report import STATUSES

    assert len(ExitCode.__members__) == len(ExitCode)  # no aliases: one name per code
    assert set(EXIT_MEANINGS) == set(ExitCode.__members__)
    assert len(set(EXIT_MEANINGS.values())) == len(ExitCode)
    table = {c.name: c.value for c in ExitCode}
    assert table == {
        "OK": 0,
        "ERROR": 2,
        "NOT_CERTIFIED": 3,
        "NO_GAINS_SHIPPED": 4,
        "RIG_FAULT": 5,
        "NOT_SETTLED": 6,
        "RECORD_ELSEWHERE": 7,
        "IDENTIFY_REFUSED": 8,
        "IDENTIFY_UNCERTAIN": 9,
        "VALIDATION_FAILED": 10,
        "GAINS_REFUSED": 11,
        "LIMIT_TRIPPED": 12,
        "DEADLINE_MISSED": 13,
        "INTERRUPTED": 130,
    }
    assert set(RIG_EXIT) == set(STATUSES)  # every status of a run has its code
    assert main(["--help"]) == 0
    top = " ".join(capsys.readouterr().out.split())
    for code in ExitCode:
        assert f"{code.value} {' '.join(EXIT_MEANINGS[code.name].split())}" in top


def test_library_modules_define_no_exit_codes() -> None:
    """The library returns verdicts; only tuner.cli has numbers (issue 21 item 4)."""
    import importlib

    for name in (
        "tuner.tuning.shipping",
        "tuner.tuning.job",
        "tuner.analysis.high_fidelity",
        "tuner.hardware.report",
        "tuner.hardware.runner",
        "tuner.hardware.identify",
    ):
        module = importlib.import_module(name)
        assert not [n for n in vars(module) if n.startswith("EXIT_")], name
    from tuner.tuning.shipping import TuneOutcome

    assert "exit_code" not in TuneOutcome.__dataclass_fields__


HELP_ARGVS = [["--help"], *[[command, "--help"] for command in sorted(COMMANDS)]]


def _models_loaded_by(script: str) -> str:
    """Which of casadi and cvxpy a fresh interpreter has loaded after running ``script``
    (with ``contextlib``, ``io`` and ``sys`` imported), as the printed sorted list; the
    script's own asserts must hold."""
    report = "print(sorted(m for m in ('casadi', 'cvxpy') if m in sys.modules))\n"
    child = subprocess.run(
        [sys.executable, "-c", "import contextlib, io, sys\n" + script + report],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert child.returncode == 0, child.stderr
    return child.stdout.strip()


def test_help_loads_neither_casadi_nor_cvxpy() -> None:
    """``cltune --help`` and every ``cltune COMMAND --help`` in a fresh interpreter."""
    script = (
        "from tuner.cli import build_parser, main\n"
        f"argvs = {HELP_ARGVS!r}\n"
        "commands = build_parser()._subparsers._group_actions[0].choices\n"
        "assert sorted(commands) == sorted(a[0] for a in argvs[1:]), sorted(commands)\n"
        "for argv in argvs:\n"
        "    with contextlib.redirect_stdout(io.StringIO()):\n"
        "        assert main(argv) == 0, argv\n"
    )
    assert _models_loaded_by(script) == "[]"


def test_a_refused_flag_value_loads_neither_casadi_nor_cvxpy() -> None:
    """A command's start (its signal handling, ``tuner.hardware.signals``) loads no model: a
    flag value the tune refuses up front is refused without CasADi or cvxpy."""
    script = (
        "from tuner.cli import main\n"
        "with contextlib.redirect_stderr(io.StringIO()) as err:\n"
        "    code = main(['tune', '--scenarios', '-3'])\n"
        "assert code == 2 and 'scenarios' in err.getvalue(), (code, err.getvalue())\n"
    )
    assert _models_loaded_by(script) == "[]"


def test_interrupt_exits_130(tmp_path, capsys, monkeypatch) -> None:
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("tuner.analysis.studies.run_study", interrupted)
    assert main(["study", "paper_sweeps", "--out", str(tmp_path / "o")]) == 130
    assert capsys.readouterr().err == "cltune study: interrupted\n"


def test_field_flags_translate_fields_of_the_command() -> None:
    p = Parser(prog="x")
    p.add_argument("gains")
    p.add_argument("--validation-samples", help="h")
    p.add_argument("--objective", help="h")
    p.add_argument("--step-deg", help="h")
    flags = FieldFlags(p, {"theta_d": "--step-deg", "objective": None})
    rule = "expected a whole number >= 0, got -1"
    assert flags.translate(f"validation_samples: {rule}") == f"--validation-samples: {rule}"
    assert flags.translate("theta_d: must be finite") == "--step-deg: must be finite"
    for unchanged in (
        "gains: a positional argument has no flag",
        "objective: all weights are zero",  # the [objective] table, not --objective
        "spec.band: a config field",
        "certificate.samples: expected a whole number >= 0, got -1",
        "gains break the positivity inequalities (40)/(22): a1 + a2 > 0",
        "no field at all",
    ):
        assert flags.translate(unchanged) == unchanged


@pytest.mark.parametrize(
    ("kind", "text", "message"),
    [
        (finite_float, "abc", "expected a real number, got 'abc'"),
        (finite_float, "nan", "must be finite, got nan"),
        (positive_float, "0", "must be finite and > 0, got 0.0"),
        (probability, "1", "must be finite and in (0, 1), got 1.0"),
        (whole_number(1), "0", "expected a whole number >= 1, got 0"),
        (whole_number(0), "1.5", "expected a whole number >= 0, got '1.5'"),
        (whole_number(), "x", "expected a whole number, got 'x'"),
    ],
)
def test_argument_types_use_the_validation_vocabulary(kind, text, message) -> None:
    with pytest.raises(argparse.ArgumentTypeError) as info:
        kind(text)
    assert str(info.value) == message


def test_argument_types_accept_good_values() -> None:
    assert finite_float("-2.5") == -2.5 and positive_float("1e-3") == 1e-3
    assert probability("0.99") == 0.99
    assert whole_number(0)("0") == 0 and whole_number()("-3") == -3


_BLAS_PROBE = (
    "import os, sys; import tuner.cli; names = list(sys.modules); "
    "print(os.environ.get('OPENBLAS_NUM_THREADS'), "
    "names.index('tuner.cli._blas') < names.index('numpy'))"
)


@pytest.mark.parametrize(
    ("given", "want"),
    [({}, "1"), ({"OMP_NUM_THREADS": "2"}, "None"), ({"OPENBLAS_NUM_THREADS": "2"}, "2")],
)
def test_the_command_line_runs_one_blas_thread_unless_the_user_chose(given, want) -> None:
    """tuner.cli sets OPENBLAS_NUM_THREADS=1 before numpy loads (tuner/cli/_blas.py), and
    keeps a thread count the user set."""
    import os
    import sys

    env = {k: v for k, v in os.environ.items() if k not in _blas_vars()} | given
    proc = subprocess.run(
        [sys.executable, "-c", _BLAS_PROBE], env=env, capture_output=True, text=True, check=True
    )
    assert proc.stdout.split() == [want, "True"]


def _blas_vars() -> tuple[str, ...]:
    from tuner.cli._blas import THREAD_VARIABLES

    return THREAD_VARIABLES


# --- one command line: --quiet and --out everywhere, the gains file positional ------------------
def _command_parsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_every_command_has_quiet_and_out_and_a_positional_gains_file() -> None:
    for name, p in _command_parsers().items():
        flags = {s for a in p._actions for s in a.option_strings}
        assert {"--quiet", "-q", "--out"} <= flags, name
        gains = [a for a in p._actions if a.dest == "gains"]
        if gains:  # the commands that read a gains file take it as the first argument
            assert gains[0].option_strings == [], name


def test_simulate_gains_flag_is_a_deprecated_alias(tmp_path, capsys) -> None:
    gains = _good_gains(tmp_path)
    argv = ["--duration", "0.3", "--out"]
    new = _run(["simulate", gains, *argv, str(tmp_path / "a")], capsys)
    old = _run(["simulate", "--gains", gains, *argv, str(tmp_path / "b")], capsys)
    assert new[0] == old[0] == 0 and new[2] == ""
    assert old[2].count("\n") == 1 and "--gains FILE is deprecated" in old[2]
    # the two runs differ only by their folders
    assert new[1].replace(str(tmp_path / "a"), "") == old[1].replace(str(tmp_path / "b"), "")
    code, _, err = _run(["simulate", gains, "--gains", gains, "--out", str(tmp_path / "c")], capsys)
    assert code == 2 and err.count("\n") == 1 and "given twice" in err
    assert not (tmp_path / "c").exists()


def test_rig_needs_a_gains_file(tmp_path, capsys) -> None:
    code, _, err = _run(["rig", "--backend", "sim", "--out", str(tmp_path / "r")], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "gains: a gains file is required" in err and not (tmp_path / "r").exists()


def test_migrate_writes_under_runs_by_default(tmp_path, capsys, monkeypatch) -> None:
    v1 = Path(__file__).with_name("data") / "gains_v1_default_tune.json"
    source = tmp_path / "in" / "old.json"
    source.parent.mkdir()
    shutil.copy(v1, source)
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(["migrate", str(source), "--quiet"], capsys)
    assert code == 0, err
    (written,) = (tmp_path / "runs").glob("migrate-*/old.v2.json")
    assert sorted(p.name for p in source.parent.iterdir()) == ["old.json"]  # nothing beside
    assert out.splitlines()[-1].startswith(f"wrote {written.relative_to(tmp_path)} (schema")


def test_every_writing_command_ends_with_one_wrote_line(tmp_path, capsys) -> None:
    """simulate, migrate and export print their result, then ``wrote PATH`` last."""
    gains = tmp_path / "s" / "gains.json"
    code, out, _ = _run(["simulate", "--duration", "0.3", "--out", str(gains.parent)], capsys)
    assert code == 0 and out.splitlines()[-1] == f"wrote {gains.parent}/"
    code, out, _ = _run(
        [
            "export",
            str(gains),
            "--to",
            "python",
            "--accept-unvalidated",
            "--out",
            str(tmp_path / "x"),
        ],
        capsys,
    )
    assert code == 0 and out.splitlines()[-1].startswith(f"wrote {tmp_path / 'x'}/cltune_gains")


def test_migrate_never_replaces_its_input_even_with_force(tmp_path, capsys) -> None:
    source = tmp_path / "old.json"
    shutil.copy(Path(__file__).with_name("data") / "gains_v1_default_tune.json", source)
    before = source.read_bytes()
    code, _, err = _run(["migrate", str(source), "--out", str(source), "--force"], capsys)
    assert code == 2 and err.count("\n") == 1 and "is the input" in err
    assert source.read_bytes() == before


def test_tune_result_names_its_models() -> None:
    """The tune's printed result opens with the model it tuned on and the one that decided."""
    from tuner.cli.tune import _model_line
    from tuner.tuning.config import load_tune_config

    sampled = load_tune_config()
    assert _model_line(sampled) == f"tuned and checked on the {sampled.loop.label}"
    design = load_tune_config(
        overrides={"loop": {"model": "design"}, "tune": {"objective": "weighted"}}
    )
    line = _model_line(design)
    assert line.startswith("tuned on the design model") and line.endswith(design.loop.label)
