"""``cltune export``: a gains file as MATLAB, .mat, C and standalone Python code, each carrying
the file's numbers exactly and its provenance, the C and Python laws agreeing with
tuner.controller.Controller, and every refusal."""

from __future__ import annotations

import ast
import copy
import hashlib
import importlib.util
import inspect
import itertools
import json
import math
import re
import shutil
import subprocess
import sys
from datetime import datetime
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from _cli import run_cli
from _shared import GOOD, PASSED_500, TABLE1, V1_FILE

from plant.errors import GainsFileError
from tuner.cli.handoff import EXPORT_TARGETS
from tuner.control import export, sampled_law
from tuner.control.gains_file import gains_document, load_gains_file, write_gains_file
from tuner.control.gains_format import migrate
from tuner.controller import Controller

V1_VERDICT = (
    "none: its validation record (version 1) is not bound to the gains, K and loop beside it "
    "(exported unvalidated)"
)
"""The provenance's verdict of an export of a version-1 file (--accept-unvalidated)."""
N_SEQUENCES = 1000
TOL_V = 1e-12
CC_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]


@pytest.fixture(scope="module")
def gains_500(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A version-2 file validated on a 500 Hz loop with 40 Hz filters (not the defaults)."""
    return write_gains_file(
        tmp_path_factory.mktemp("g") / "gains.json", GOOD, TABLE1, validation=PASSED_500
    )


def _export(path: Path, target: str, out: Path, capsys, *extra: str) -> tuple[int, str, str]:
    return run_cli(["export", str(path), "--to", target, "--out", str(out), *extra], capsys)


def _document(path: Path) -> dict:
    """The file's document as version 2 (a version-1 file through gains_format.migrate)."""
    return migrate(json.loads(path.read_text(encoding="utf-8")))


# --------------------------------------------------------------------------- reading back
_MATLAB_LINE = re.compile(
    r"^cltune_gains\.(?P<name>[A-Za-z_][\w.]*) = "
    r"(?P<value>'(?:[^']|'')*'|\[[^\]]*\]|[-+0-9.eE]+|struct\(\));(?:\s+%.*)?$"
)


def _parse_matlab(text: str) -> dict:
    """Every ``cltune_gains.NAME = VALUE;`` of the script: numbers as float, rows as lists,
    char arrays as str (a small parser of the subset the export writes)."""
    values: dict = {}
    for line in text.splitlines():
        if not line.startswith("cltune_gains."):
            assert line == "" or line.startswith("%") or line == "cltune_gains = struct();", line
            continue
        m = _MATLAB_LINE.match(line)
        assert m, f"not an assignment of the expected form: {line}"
        raw = m["value"]
        if raw.startswith("'"):
            value: object = raw[1:-1].replace("''", "'")
        elif raw.startswith("["):
            value = [float(v) for v in raw[1:-1].split(",")]
        elif raw == "struct()":
            continue
        else:
            value = float(raw)
        values[m["name"]] = value
    return values


def _expected(path: Path) -> dict:
    """The struct's values as the gains file states them (read from its JSON here)."""
    doc = _document(path)
    filt, sensors = doc["derivative_filter"], doc["sensors"]
    return {
        "K": doc["state_feedback"]["K"],
        "V_max": doc["voltage_limit_V"],
        "Ts": doc["sampling"]["period_s"],
        "rate_hz": doc["sampling"]["rate_hz"],
        "delay_samples": doc["sampling"]["delay_samples"],
        "filter_num": filt["num"],
        "filter_den": filt["den"],
        "filter_cutoff_hz": filt["cutoff_hz"],
        "filter_cutoff_rad_s": filt["cutoff_rad_s"],
        "filter_damping": filt["damping"],
        "counts_per_rev": sensors["encoder"]["counts_per_rev"],
        "rad_per_count": sensors["encoder"]["rad_per_count"],
        "gauge_V_per_inch": sensors["strain_gauge"]["V_per_inch"],
        "L_link_m": sensors["strain_gauge"]["L_link_m"],
        "rad_per_V": sensors["strain_gauge"]["rad_per_V"],
    }


def _check_provenance(prov: dict, path: Path, target: str, verdict: str, model: str) -> None:
    assert prov["source"] == str(path.resolve())
    assert prov["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert prov["exported_by"] == f"cltune export --to {target}"
    assert prov["validation_verdict"] == verdict and prov["validation_model"] == model
    assert datetime.fromisoformat(prov["created"]).tzinfo is not None
    assert re.fullmatch(r"[0-9a-f]{40}|unknown", prov["git_commit"])
    assert prov["cltune_version"]
    rate = _document(path)["sampling"]["rate_hz"]
    assert prov["loop"].startswith(f"{rate:g} Hz, zero-order hold, delay 0 sample(s)")


def _import(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _c_constants(text: str) -> dict:
    """``static const double NAME = x;`` and ``NAME[n] = {...};`` of the header."""
    values: dict = {}
    for m in re.finditer(r"static const (?:double|long|int) (\w+)(?:\[\d\])? = ([^;]+);", text):
        raw = m[2].strip()
        if raw.startswith("{"):
            values[m[1]] = [float(v) for v in raw[1:-1].split(",")]
        else:
            values[m[1]] = float(raw.rstrip("L"))
    return values


def _read_back(target: str, file: Path) -> dict:
    """K, V_max, Ts, filter num / den and the sha256 read from an export, by the means its
    users have (a MATLAB-subset parser, loadmat, the header's text, an import)."""
    if target == "matlab":
        v = _parse_matlab(file.read_text(encoding="utf-8"))
        return {
            "K": v["K"],
            "V_max": v["V_max"],
            "Ts": v["Ts"],
            "num": v["filter_num"],
            "den": v["filter_den"],
            "sha256": v["provenance.sha256"],
        }
    if target == "mat":
        from scipy.io import loadmat

        s = loadmat(file, simplify_cells=True)["cltune_gains"]
        return {
            "K": s["K"].tolist(),
            "V_max": s["V_max"],
            "Ts": s["Ts"],
            "num": s["filter_num"].tolist(),
            "den": s["filter_den"].tolist(),
            "sha256": s["provenance"]["sha256"],
        }
    if target == "c":
        text = file.read_text(encoding="utf-8")
        c = _c_constants(text)
        sha = re.search(r'CLTUNE_GAINS_SHA256\[\] = "([0-9a-f]{64})";', text)
        assert sha
        return {
            "K": c["CLTUNE_K"],
            "V_max": c["CLTUNE_V_MAX"],
            "Ts": c["CLTUNE_TS"],
            "num": c["CLTUNE_FILTER_NUM"],
            "den": c["CLTUNE_FILTER_DEN"],
            "sha256": sha[1],
        }
    mod = _import(file, f"cltune_gains_{target}")
    return {
        "K": list(mod.K),
        "V_max": mod.V_MAX,
        "Ts": mod.TS,
        "num": list(mod.FILTER_NUM),
        "den": list(mod.FILTER_DEN),
        "sha256": mod.PROVENANCE["sha256"],
    }


# --------------------------------------------------------------------------- round trips
def test_the_cli_choices_are_the_library_targets() -> None:
    assert EXPORT_TARGETS == export.TARGETS == ("matlab", "mat", "c", "python")


@pytest.mark.parametrize("gains", ["v1", "v2-500Hz"])
@pytest.mark.parametrize("target", export.TARGETS)
def test_every_export_round_trips_the_file_numbers_exactly(
    tmp_path, capsys, gains_500, target, gains
) -> None:
    path = V1_FILE if gains == "v1" else gains_500
    # version 1's validation record is not bound to its gains: exported only as unvalidated
    extra, verdict = (
        (("--accept-unvalidated",), "NOT validated") if gains == "v1" else ((), "validated")
    )
    code, out, err = _export(path, target, tmp_path / "out", capsys, *extra)
    file = tmp_path / "out" / export.FILE_NAMES[target]
    assert (code, err) == (0, "")
    assert out == f"wrote {file} ({target}, from {path}, {verdict})\n"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [file.name]  # no temp left
    doc = _document(path)
    got = _read_back(target, file)
    assert got == {
        "K": doc["state_feedback"]["K"],
        "V_max": doc["voltage_limit_V"],
        "Ts": doc["sampling"]["period_s"],
        "num": doc["derivative_filter"]["num"],
        "den": doc["derivative_filter"]["den"],
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
    }


def test_the_matlab_script_defines_every_value_of_the_file_exactly(
    tmp_path, capsys, gains_500
) -> None:
    assert _export(gains_500, "matlab", tmp_path, capsys)[0] == 0
    text = (tmp_path / "cltune_gains.m").read_text(encoding="utf-8")
    values = _parse_matlab(text)
    prov = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("provenance.")}
    struct = {k: v for k, v in values.items() if not k.startswith("provenance.")}
    state_order = struct.pop("state_order")
    assert struct == _expected(gains_500)  # every number, exactly (float == float)
    assert state_order == "e = [alpha, theta - theta_d, alpha_dot, theta_dot]"
    assert sorted(prov) == sorted(export.PROVENANCE_KEYS)
    _check_provenance(prov, gains_500, "matlab", "pass", "test")
    assert prov["schema_version"] == "2"
    # the provenance is in the comments too
    assert f"%   sha256               : {prov['sha256']}" in text.splitlines()


def test_the_mat_file_holds_the_same_struct(tmp_path, capsys) -> None:
    from scipy.io import loadmat

    assert _export(V1_FILE, "mat", tmp_path, capsys, "--accept-unvalidated")[0] == 0
    s = loadmat(tmp_path / "cltune_gains.mat", simplify_cells=True)["cltune_gains"]
    raw = loadmat(tmp_path / "cltune_gains.mat")["cltune_gains"][0, 0]
    assert raw["K"].shape == (1, 4) and raw["filter_num"].shape == (1, 3)  # rows, for Simulink
    prov = s.pop("provenance")
    state_order = s.pop("state_order")
    got = {k: (v.tolist() if isinstance(v, np.ndarray) else float(v)) for k, v in s.items()}
    assert got == _expected(V1_FILE)
    assert state_order == "e = [alpha, theta - theta_d, alpha_dot, theta_dot]"
    assert all(isinstance(v, str) for v in prov.values())
    assert sorted(prov) == sorted(export.PROVENANCE_KEYS)
    model = json.loads(V1_FILE.read_text())["validation"]["model"]
    _check_provenance(prov, V1_FILE, "mat", V1_VERDICT, model)
    assert prov["schema_version"] == "1 (read as 2 through migrate)"
    assert prov["gains_git_commit"] == "1759cd2fa47ab4a51bd4b34b322231a5af6f0cbf"


def test_the_python_module_uses_only_the_standard_library(tmp_path, capsys, gains_500) -> None:
    assert _export(gains_500, "python", tmp_path, capsys)[0] == 0
    file = tmp_path / "cltune_gains.py"
    tree = ast.parse(file.read_text(encoding="utf-8"))
    imports = [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)]
    assert imports == []
    # and it runs in a bare interpreter (no site-packages: no numpy to fall back on)
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import cltune_gains as g; "
        "c = g.Controller(); c.reset(); print(repr(c.step(0.0, 0.0, 1.0)), g.TS, "
        "'numpy' in sys.modules)"
    )
    run = subprocess.run(
        [sys.executable, "-I", "-S", "-c", code, str(tmp_path)],
        capture_output=True,
        text=True,
        check=True,
    )
    K1 = json.loads(gains_500.read_text())["state_feedback"]["K"][1]
    # first sample at rest: V = K[1] * (0 - 1), clamped to 4.2 V
    assert run.stdout.split() == [repr(max(-4.2, min(4.2, -K1))), "0.002", "False"]
    mod = _import(file, "cltune_gains_prov")
    _check_provenance(mod.PROVENANCE, gains_500, "python", "pass", "test")
    assert mod.theta_from_counts(1024) == 1024 * (2 * np.pi / 4096)
    assert mod.alpha_from_gauge_volts(1.0) == 0.0254 / TABLE1.L_link


def test_the_python_module_checks_the_range_with_the_sampled_laws_own_function(
    tmp_path, capsys, gains_500
) -> None:
    """One implementation of the sensor-fault range: the export carries the source of
    ``tuner.control.sampled_law.sample_in_range``, which the in-process law calls too."""
    assert _export(gains_500, "python", tmp_path, capsys)[0] == 0
    text = (tmp_path / "cltune_gains.py").read_text(encoding="utf-8")
    assert inspect.getsource(sampled_law.sample_in_range) in text
    mod = _import(tmp_path / "cltune_gains.py", "cltune_gains_range")
    edge = (sampled_law.THETA_MAX_RAD, sampled_law.ALPHA_MAX_RAD, -sampled_law.THETA_MAX_RAD)
    for sample in (edge, (0.0, math.nan, 0.0), (0.0, 1.6, 0.0), (700.0, 0.0, 0.0)):
        assert mod.sample_in_range(*sample) == sampled_law.sample_in_range(*sample)
    assert mod.sample_in_range(*edge) and not mod.sample_in_range(0.0, 1.6, 0.0)


# --------------------------------------------------------------------------- the same law
@pytest.fixture(scope="module")
def sequences(gains_500) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """1000 random measurement sequences (theta, alpha, theta_d, volts of Controller).

    Lengths 20-300 samples; each angle a sum of three sines (0.1-40 Hz) plus noise, with an
    amplitude from 1 mrad to 3 rad (log-uniform), so some sequences stay linear and others
    clamp; theta sometimes encoder-quantised; theta_d a random constant, stepped half-way in
    a third of the sequences."""
    rng = np.random.default_rng(20261215)
    ctl = Controller.from_file(gains_500)
    rad_per_count = 2 * np.pi / 4096
    out = []
    for _ in range(N_SEQUENCES):
        n = int(rng.integers(20, 301))
        t = np.arange(n) * ctl.period

        def signal(scale: float, t: np.ndarray = t) -> np.ndarray:
            f = rng.uniform(0.1, 40.0, 3)
            ph = rng.uniform(0, 2 * np.pi, 3)
            a = rng.normal(size=3)
            x = (a[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None])).sum(axis=0)
            return scale * x + rng.normal(0, 0.01 * scale, t.size)

        scale = 10 ** rng.uniform(-3, np.log10(3.0))
        theta = signal(scale)
        if rng.random() < 0.5:
            theta = np.round(theta / rad_per_count) * rad_per_count
        alpha = signal(0.1 * scale)
        theta_d = np.full(n, rng.uniform(-1.5, 1.5))
        if rng.random() < 1 / 3:
            theta_d[n // 2 :] = rng.uniform(-1.5, 1.5)
        out.append((theta, alpha, theta_d, ctl.run(theta, alpha, theta_d)))
    volts = np.abs(np.concatenate([s[3] for s in out]))
    clamped = np.mean(volts == ctl.v_max)
    assert 0.1 < clamped < 0.9, clamped  # both regimes, each in a tenth of the samples or more
    return out


def _max_error(got: np.ndarray, sequences: list) -> float:
    want = np.concatenate([s[3] for s in sequences])
    assert got.shape == want.shape
    return float(np.max(np.abs(got - want)))


@pytest.mark.slow
def test_the_c_header_compiles_and_steps_the_law_of_the_controller(
    tmp_path, capsys, gains_500, sequences
) -> None:
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on this machine")
    cases = [np.vstack([theta, alpha, theta_d]) for theta, alpha, theta_d, _ in sequences]
    steps, _ = _run_c_export(cc, gains_500, tmp_path, capsys, cases)
    err = _max_error(np.concatenate([volts for volts, _ in steps]), sequences)
    print(f"max |C - Controller| over {len(sequences)} sequences: {err:.3g} V")
    assert err <= TOL_V
    header = tmp_path / "cltune_gains.h"
    assert "#ifndef CLTUNE_GAINS_H" in header.read_text(encoding="utf-8")


@pytest.mark.slow
def test_the_python_module_steps_the_law_of_the_controller(
    tmp_path, capsys, gains_500, sequences
) -> None:
    assert _export(gains_500, "python", tmp_path, capsys)[0] == 0
    mod = _import(tmp_path / "cltune_gains.py", "cltune_gains_law")
    ctl = mod.Controller()  # one object for every sequence: reset() starts each
    got = []
    for theta, alpha, theta_d, _ in sequences:
        ctl.reset()
        got.extend(ctl.step(a, b, c) for a, b, c in zip(theta, alpha, theta_d, strict=True))
    err = _max_error(np.array(got), sequences)
    print(f"max |python export - Controller| over {len(sequences)} sequences: {err:.3g} V")
    assert err <= TOL_V


DRIVER_C = r"""
#include <stdio.h>
#include <stdlib.h>
#include "cltune_gains.h"
#include "cltune_gains.h"

double other_first_volts(void);

/* in.bin: int32 count, then per sequence int32 n and 3n doubles (theta, alpha, theta_d),
   then int32 m and m commands; out.bin: per step of every sequence the volts and st.fault
   (as a double), one state reset before each sequence, then cltune_clamp of each command. */
int main(int argc, char **argv)
{
    FILE *in, *out;
    int n_seq, n, i, k;
    double *buf, row[2];
    cltune_state st;
    if (argc != 3) return 2;
    in = fopen(argv[1], "rb");
    out = fopen(argv[2], "wb");
    if (in == NULL || out == NULL) return 3;
    if (fread(&n_seq, sizeof n_seq, 1, in) != 1) return 4;
    for (i = 0; i < n_seq; i++) {
        if (fread(&n, sizeof n, 1, in) != 1 || n < 1) return 4;
        buf = malloc(3 * (size_t)n * sizeof *buf);
        if (buf == NULL || fread(buf, sizeof *buf, 3 * (size_t)n, in) != 3 * (size_t)n) return 4;
        cltune_reset(&st);
        for (k = 0; k < n; k++) {
            row[0] = cltune_step(&st, buf[k], buf[n + k], buf[2 * n + k]);
            row[1] = (double)st.fault;
            if (fwrite(row, sizeof row[0], 2, out) != 2) return 5;
        }
        free(buf);
    }
    if (fread(&n, sizeof n, 1, in) != 1 || n < 0) return 4;
    for (k = 0; k < n; k++) {
        if (fread(row, sizeof row[0], 1, in) != 1) return 4;
        row[1] = cltune_clamp(row[0]);
        if (fwrite(&row[1], sizeof row[1], 1, out) != 1) return 5;
    }
    if (other_first_volts() != 0.0) return 6;
    fclose(in);
    return fclose(out) == 0 ? 0 : 5;
}
"""

OTHER_C = r"""
#include "cltune_gains.h"

double other_first_volts(void)
{
    cltune_state st;
    cltune_reset(&st);
    return cltune_step(&st, 0.0, 0.0, 0.0);
}
"""


def _run_c_export(
    cc: str, gains: Path, tmp_path: Path, capsys, cases: list[np.ndarray], commands=()
) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[float]]:
    """The C export of ``gains`` compiled (strict flags, with a second translation unit) with
    DRIVER_C and run on ``cases`` (each (3, n): theta, alpha, theta_d): per case the volts and
    the fault flag of every step, and cltune_clamp of each of ``commands``."""
    assert _export(gains, "c", tmp_path, capsys)[0] == 0
    driver = tmp_path / "driver.c"
    driver.write_text(DRIVER_C, encoding="utf-8")
    other = tmp_path / "other.c"  # a second translation unit: header-only, include guard
    other.write_text(OTHER_C, encoding="utf-8")
    exe = tmp_path / "driver"
    subprocess.run(
        [cc, *CC_FLAGS, "-I", str(tmp_path), str(driver), str(other), "-o", str(exe)],
        check=True,
        capture_output=True,
        text=True,
    )
    data = tmp_path / "in.bin"
    with data.open("wb") as fh:
        np.array([len(cases)], dtype=np.int32).tofile(fh)
        for samples in cases:
            np.array([samples.shape[1]], dtype=np.int32).tofile(fh)
            samples.astype(np.float64).tofile(fh)
        np.array([len(commands)], dtype=np.int32).tofile(fh)
        np.array(commands, dtype=np.float64).tofile(fh)
    result = tmp_path / "out.bin"
    run = subprocess.run([str(exe), str(data), str(result)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = np.fromfile(result, dtype=np.float64)
    clamped = rows[rows.size - len(commands) :].tolist()
    rows = rows[: rows.size - len(commands)].reshape(-1, 2)
    sizes = np.cumsum([0] + [c.shape[1] for c in cases])
    return [(rows[a:b, 0], rows[a:b, 1]) for a, b in itertools.pairwise(sizes)], clamped


# --------------------------------------------------------------------------- refusals
def test_a_file_the_loader_refuses_is_refused_with_its_message(tmp_path, capsys) -> None:
    v1 = json.loads(V1_FILE.read_text(encoding="utf-8"))
    v1["gains"]["a2"] = 1000.0  # breaks (40)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(v1), encoding="utf-8")
    with pytest.raises(GainsFileError, match="gains:") as refusal:
        load_gains_file(bad)
    for target in export.TARGETS:
        code, out, err = _export(bad, target, tmp_path / "out", capsys)
        assert (code, out, err) == (2, "", f"cltune export: error: {refusal.value}\n")
    assert not (tmp_path / "out").exists()


def test_an_unknown_target_lists_the_valid_ones(tmp_path, capsys) -> None:
    code, _, err = _export(V1_FILE, "fortran", tmp_path / "out", capsys)
    assert code == 2
    assert err.splitlines()[-1] == (
        "cltune export: error: argument --to: invalid choice: 'fortran' "
        "(choose from 'matlab', 'mat', 'c', 'python')"
    )
    assert not (tmp_path / "out").exists()
    with pytest.raises(GainsFileError, match="to: must be one of matlab, mat, c, python"):
        export.render("fortran", None)  # type: ignore[arg-type]


@pytest.mark.parametrize("target", export.TARGETS)
def test_an_existing_export_is_kept_unless_forced(tmp_path, capsys, target, gains_500) -> None:
    file = tmp_path / export.FILE_NAMES[target]
    file.write_text("keep me", encoding="utf-8")
    code, out, err = _export(gains_500, target, tmp_path, capsys)
    assert (code, out) == (2, "")
    assert err == f"cltune export: error: --out: {file} exists; pass --force to replace it\n"
    assert file.read_text(encoding="utf-8") == "keep me"
    assert _export(gains_500, target, tmp_path, capsys, "--force")[0] == 0
    assert _read_back(target, file)["K"] == json.loads(gains_500.read_text())["state_feedback"]["K"]


def test_an_unvalidated_file_needs_accept_unvalidated(tmp_path, capsys) -> None:
    path = write_gains_file(tmp_path / "g.json", GOOD, TABLE1)  # no validation record
    with pytest.raises(GainsFileError, match="records no validation") as refusal:
        load_gains_file(path)
    code, out, err = _export(path, "matlab", tmp_path / "out", capsys)
    assert (code, out, err) == (2, "", f"cltune export: error: {refusal.value}\n")
    assert not (tmp_path / "out").exists()
    code, out, _ = _export(path, "matlab", tmp_path / "out", capsys, "--accept-unvalidated")
    assert code == 0 and out.endswith(", NOT validated)\n")
    values = _parse_matlab((tmp_path / "out" / "cltune_gains.m").read_text(encoding="utf-8"))
    assert values["provenance.validation_verdict"].startswith("none: the file records no")
    assert values["Ts"] == 0.001  # no validation: the rig's defaults


def test_a_failed_validation_is_exported_only_when_accepted_and_says_so(tmp_path, capsys) -> None:
    failed = {**PASSED_500, "verdict": "fail", "reason": "unstable at corner 3"}
    path = tmp_path / "g.json"
    path.write_text(json.dumps(gains_document(GOOD, TABLE1, validation=failed)), encoding="utf-8")
    code, _, err = _export(path, "c", tmp_path / "out", capsys)
    assert code == 2 and "its recorded validation failed on the test" in err
    code, out, _ = _export(path, "c", tmp_path / "out", capsys, "--accept-unvalidated")
    assert code == 0 and out.endswith(", validation FAILED)\n")
    text = (tmp_path / "out" / "cltune_gains.h").read_text(encoding="utf-8")
    assert " *   validation_verdict   : fail: unstable at corner 3" in text


def test_the_checked_document_is_the_one_in_the_hashed_bytes(tmp_path, monkeypatch) -> None:
    """The file is read once: what the loader checks is what the sha256 is of (here the
    read returns other bytes than the file on disk holds)."""
    doc = json.loads(V1_FILE.read_text(encoding="utf-8"))
    path = tmp_path / "g.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    edited = copy.deepcopy(doc)
    edited["voltage_limit_V"] = 3.0
    data = json.dumps(edited).encode()
    monkeypatch.setattr(export, "read_bytes", lambda *a, **k: data)
    loaded, read = export.read_for_export(path, require_validation=False)
    assert read == data and loaded.voltage_limit_V == 3.0
    src = export.export_source(loaded, read, source=str(path))
    assert src.provenance["sha256"] == hashlib.sha256(data).hexdigest()


def test_the_provenance_keeps_an_awkward_source_path(tmp_path, capsys, gains_500) -> None:
    from scipy.io import loadmat

    folder = tmp_path / "it's a 'ä' */ folder"
    folder.mkdir(parents=True)
    path = folder / "g.json"
    path.write_bytes(gains_500.read_bytes())
    want = str(path.resolve())
    for target in export.TARGETS:
        assert _export(path, target, tmp_path / "out", capsys)[0] == 0
    out = tmp_path / "out"
    matlab = _parse_matlab((out / "cltune_gains.m").read_text(encoding="utf-8"))
    assert matlab["provenance.source"] == want
    mat = loadmat(out / "cltune_gains.mat", simplify_cells=True)["cltune_gains"]
    assert mat["provenance"]["source"] == want
    assert _import(out / "cltune_gains.py", "cltune_gains_path").PROVENANCE["source"] == want
    header = (out / "cltune_gains.h").read_text(encoding="utf-8")
    assert f" *   source               : {want.replace('*/', '* /')}" in header
    assert header.count("*/") == header.count("/*")  # no comment closed early


# --------------------------------------------------------------------------- sensor faults
COMMANDS = (math.nan, math.inf, -math.inf, 5.0, -5.0, 1.25, -0.0, 4.2)
"""Commands for the three clamps: NaN gives 0 V, the others clip to +-4.2 V."""


def _fault_cases(ctl: Controller) -> list[tuple[np.ndarray, int]]:
    """Sequences (3, n) of theta, alpha, theta_d with one bad sample (NaN, +inf, -inf or
    just out of range, in each input, at several times) and the sensor recovered after it,
    each followed by the same sequence clean; (samples, index of the bad one or -1)."""
    rng = np.random.default_rng(19)
    from tuner.control.sampled_law import ALPHA_MAX_RAD, THETA_MAX_RAD

    beyond = (THETA_MAX_RAD * (1 + 1e-12), ALPHA_MAX_RAD * (1 + 1e-12), -THETA_MAX_RAD * 1.5)
    cases = []
    n = 40
    for which in range(3):
        for bad in (math.nan, math.inf, -math.inf, beyond[which]):
            for k in (0, 1, 17, n - 1):
                t = np.arange(n) * ctl.period
                clean = np.vstack(
                    [
                        0.5 * np.sin(2 * np.pi * 3 * t) + rng.normal(0, 0.01, n),
                        0.05 * np.sin(2 * np.pi * 7 * t) + rng.normal(0, 0.002, n),
                        np.full(n, rng.uniform(-1, 1)),
                    ]
                )
                faulty = clean.copy()
                faulty[which, k] = bad
                cases += [(faulty, k), (clean, -1)]
    return cases


def test_a_bad_sensor_sample_gives_zero_volts_and_a_latched_fault_in_all_three(
    tmp_path, capsys, gains_500
) -> None:
    """Controller, the Python export and the C export: from a NaN, inf or out-of-range
    theta, alpha or theta_d on, 0.0 V exactly and the fault flag, also after the sensor
    recovers; the filters stay finite; after reset the law is the clean one again; the
    three agree to 1e-12."""
    ctl = Controller.from_file(gains_500)
    cases = _fault_cases(ctl)
    assert _export(gains_500, "python", tmp_path, capsys)[0] == 0
    mod = _import(tmp_path / "cltune_gains.py", "cltune_gains_fault")
    py = mod.Controller()
    clamped: dict[str, list[float]] = {}
    results: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"controller": [], "python": []}
    for samples, _ in cases:
        for name, law in (("controller", ctl), ("python", py)):
            law.reset()
            volts, faults = [], []
            for th, al, td in samples.T:
                volts.append(law.step(th, al, td))
                faults.append(float(law.fault))
                if law.fault:
                    assert law.v_cmd == 0.0
            results[name].append((np.array(volts), np.array(faults)))
        assert np.all(np.isfinite(ctl._law.f_theta._s)) and np.all(np.isfinite(ctl._law.f_alpha._s))
    cc = shutil.which("cc")
    if cc is not None:  # the C header, compiled as the other export tests do
        cases_3n = [samples for samples, _ in cases]
        results["c"], clamped["c"] = _run_c_export(
            cc, gains_500, tmp_path, capsys, cases_3n, COMMANDS
        )
    for i, (samples, k) in enumerate(cases):
        volts, faults = results["controller"][i]
        for name in results:
            got_v, got_f = results[name][i]
            np.testing.assert_allclose(got_v, volts, rtol=0, atol=1e-12, err_msg=name)
            assert np.array_equal(got_f, faults), name
            assert np.all(np.isfinite(got_v)), name
        if k < 0:  # after reset: the clean law of a fresh controller
            fresh = Controller.from_file(gains_500).run(*samples)
            assert np.array_equal(volts, fresh)
            assert not faults.any() and np.any(volts != 0.0)
        else:
            assert np.all(volts[k:] == 0.0) and np.all(faults[k:] == 1.0) and not faults[:k].any()
            np.testing.assert_array_equal(volts[:k], results["controller"][i + 1][0][:k])
    assert "c" in results or shutil.which("cc") is None
    # the clamps are NaN-safe: 0 V for a NaN command
    clamped["controller"] = [ctl._law.clamp(v) for v in COMMANDS]
    clamped["python"] = [mod.clamp(v) for v in COMMANDS]
    for name, got in clamped.items():
        assert got == [0.0, 4.2, -4.2, 4.2, -4.2, 1.25, -0.0, 4.2], name
