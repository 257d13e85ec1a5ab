"""The self-describing gains file (schema version 2), its JSON Schema, the migration from
version 1, and the numpy-only runtime controller (tuner.controller)."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from _cli import run_cli
from _schema import assert_gains_schema
from _shared import GOOD, PASSED_500, TABLE1, V1_FILE, write_json
from scipy import signal

from plant.errors import GainsFileError
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import gains_document, load_gains_file, write_gains_file
from tuner.control.gains_format import SCHEMA_PATH, SCHEMA_VERSION, migrate, read_format
from tuner.controller import Controller
from tuner.hardware.log import read_log

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def doc() -> dict:
    return gains_document(GOOD, TABLE1, validation=PASSED_500)


# --------------------------------------------------------------------------- the schema
def test_shipped_schema_is_a_valid_json_schema_and_docs_hold_the_same_copy() -> None:
    schema = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["properties"]["schema_version"] == {"const": SCHEMA_VERSION} == {"const": 2}
    assert (ROOT / "docs" / "gains.schema.json").read_text(
        encoding="utf-8"
    ) == SCHEMA_PATH.read_text(encoding="utf-8")


def test_written_files_match_the_schema(tmp_path, doc) -> None:
    assert_gains_schema(doc)
    assert_gains_schema(write_gains_file(tmp_path / "a.json", GOOD, TABLE1))
    assert_gains_schema(
        write_gains_file(tmp_path / "b.json", CLGains(), TABLE1, validation=PASSED_500)
    )


def test_the_schema_rejects_what_the_loader_rejects(doc) -> None:
    for path, value in (
        (("schema_version",), 1),
        (("state_feedback", "K_units"), ["V/rad"] * 4),
        (("sampling", "delay_samples"), 2),
        (("derivative_filter", "discretisation"), "zoh"),
        (("voltage_limit_V",), 30.0),
    ):
        bad = copy.deepcopy(doc)
        node = bad
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        with pytest.raises(AssertionError, match="not a version-2 gains file"):
            assert_gains_schema(bad)


def test_simulate_and_migrate_write_schema_valid_files(tmp_path, capsys) -> None:
    code, _, err = run_cli(
        [
            "simulate",
            "--duration",
            "0.5",
            "--epsilon",
            "20",
            "--c0",
            "5",
            "--out",
            str(tmp_path / "s"),
        ],
        capsys,
    )
    assert code == 0, err
    assert_gains_schema(tmp_path / "s" / "gains.json")
    code, out, err = run_cli(["migrate", str(V1_FILE), "--out", str(tmp_path / "m.json")], capsys)
    assert code == 0, err
    assert "schema version 2, from version 1" in out
    assert_gains_schema(tmp_path / "m.json")


# --------------------------------------------------------------------------- what it states
def test_the_file_states_the_loop_and_the_sensors(doc) -> None:
    assert doc["sampling"]["rate_hz"] == 500.0 and doc["sampling"]["period_s"] == 0.002
    f = doc["derivative_filter"]
    assert f["cutoff_hz"] == 40.0 and f["damping"] == 0.8
    assert f["cutoff_rad_s"] == pytest.approx(2 * math.pi * 40.0, rel=1e-15)
    # the Tustin coefficients, from scipy's bilinear transform (an independent implementation)
    wc, z = 2 * math.pi * 40.0, 0.8
    b, a = signal.bilinear([wc * wc, 0.0], [1.0, 2 * z * wc, wc * wc], fs=500.0)
    np.testing.assert_allclose(
        f["num"], np.r_[b, 0.0][:3] if b.size < 3 else b, rtol=1e-12, atol=1e-9
    )
    np.testing.assert_allclose(f["den"], a, rtol=1e-12)
    enc, gauge = doc["sensors"]["encoder"], doc["sensors"]["strain_gauge"]
    assert enc["counts_per_rev"] == 4096 and enc["rad_per_count"] == pytest.approx(
        2 * math.pi / 4096
    )
    assert gauge["V_per_inch"] == 1.0 and gauge["L_link_m"] == TABLE1.L_link
    assert gauge["rad_per_V"] == pytest.approx(0.0254 / 0.4191, rel=1e-12)  # 16.5 in link
    sf = doc["state_feedback"]
    assert sf["K"] == cl_law(GOOD, TABLE1).K.tolist()
    assert sf["units"] == ["rad", "rad", "rad/s", "rad/s"]
    assert "theta - theta_d" in sf["definition"]["theta_error"]
    assert "theta + alpha" in doc["signs"]["alpha"]


def test_a_file_without_validation_states_the_rig_defaults(tmp_path) -> None:
    doc = json.loads(write_gains_file(tmp_path / "g.json", GOOD, TABLE1).read_text())
    assert doc["sampling"]["rate_hz"] == 1000.0 and doc["derivative_filter"]["cutoff_hz"] == 50.0
    assert doc["derivative_filter"]["damping"] == 0.9 and doc["sampling"]["delay_samples"] == 0


# --------------------------------------------------------------------------- refusals
def _edit(doc: dict, dotted: str, value) -> dict:
    bad = copy.deepcopy(doc)
    *parents, last = dotted.split(".")
    node = bad
    for key in parents:
        node = node[key]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return bad


@pytest.mark.parametrize(
    ("dotted", "value", "match"),
    [
        ("sampling", KeyError, r"missing field 'sampling'"),
        (
            "sampling.period_s",
            0.001,
            r"sampling.period_s is 0.001 but 1 / sampling.rate_hz gives 0.002",
        ),
        (
            "sampling.rate_hz",
            1000.0,
            r"sampling.period_s is 0.002 but 1 / sampling.rate_hz gives 0.001",
        ),
        ("sampling.delay_samples", 2, r"sampling.delay_samples must be 0 or 1, got 2"),
        (
            "derivative_filter.num",
            [1.0, 0.0, -1.0],
            r"derivative_filter.num\[0\] is 1.0 but the Tustin",
        ),
        (
            "derivative_filter.cutoff_hz",
            300.0,
            r"derivative_filter: filter cutoff: must be below the Nyquist",
        ),
        (
            "derivative_filter.discretisation",
            "zoh",
            r"derivative_filter.discretisation must be 'tustin'",
        ),
        (
            "sensors.strain_gauge.rad_per_V",
            0.1,
            r"rad_per_V is 0.1 but 0.0254 / \(V_per_inch L_link_m\)",
        ),
        (
            "sensors.strain_gauge.L_link_m",
            0.381,
            r"L_link_m 0.381 is not nominal_parameters.L_link",
        ),
        ("sensors.encoder.counts_per_rev", 0, r"counts_per_rev must be a whole number in \[1, "),
        (
            "sensors.encoder.counts_per_rev",
            10**400,
            r"counts_per_rev must be a whole number in \[1, 2\^32\], got an integer of about 401",
        ),
        ("state_feedback.units", ["deg"] * 4, r"state_feedback.units must be \['rad'"),
        ("state_feedback.K", [1.0, 2.0], r"state_feedback.K must be 4 numbers"),
        ("signs.alpha", 5, r"signs.alpha must be a non-empty text, got 5"),
        ("signs.theta", KeyError, r"signs must be"),
        ("state_feedback.definition.alpha", "", r"definition.alpha must be a non-empty text"),
        ("sampling.hold", None, r"sampling.hold must be a non-empty text"),
        (
            "validation.loop.rate_hz",
            1000.0,
            r"validation.loop.rate_hz 1000.0 is not the file's 500.0",
        ),
    ],
)
def test_an_inconsistent_file_is_refused_naming_the_field(
    tmp_path, doc, dotted, value, match
) -> None:
    path = write_json(tmp_path / "g.json", _edit(doc, dotted, value))
    with pytest.raises(GainsFileError, match=match):
        load_gains_file(path, require_validation=False)
    with pytest.raises(GainsFileError, match=match):
        Controller.from_file(path, require_validation=False)


def test_a_k_that_is_not_the_law_of_the_gains_is_refused_by_the_full_loader(tmp_path, doc) -> None:
    K = doc["state_feedback"]["K"]
    path = write_json(tmp_path / "g.json", _edit(doc, "state_feedback.K", [K[0] * 1.01, *K[1:]]))
    with pytest.raises(GainsFileError, match="disagrees with the CL law"):
        load_gains_file(path)
    # the runtime controller recomputes K from the gains without CasADi (cl_closed_form)
    with pytest.raises(GainsFileError, match="disagrees with the CL law"):
        Controller.from_file(path, require_validation=False)
    flipped = write_json(tmp_path / "flip.json", _edit(doc, "state_feedback.K", [-k for k in K]))
    with pytest.raises(GainsFileError, match=r"state_feedback.K .* disagrees with the CL law"):
        Controller.from_file(flipped)


# --------------------------------------------------------------------------- migration
def test_a_version_1_file_reads_as_version_2_with_the_same_law() -> None:
    v1 = json.loads(V1_FILE.read_text(encoding="utf-8"))
    assert v1["schema_version"] == 1 and "sampling" not in v1
    loaded = load_gains_file(V1_FILE, require_validation=False)
    assert loaded.format.migrated_from == 1
    assert loaded.K.tolist() == v1["state_feedback"]["K"]
    assert loaded.validation == v1["validation"]
    # its validation record has no digest binding it to the gains: not validated
    assert not loaded.format.validated and "not bound" in loaded.format.unvalidated
    with pytest.raises(GainsFileError, match=r"refused: .* \(version 1\) is not bound") as e:
        load_gains_file(V1_FILE)
    assert "`cltune migrate FILE` runs the check again" in str(e.value)
    v2 = migrate(v1)
    assert_gains_schema(v2)
    assert v2["schema_version"] == 2 and v1["schema_version"] == 1  # a new dict
    assert v2["sampling"]["rate_hz"] == v1["validation"]["loop"]["rate_hz"] == 1000.0
    assert v2["derivative_filter"]["cutoff_hz"] == v1["validation"]["loop"]["filter_cutoff_hz"]
    for key in ("gains", "friction", "voltage_limit_V", "nominal_parameters", "provenance"):
        assert v2[key] == v1[key]
    # the metrics are the same numbers under the one deflection name (issue 21)
    old_name = json.dumps(v1["metrics"]).replace('"peak_alpha_deg"', '"peak_tip_deflection_deg"')
    assert v2["metrics"] == json.loads(old_name)
    assert migrate(v2) is v2


def test_migrate_keeps_an_existing_file_unless_forced(tmp_path, capsys) -> None:
    out = tmp_path / "m.json"
    out.write_text("keep me", encoding="utf-8")
    code, _, err = run_cli(["migrate", str(V1_FILE), "--out", str(out)], capsys)
    assert (
        code == 2
        and err.strip() == f"cltune migrate: error: --out: {out} exists; pass --force to replace it"
    )
    assert out.read_text(encoding="utf-8") == "keep me"
    assert run_cli(["migrate", str(V1_FILE), "--out", str(out), "--force"], capsys)[0] == 0
    assert read_format(json.loads(out.read_text())).migrated_from is None


def test_migrate_refuses_a_file_the_loader_refuses(tmp_path, capsys) -> None:
    v1 = json.loads(V1_FILE.read_text(encoding="utf-8"))
    v1["gains"]["a2"] = 1000.0  # breaks (40)
    code, _, err = run_cli(
        ["migrate", str(write_json(tmp_path / "g.json", v1)), "--out", str(tmp_path / "o.json")],
        capsys,
    )
    assert code == 2 and "gains:" in err and not (tmp_path / "o.json").exists()


# --------------------------------------------------------------------------- the controller
def _reference_law(doc: dict, theta: np.ndarray, alpha: np.ndarray, theta_d: float) -> np.ndarray:
    """The law as the file describes it, by scipy.signal.lfilter (not the code under test):
    filters at rest at the first sample, e = [alpha, theta - theta_d, alpha_dot, theta_dot]."""
    f = doc["derivative_filter"]
    b, a = np.array(f["num"]), np.array(f["den"])
    zi = signal.lfilter_zi(b, a)  # the steady state of a unit step: output b.sum()/a.sum() = 0

    def rate(u: np.ndarray) -> np.ndarray:
        return signal.lfilter(b, a, u, zi=zi * u[0])[0]

    e = np.column_stack([alpha, theta - theta_d, rate(alpha), rate(theta)])
    v = doc["voltage_limit_V"]
    return np.clip(e @ np.array(doc["state_feedback"]["K"]), -v, v)


def test_the_controller_runs_the_law_the_file_describes(tmp_path, doc) -> None:
    rng = np.random.default_rng(7)
    ctl = Controller.from_file(write_json(tmp_path / "g.json", doc))
    assert ctl.period == 0.002 and ctl.v_max == 4.2
    volts = []
    for _ in range(20):
        n = 300
        theta = np.cumsum(rng.normal(0, 0.01, n)) + rng.normal()
        alpha = rng.normal(0, rng.choice([0.01, 0.3]), n)  # quiet, and enough to saturate
        td = math.radians(rng.uniform(-60, 60))
        got = ctl.run(theta, alpha, td)
        np.testing.assert_allclose(got, _reference_law(doc, theta, alpha, td), rtol=0, atol=1e-12)
        volts.append(got)
    volts = np.abs(np.concatenate(volts))
    assert np.any(volts == 4.2) and np.any(volts < 4.2)  # both regimes exercised


def test_the_controller_steps_one_sample_at_a_time_and_resets() -> None:
    ctl = Controller.from_file(V1_FILE, require_validation=False)
    K = np.array(json.loads(V1_FILE.read_text())["state_feedback"]["K"])
    td = math.radians(50)
    # first sample: filters at rest, so V = K . [alpha, theta - td, 0, 0]
    v = ctl.step(0.01, 0.002, td)
    assert v == pytest.approx(K[0] * 0.002 + K[1] * (0.01 - td), rel=1e-14)
    assert ctl.v_cmd == pytest.approx(v)
    ctl.step(0.02, 0.0, td)
    ctl.reset()
    assert ctl.step(0.01, 0.002, td) == v
    assert ctl.theta_from_counts(1024) == pytest.approx(math.pi / 2)
    assert ctl.alpha_from_gauge_volts(1.0) == pytest.approx(0.0254 / TABLE1.L_link)


def test_the_controller_refuses_an_unvalidated_file_by_default(tmp_path) -> None:
    path = write_gains_file(tmp_path / "g.json", GOOD, TABLE1)
    with pytest.raises(GainsFileError, match="records no validation on the loop that runs"):
        Controller.from_file(path)
    assert Controller.from_file(path, require_validation=False).rate_hz == 1000.0


def test_importing_the_controller_loads_no_casadi_cvxpy_or_matplotlib(tmp_path, doc) -> None:
    """Also while it checks the binding and recomputes K (a bound version-2 file)."""
    code = (
        "import sys, tuner.controller\n"
        "c = tuner.controller.Controller.from_file(sys.argv[1])\n"
        "c.step(0.0, 0.0, 0.5)\n"
        "print(sorted(m for m in ('casadi', 'cvxpy', 'matplotlib', 'scipy') if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(write_json(tmp_path / "g.json", doc))],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------- the rig
def test_the_rig_runs_the_file_loop_and_refuses_another(tmp_path, capsys) -> None:
    path = write_gains_file(tmp_path / "g.json", GOOD, TABLE1, validation=PASSED_500)
    base = ["rig", "--backend", "sim", str(path), "--duration", "0.2"]
    code, _, err = run_cli([*base, "--out", str(tmp_path / "r1")], capsys)
    assert code in (0, 6), err  # 0.2 s is too short to settle: exit 6 is the honest verdict
    run = read_log(tmp_path / "r1" / "log.csv").header["run"]
    assert run["rate_hz"] == 500.0
    code, _, err = run_cli([*base, "--rate", "1000", "--out", str(tmp_path / "r2")], capsys)
    assert code == 2
    assert err.strip() == (
        "cltune rig: error: --rate: 1000 is not the gains file's 500, the loop its validation "
        "was on; pass --accept-unvalidated to run it on another loop"
    )
    code, _, err = run_cli([*base, "--filter-hz", "50", "--out", str(tmp_path / "r3")], capsys)
    assert code == 2 and "--filter-hz: 50 is not the gains file's 40" in err
    code, _, err = run_cli(
        [*base, "--output-delay-samples", "1", "--out", str(tmp_path / "r5")], capsys
    )
    assert (code, err.strip()) == (
        2,
        "cltune rig: error: --output-delay-samples: 1 is not the gains file's "
        "sampling.delay_samples 0, the loop its validation was on (the file records no delay "
        "margin); pass --accept-unvalidated to run it on another loop",
    )
    assert not (tmp_path / "r3").exists() and not (tmp_path / "r5").exists()
    code, _, err = run_cli(
        [*base, "--rate", "1000", "--accept-unvalidated", "--out", str(tmp_path / "r4")], capsys
    )
    assert code in (0, 6), err
    assert read_log(tmp_path / "r4" / "log.csv").header["run"]["rate_hz"] == 1000.0


def test_a_reworded_sentence_is_still_the_same_version(tmp_path, doc) -> None:
    """The sentences for people may be reworded within version 2 (their meaning is the
    version's); the fixed names may not."""
    edited = _edit(doc, "signs.alpha", "positive in the direction of positive theta")
    edited = _edit(edited, "derivative_filter.realisation", "TDF-II")
    assert_gains_schema(edited)
    assert (
        load_gains_file(write_json(tmp_path / "g.json", edited)).K.tolist()
        == doc["state_feedback"]["K"]
    )


def test_the_old_deflection_name_is_migrated_in_the_metrics_block() -> None:
    """Issue 21: one name per quantity. A file's metrics block with the old
    ``peak_alpha_deg`` (version 1, or version 2 written before the rename) reads back with
    ``peak_tip_deflection_deg``; the validation's binding is untouched (metrics are not
    bound)."""
    import json
    from pathlib import Path

    from tuner.control.gains_file import validate_gains_document
    from tuner.control.gains_format import migrate

    path = Path(__file__).parent / "data" / "gains_v1_default_tune.json"
    doc = json.loads(path.read_text())
    assert "peak_alpha_deg" in json.dumps(doc["metrics"])
    for version in (doc, {**migrate(doc), "metrics": doc["metrics"]}):
        loaded = validate_gains_document(version, where="old.json")
        text = json.dumps(loaded.document["metrics"])
        assert '"peak_alpha_deg"' not in text and '"peak_tip_deflection_deg"' in text
        holdout = loaded.document["metrics"]["robust"]["holdout"]["worst"]
        old = doc["metrics"]["robust"]["holdout"]["worst"]
        assert holdout["peak_tip_deflection_deg"] == old["peak_alpha_deg"]
    v2 = migrate(doc)
    assert migrate(v2) is v2  # nothing left to rename: the same document
