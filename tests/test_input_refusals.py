"""Input that used to end in a traceback is refused in one line naming its field (issue 19).

Each case is the reproduction of a traceback found on a14dc33 (ZeroDivisionError, OverflowError,
ValueError, MemoryError, UnicodeEncodeError, TypeError): the command now exits 2 with
``cltune CMD: error: <field>: <rule>, got <value>`` and writes nothing, and the last-resort
handler (one line and a saved traceback) is kept for what no check foresaw.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _cli import run_cli
from _shared import V1_FILE, write_json

from plant.errors import ConfigError
from tuner.hardware.log import LOG_COLUMNS, LOG_FORMAT, read_log

BIG = 10**400  # a JSON integer beyond float range


def _one_line_refusal(code: int, out: str, err: str, command: str, field: str) -> None:
    """Exit 2, nothing on stdout, one line on stderr that names ``field`` (no traceback)."""
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cltune {command}: error: "), err
    assert field in lines[0] and "internal error" not in lines[0], lines[0]
    assert "Traceback" not in err and out == ""


# --------------------------------------------------------------------------- v1 migration
def _v1(**edits: object) -> dict:
    doc = json.loads(V1_FILE.read_text(encoding="utf-8"))
    for dotted, value in edits.items():
        *parents, last = dotted.split("__")
        node = doc
        for key in parents:
            node = node[key]
        node[last] = value
    return doc


V1_CASES = [
    ({"nominal_parameters__L_link": 0}, "nominal_parameters.L_link: must be finite and in"),
    ({"nominal_parameters__L_link": BIG}, "nominal_parameters.L_link: must be finite"),
    ({"nominal_parameters__L_link": "x"}, "nominal_parameters.L_link: expected a real number"),
    ({"validation__loop__rate_hz": 0}, "validation.loop.rate_hz: must be finite and > 0, got 0"),
    ({"validation__loop__rate_hz": BIG}, "validation.loop.rate_hz: must be finite and > 0"),
    ({"validation__loop__filter_cutoff_hz": BIG}, "validation.loop.filter_cutoff_hz: must be"),
    ({"validation__loop__filter_damping": 0}, "validation.loop.filter_damping: must be finite"),
    ({"validation__loop__delay_samples": 2}, "validation.loop.delay_samples: expected a whole"),
    ({"validation__loop__rate_hz": 20.0}, "validation.loop: filter cutoff: must be below"),
]


@pytest.mark.parametrize(("edits", "field"), V1_CASES)
@pytest.mark.parametrize("command", ["export", "migrate"])
def test_a_bad_version_1_field_is_refused_by_migrate_and_export(
    tmp_path, capsys, edits, field, command
) -> None:
    src = tmp_path / "old.json"
    src.write_text(json.dumps(_v1(**edits)), encoding="utf-8")
    out = tmp_path / "out"
    argv = (
        ["export", str(src), "--to", "python", "--out", str(out), "--accept-unvalidated"]
        if command == "export"
        else ["migrate", str(src), "--out", str(out)]
    )
    code, stdout, err = run_cli(argv, capsys)
    _one_line_refusal(code, stdout, err, command, field)
    assert f"{src}: " in err and "cannot migrate the file" in err and not out.exists()


# --------------------------------------------------------------------------- rig log metadata
def _log(tmp_path: Path, run_line: str) -> Path:
    """A minimal rig log of three rest rows at 1 kHz whose ``run`` metadata is ``run_line``."""
    rows = []
    for k in range(3):
        cells = {c: "0.0" for c in LOG_COLUMNS}
        cells |= {"t": repr(k * 1e-3), "phase": "rest"}
        rows.append(",".join(cells[c] for c in LOG_COLUMNS))
    text = "\n".join([f"# {LOG_FORMAT}", f"# run: {run_line}", ",".join(LOG_COLUMNS), *rows])
    path = tmp_path / "log.csv"
    path.write_text(text + "\n", encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("run_line", "match"),
    [
        ('{"rate_hz": 1' + "0" * 4999 + "}", r"line 2: metadata holds an integer of more than"),
        ('{"duration_s": 1' + "0" * 4999 + "}", r"line 2: metadata holds an integer of more"),
        ('{"rate_hz": ' + str(BIG) + "}", r"run\.rate_hz: must be finite and > 0, got an int"),
        ('{"rate_hz": 0}', r"run\.rate_hz: must be finite and > 0, got 0"),
    ],
)
def test_a_rig_log_with_an_out_of_range_number_is_refused(tmp_path, run_line, match) -> None:
    assert read_log(_log(tmp_path, '{"rate_hz": 1000.0}')).n_control == 3
    with pytest.raises(ConfigError, match=match):
        read_log(_log(tmp_path, run_line))


def test_identify_refuses_a_5000_digit_integer_in_the_run_line(tmp_path, capsys) -> None:
    log = _log(tmp_path, '{"rate_hz": 1' + "0" * 4999 + "}")
    code, out, err = run_cli(["identify", str(log), "--out", str(tmp_path / "p.toml")], capsys)
    _one_line_refusal(code, out, err, "identify", "metadata holds an integer")
    assert not (tmp_path / "p.toml").exists()


# --------------------------------------------------------------------------- last resort
def test_an_unforeseen_error_is_one_line_with_its_saved_traceback(
    tmp_path, capsys, monkeypatch
) -> None:
    import tempfile

    def broken(args):
        raise RuntimeError("a bug\nover two lines")

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr("tuner.cli.handoff._run_migrate", broken)  # read when the parser is built
    code, _, err = run_cli(["migrate", str(V1_FILE), "--out", str(tmp_path / "m")], capsys)
    saved = sorted(tmp_path.glob("cltune-traceback-*.txt"))
    assert code == 2 and len(err.strip().splitlines()) == 1 and len(saved) == 1
    assert err.startswith("cltune migrate: error: internal error RuntimeError: a bug over two")
    assert str(saved[0]) in err and "Traceback" in saved[0].read_text(encoding="utf-8")


def test_a_path_that_is_not_utf8_prints_escaped_on_a_strict_stdout(tmp_path) -> None:
    import os
    import subprocess
    import sys

    out = os.fsdecode(os.fsencode(str(tmp_path)) + b"/bad\xffname")
    env = {**os.environ, "PYTHONIOENCODING": "utf-8:strict", "LC_ALL": "C.UTF-8"}
    script = "import sys; from tuner.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run(
        [sys.executable, "-c", script, "migrate", str(V1_FILE), "--out", out],
        env=env,
        capture_output=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert b"bad\\udcffname" in proc.stdout and b"Traceback" not in proc.stderr
    assert os.listdir(tmp_path) == [os.fsdecode(b"bad\xffname")]


# --------------------------------------------------------------------------- memory
@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["certify", "--samples", "1000000000"], "--samples: needs about"),
        (["certify", "--model", "design", "--samples", "1000000000"], "--samples: needs about"),
        (["certify", "--validation-samples", "1000000000"], "--validation-samples: needs about"),
        (["validate", "--fidelity", "high", "--samples", "1000000000"], "--samples: needs"),
        (["margins", "--samples", "1000000000"], "--samples: needs about"),
    ],
)
def test_sizes_the_machine_cannot_hold_are_refused_with_the_estimate(
    tmp_path, capsys, argv, field
) -> None:
    out = tmp_path / "out"
    code, stdout, err = run_cli([*argv, str(V1_FILE), "--out", str(out), "-q"], capsys)
    _one_line_refusal(code, stdout, err, argv[0], field)
    assert "is available" in err and not out.exists()


# --------------------------------------------------------------------------- export text
AWKWARD = "a /* b */ c \U0001f600 ä ???/"
"""Text a gains file may hold: a C comment opener and closer, a character outside the BMP,
a C99 trigraph (``??/``, a line splice at the end of a line)."""


def _awkward_file(tmp_path: Path, lone_surrogate: bool = False) -> Path:
    doc = _v1()
    doc["validation"]["model"] = AWKWARD + ("\udcff" if lone_surrogate else "")
    doc["provenance"]["git_commit"] = AWKWARD
    path = tmp_path / "g.json"
    path.write_text(json.dumps(doc), encoding="utf-8")  # ASCII: "\ud83d\ude00", "\udcff"
    return path


def test_the_c_header_of_awkward_text_compiles_with_wall_werror(tmp_path, capsys) -> None:
    import shutil
    import subprocess

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler on this machine")
    out = tmp_path / "out"
    code, _, err = run_cli(
        [
            "export",
            str(_awkward_file(tmp_path)),
            "--to",
            "c",
            "--out",
            str(out),
            "--accept-unvalidated",
        ],
        capsys,
    )
    assert code == 0, err
    header = (out / "cltune_gains.h").read_text(encoding="utf-8")
    assert "a / * b * / c" in header and "??" not in header
    (tmp_path / "main.c").write_text('#include "cltune_gains.h"\nint main(void) { return 0; }\n')
    flags = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-fsyntax-only"]
    run = subprocess.run(
        [cc, *flags, "-I", str(out), str(tmp_path / "main.c")], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr


def test_the_python_export_keeps_text_outside_the_bmp_exactly(tmp_path, capsys) -> None:
    import importlib.util
    import io

    out = tmp_path / "out"
    argv = ["export", str(_awkward_file(tmp_path, lone_surrogate=True)), "--to", "python"]
    argv.append("--accept-unvalidated")  # a version-1 record is not bound (not validated)
    code, _, err = run_cli([*argv, "--out", str(out)], capsys)
    assert code == 0, err
    text = (out / "cltune_gains.py").read_text(encoding="utf-8")
    assert "\\U0001f600" in text and "\\udcff" in text  # escapes in the source
    spec = importlib.util.spec_from_file_location("cltune_gains_awkward", out / "cltune_gains.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.PROVENANCE["gains_git_commit"] == AWKWARD  # one character, not two halves
    assert module.PROVENANCE["validation_model"] == AWKWARD + "\udcff"  # exactly the file's
    buf = io.TextIOWrapper(io.BytesIO(), encoding="utf-8")
    print(module.PROVENANCE["gains_git_commit"], file=buf)  # raised for a surrogate pair
    buf.flush()
    assert "\U0001f600".encode() in buf.buffer.getvalue()


def test_the_mat_export_escapes_a_lone_surrogate(tmp_path, capsys) -> None:
    from scipy.io import loadmat

    out = tmp_path / "out"
    argv = ["export", str(_awkward_file(tmp_path, lone_surrogate=True)), "--to", "mat"]
    argv.append("--accept-unvalidated")
    code, _, err = run_cli([*argv, "--out", str(out)], capsys)
    assert code == 0, err
    mat = loadmat(out / "cltune_gains.mat", simplify_cells=True)["cltune_gains"]
    assert mat["provenance"]["validation_model"] == AWKWARD + "\\udcff"
    assert mat["provenance"]["gains_git_commit"] == AWKWARD


# --------------------------------------------------------------------------- nominal parameters
@pytest.mark.parametrize("version", [1, 2])
def test_a_gains_file_missing_a_nominal_parameter_is_refused(tmp_path, version) -> None:
    from plant.errors import GainsFileError
    from tuner.control.gains_file import load_gains_file
    from tuner.control.gains_format import migrate

    doc = _v1() if version == 1 else migrate(_v1())
    loaded = load_gains_file(write_json(tmp_path / "g.json", doc), require_validation=False)
    assert loaded.params.K_st == doc["nominal_parameters"]["K_st"]
    del doc["nominal_parameters"]["K_st"]
    with pytest.raises(GainsFileError, match=r"nominal_parameters: missing K_st \(a gains file"):
        load_gains_file(write_json(tmp_path / "g.json", doc), require_validation=False)


def test_the_schema_requires_every_nominal_parameter_as_the_loader_does() -> None:
    from plant.parameters import PARAM_NAMES
    from tuner.control.gains_format import SCHEMA_PATH

    schema = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))
    assert set(schema["properties"]["nominal_parameters"]["required"]) == set(PARAM_NAMES)


# --------------------------------------------------------------------------- honest texts
def test_the_report_labels_the_peak_command_as_before_the_clamp() -> None:
    import numpy as np

    from tuner.tuning.config import load_tune_config
    from tuner.tuning.report import lead_table
    from tuner.tuning.specification import spec_summary

    cfg = load_tune_config()
    rows = np.array([[0.8, 1.0, 4.0, 4.5, 12.3], [0.7, 0.5, 3.0, 3.5, 9.0]])  # K.e of 12.3 V
    text = lead_table(cfg, {"t": {"tuning": spec_summary(rows, cfg.specification)}}, "t")
    row = next(line for line in text.splitlines() if "peak command" in line)
    assert row.startswith("| peak command before the clamp [V] | none (applied ≤ 4.2) | 12.30")
    assert "clamped at" not in text


@pytest.mark.parametrize(
    ("amplitude", "text"),
    [
        (1.06e4, "more than 180 deg (the certificate's region on the design model, not a limit"),
        (6.6, "6.6 deg (the certificate's region on the design model, not a limit or a usable"),
        (0.0, "none"),
    ],
)
def test_a_certified_step_is_not_printed_as_a_usable_move(amplitude, text) -> None:
    from tuner.analysis.certificate import certified_step_text

    assert certified_step_text(amplitude).startswith(text)


def test_counts_per_rev_beyond_float_range_is_refused_not_an_overflow() -> None:
    from plant.sensors import SensorSpec, encoder_resolution

    for make in (encoder_resolution, lambda n: SensorSpec(counts_per_rev=n)):
        with pytest.raises(ConfigError, match=r"counts_per_rev: expected a whole number between"):
            make(BIG)


# --------------------------------------------------------------------------- tune config
def test_a_tune_config_clamp_above_24_v_is_refused_when_loaded(tmp_path, capsys) -> None:
    from tuner.tuning.config import load_tune_config

    with pytest.raises(ConfigError, match=r"^experiment\.voltage_limit_V: must be finite and in"):
        load_tune_config(overrides={"experiment": {"voltage_limit_V": 25.0}})
    config = tmp_path / "c.toml"
    config.write_text("[experiment]\nvoltage_limit_V = 25.0\n", encoding="utf-8")
    out = tmp_path / "out"
    code, stdout, err = run_cli(["tune", "--config", str(config), "--out", str(out)], capsys)
    _one_line_refusal(code, stdout, err, "tune", "experiment.voltage_limit_V: must be finite")
    assert "(0, 24], got 25.0" in err and not out.exists()


def test_the_seed_flag_help_and_rule_agree(tmp_path, capsys) -> None:
    code, out, _ = run_cli(["tune", "--help"], capsys)
    assert code == 0 and "any whole number" not in out and "a whole number >= 0" in out
    code, stdout, err = run_cli(["tune", "--seed", "-1", "--out", str(tmp_path / "o")], capsys)
    _one_line_refusal(code, stdout, err, "tune", "--seed: expected a whole number >= 0, got -1")
    assert "tune.seed" not in err and not (tmp_path / "o").exists()
