"""Tests of the versioned gains file (tuner/control/gains_file.py, docs/design.md section 5).

Round trip, the strict-JSON layout of docs/design.md, every refusal of the loader (each naming the
field), atomic writes (a failed write never clobbers a good file nor leaves a temp file), and K
against the closed form of eq. (23) derived by hand for the design model (28)-(34).
"""

from __future__ import annotations

import json
import math
import os
import stat
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _reference import BETA, D_EQ, J_HUB, J_LINK, K_ST
from _shared import TABLE1, write_json

import plant._io
from plant.errors import ConfigError, GainsFileError
from plant.parameters import PARAM_NAMES, FlexibleLinkParams
from tuner.control.cl_gains import PAPER_GAINS, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import (
    SCHEMA_VERSION,
    gains_document,
    load_gains_file,
    provenance,
    write_gains_file,
)

TOP_LEVEL_KEYS = {
    "schema_version",
    "controller",
    "gains",
    "friction",
    "voltage_limit_V",
    "state_feedback",
    "sampling",
    "derivative_filter",
    "sensors",
    "signs",
    "nominal_parameters",
    "metrics",
    "provenance",
}
REQUIRED_KEYS = sorted(TOP_LEVEL_KEYS - {"metrics", "provenance"})


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-strict JSON constant {name}")


def _strict_load(path: Path) -> dict[str, Any]:
    """json.load that refuses NaN / Infinity (they are not JSON)."""
    return json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_constant)


@pytest.fixture
def good_file(tmp_path: Path) -> Path:
    return write_gains_file(tmp_path / "gains.json", PAPER_GAINS, TABLE1)


@pytest.fixture
def good_doc(good_file: Path) -> dict[str, Any]:
    return _strict_load(good_file)


# --------------------------------------------------------------------------- round trip
def test_round_trip_paper_gains(good_file: Path) -> None:
    loaded = load_gains_file(good_file, require_validation=False)
    assert loaded.gains == PAPER_GAINS
    assert loaded.params == TABLE1
    assert loaded.friction == "compensate"
    assert loaded.voltage_limit_V == 4.2
    np.testing.assert_array_equal(loaded.K, cl_law(PAPER_GAINS, TABLE1, "compensate").K)
    np.testing.assert_array_equal(loaded.document["state_feedback"]["K"], loaded.K)


def test_round_trip_non_default_everything(tmp_path: Path) -> None:
    gains = CLGains(a1=120.5, a2=-90.25, a3=100.0, epsilon=25.125, c0=0.55)
    params = FlexibleLinkParams(K_st=1.3, B_eq=0.015, L_link=0.381, J_hub=2.3e-3)
    path = write_gains_file(
        tmp_path / "sub" / "tuned.json",  # the folder is created
        gains,
        params,
        friction="keep",
        voltage_limit_V=6.0,
        metrics={"nominal": {"settling_time_s": math.inf, "iae": 0.5}, "robust": {}},
        prov=provenance(config={"note": "test"}, seed=7, solver_status="Solve_Succeeded"),
    )
    loaded = load_gains_file(path, require_validation=False)
    assert loaded.gains == gains
    assert loaded.params == params
    assert loaded.friction == "keep"
    assert loaded.voltage_limit_V == 6.0
    np.testing.assert_array_equal(loaded.K, cl_law(gains, params, "keep").K)
    # keep and compensate differ only in the theta_dot gain, by D_eq / beta
    K_comp = cl_law(gains, params, "compensate").K
    np.testing.assert_allclose(K_comp - loaded.K, [0, 0, 0, params.D_eq / params.beta], atol=1e-12)
    doc = loaded.document
    assert doc["metrics"]["nominal"]["settling_time_s"] == "inf"
    assert doc["provenance"]["seed"] == 7
    assert doc["provenance"]["solver_status"] == "Solve_Succeeded"
    assert doc["provenance"]["config"] == {"note": "test"}


def test_file_is_strict_json_with_the_design_keys(good_file: Path) -> None:
    doc = _strict_load(good_file)
    assert set(doc) == TOP_LEVEL_KEYS
    assert doc["schema_version"] == 2 == SCHEMA_VERSION
    assert doc["controller"] == "controlled_lagrangian"
    assert doc["gains"] == {"a1": 108.0, "a2": -100.0, "a3": 101.0, "epsilon": 30.0, "c0": 0.2}
    assert doc["friction"] == "compensate"
    assert doc["voltage_limit_V"] == 4.2
    sf = doc["state_feedback"]
    assert set(sf) == {"order", "definition", "units", "K", "K_units", "law"}
    assert sf["units"] == ["rad", "rad", "rad/s", "rad/s"]
    assert sf["K_units"] == ["V/rad", "V/rad", "V s/rad", "V s/rad"]
    assert sf["order"] == ["alpha", "theta_error", "alpha_dot", "theta_dot"]
    assert sf["law"] == "V = clip(K . e, -voltage_limit_V, voltage_limit_V)"
    assert len(sf["K"]) == 4 and all(isinstance(k, float) for k in sf["K"])
    assert set(doc["nominal_parameters"]) == set(PARAM_NAMES)
    assert doc["nominal_parameters"]["L_link"] == pytest.approx(16.5 * 0.0254, rel=1e-15)
    assert doc["metrics"] == {"nominal": {}, "robust": {}}
    assert set(doc["provenance"]) == {
        "cltune_version",
        "git_commit",
        "config",
        "seed",
        "solver_status",
        "created",
    }


def test_non_finite_metrics_are_written_as_strings(tmp_path: Path) -> None:
    path = write_gains_file(
        tmp_path / "g.json",
        PAPER_GAINS,
        TABLE1,
        metrics={"nominal": {"a": math.inf, "b": -math.inf, "c": math.nan}, "robust": {}},
    )
    doc = _strict_load(path)  # would raise on NaN / Infinity
    assert doc["metrics"]["nominal"] == {"a": "inf", "b": "-inf", "c": "nan"}


# --------------------------------------------------------------------------- K closed form
# Table 1 of the paper from tests/_reference.py (not taken from FlexibleLinkParams) ...


def _closed_form_K(a1, a2, a3, eps, c0, friction: str) -> np.ndarray:
    """Eq. (23) for the design model, by hand.

    With M = [[J_l, J_l], [J_l, J_l + J_hub]], M_hat^{-1} = [[a1, a2], [a2, a3]], W = [0, beta]:
    M M_hat^{-1} W_hat = W (since W_hat = M_hat M^{-1} W), so the damping term is u_hat itself;
    the second row of M M_hat^{-1} is (m21, m22) with m22 - m21 r = J_hub d / s, giving
        K_theta     = -eps J_hub d / (beta s)
        K_alpha     = -(m21 K_st / (s J_l) - eps J_hub d r / s) / beta
        K_alpha_dot = c0 c (a2 + a3),    c = beta / (J_hub d)
        K_theta_dot = -c0 c s (+ D_eq / beta when the law cancels the friction)
    with d = a1 a3 - a2^2, s = a1 + a2, r = (a2 + a3) / s, m21 = J_l a1 + (J_l + J_hub) a2.
    """
    beta, D_eq, J_l = BETA, D_EQ, J_LINK
    d = a1 * a3 - a2**2
    s = a1 + a2
    r = (a2 + a3) / s
    c = beta / (J_HUB * d)
    m21 = J_l * a1 + (J_l + J_HUB) * a2
    K_theta = -eps * J_HUB * d / (beta * s)
    K_alpha = -(m21 * K_ST / (s * J_l) - eps * J_HUB * d * r / s) / beta
    K_alpha_dot = c0 * c * (a2 + a3)
    K_theta_dot = -c0 * c * s + (D_eq / beta if friction == "compensate" else 0.0)
    return np.array([K_alpha, K_theta, K_alpha_dot, K_theta_dot])


OTHER = CLGains(a1=60.0, a2=-20.0, a3=45.0, epsilon=12.0, c0=1.5)


@pytest.mark.parametrize(
    ("gains", "by_hand", "friction"),
    [
        (PAPER_GAINS, (108.0, -100.0, 101.0, 30.0, 0.2), "compensate"),
        (PAPER_GAINS, (108.0, -100.0, 101.0, 30.0, 0.2), "keep"),
        (OTHER, (60.0, -20.0, 45.0, 12.0, 1.5), "compensate"),
    ],
    ids=["paper-compensate", "paper-keep", "other-compensate"],
)
def test_K_in_the_file_matches_the_closed_form(tmp_path: Path, gains, by_hand, friction) -> None:
    path = write_gains_file(tmp_path / "g.json", gains, TABLE1, friction=friction)
    K_file = np.array(_strict_load(path)["state_feedback"]["K"])
    K_hand = _closed_form_K(*by_hand, friction)
    np.testing.assert_allclose(K_file, K_hand, rtol=1e-12)
    np.testing.assert_allclose(
        load_gains_file(path, require_validation=False).K, K_hand, rtol=1e-12
    )


# --------------------------------------------------------------------------- refusals
def _edited(tmp_path: Path, doc: dict[str, Any], **changes: Any) -> Path:
    new = json.loads(json.dumps(doc))
    new.update(changes)
    return write_json(tmp_path / "edited.json", new)


def _refused(path: Path, match: str) -> None:
    """The loader refuses ``path`` (without asking for a validation) with ``match``."""
    with pytest.raises(GainsFileError, match=match):
        load_gains_file(path, require_validation=False)


@pytest.mark.parametrize("version", [0, 3, "2", "1", None, 1.5, True])
def test_unknown_schema_version_is_refused(tmp_path, good_doc, version) -> None:
    _refused(_edited(tmp_path, good_doc, schema_version=version), r"schema_version .* is not known")


@pytest.mark.parametrize("controller", ["pfl", "lqr", "", None])
def test_wrong_controller_is_refused(tmp_path, good_doc, controller) -> None:
    path = _edited(tmp_path, good_doc, controller=controller)
    _refused(path, r"controller must be 'controlled_lagrangian'")


@pytest.mark.parametrize(
    ("changes", "rule"),
    [
        ({"a2": -200.0}, r"a1 \+ a2 > 0"),
        ({"a2": -200.0}, r"a1\*a3 - a2\^2 > 0"),
        ({"a3": 50.0}, r"a1\*a3 - a2\^2 > 0"),
        ({"a1": -1.0}, r"a1 > 0"),
        ({"epsilon": 0.0}, r"epsilon > 0"),
        ({"c0": -0.2}, r"c0 > 0"),
    ],
)
def test_gains_breaking_40_are_refused(tmp_path, good_doc, changes, rule) -> None:
    path = _edited(tmp_path, good_doc, gains={**good_doc["gains"], **changes})
    with pytest.raises(GainsFileError, match=r"gains: .*" + rule):
        load_gains_file(path, require_validation=False)


@pytest.mark.parametrize(
    "gains",
    [
        {"a1": 108.0, "a2": -100.0, "a3": 101.0, "epsilon": 30.0},
        {"a1": 108.0, "a2": -100.0, "a3": 101.0, "epsilon": 30.0, "c0": 0.2, "a4": 1.0},
        [108.0, -100.0, 101.0, 30.0, 0.2],
    ],
    ids=["missing-c0", "extra-a4", "list"],
)
def test_gains_with_wrong_keys_are_refused(tmp_path, good_doc, gains) -> None:
    path = _edited(tmp_path, good_doc, gains=gains)
    _refused(path, r"gains must have exactly the keys")


@pytest.mark.parametrize("value", ["108", None, True])
def test_non_numeric_gain_is_refused(tmp_path, good_doc, value) -> None:
    path = _edited(tmp_path, good_doc, gains={**good_doc["gains"], "a1": value})
    _refused(path, r"gains\.a1: expected a real number")


@pytest.mark.parametrize("key", REQUIRED_KEYS)
def test_missing_field_is_refused(tmp_path, good_doc, key) -> None:
    doc = dict(good_doc)
    del doc[key]
    path = write_json(tmp_path / "missing.json", doc)
    _refused(path, rf"missing field '{key}'")


# JSON round-trips floats exactly, so a 0.5 % edit of any entry is an edit, not rounding.
@pytest.mark.parametrize(
    ("index", "factor"), [(0, 1.01), (1, 1.01), (2, 1.01), (3, 1.01), (2, 1.005)]
)
def test_edited_K_is_refused(tmp_path, good_doc, index, factor) -> None:
    sf = json.loads(json.dumps(good_doc["state_feedback"]))
    sf["K"][index] *= factor
    path = _edited(tmp_path, good_doc, state_feedback=sf)
    _refused(path, r"state_feedback\.K .* disagrees with the CL law")


@pytest.mark.parametrize(
    ("field", "key", "value"),
    [("gains", "epsilon", 31.0), ("nominal_parameters", "K_st", 1.3), ("friction", None, "keep")],
    ids=["gains", "parameters", "friction"],
)
def test_an_edit_without_K_is_refused(tmp_path, good_doc, field, key, value) -> None:
    new = value if key is None else {**good_doc[field], key: value}
    _refused(_edited(tmp_path, good_doc, **{field: new}), r"state_feedback\.K .* disagrees")


@pytest.mark.parametrize("K", [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0, 5.0], "abc", None])
def test_malformed_K_is_refused(tmp_path, good_doc, K) -> None:
    sf = {**good_doc["state_feedback"], "K": K}
    path = _edited(tmp_path, good_doc, state_feedback=sf)
    _refused(path, r"state_feedback\.K must be 4")


def test_wrong_state_order_is_refused(tmp_path, good_doc) -> None:
    sf = {**good_doc["state_feedback"], "order": ["theta_error", "alpha", "theta_dot", "alpha_dot"]}
    path = _edited(tmp_path, good_doc, state_feedback=sf)
    _refused(path, r"state_feedback\.order must be")


@pytest.mark.parametrize("friction", ["none", "Compensate", "", None, 0])
def test_unknown_friction_is_refused(tmp_path, good_doc, friction) -> None:
    path = _edited(tmp_path, good_doc, friction=friction)
    _refused(path, r"friction must be one of compensate, keep")


@pytest.mark.parametrize(
    "vlim", [0, 0.0, -4.2, math.nan, math.inf, 24.000001, 1e300, 10**400], ids=repr
)
def test_bad_voltage_limit_is_refused(tmp_path, good_doc, vlim) -> None:
    # NaN / Infinity are not strict JSON, but Python's json module reads them: refuse them too.
    # Above 24 V (plant.parameters.VOLTAGE_LIMIT_MAX_V) no SRV02 amplifier goes.
    path = _edited(tmp_path, good_doc, voltage_limit_V=vlim)
    _refused(path, r"voltage_limit_V: must be finite and in \(0, 24\]")


@pytest.mark.parametrize("vlim", ["4.2", True, None, [4.2]])
def test_non_numeric_voltage_limit_is_refused(tmp_path, good_doc, vlim) -> None:
    path = _edited(tmp_path, good_doc, voltage_limit_V=vlim)
    _refused(path, r"voltage_limit_V: expected a real number")


def test_voltage_limit_at_the_bound_loads(tmp_path, good_doc) -> None:
    path = _edited(tmp_path, good_doc, voltage_limit_V=24)
    assert load_gains_file(path, require_validation=False).voltage_limit_V == 24.0


@pytest.mark.parametrize(
    "text", ["", "{", '{"schema_version": 1,}', "not json", '{"a": 1} trailing']
)
def test_malformed_json_is_refused(tmp_path, text) -> None:
    path = tmp_path / "bad.json"
    path.write_text(text, encoding="utf-8")
    _refused(path, r"bad\.json: not valid JSON")


@pytest.mark.parametrize("doc", [[], 1, "gains", None])
def test_non_object_top_level_is_refused(tmp_path, doc) -> None:
    path = write_json(tmp_path / "list.json", doc)
    _refused(path, r"expected a JSON object at the top level")


def test_missing_file_is_refused(tmp_path) -> None:
    path = tmp_path / "nope" / "gains.json"
    with pytest.raises(GainsFileError, match=r"gains file not found") as info:
        load_gains_file(path, require_validation=False)
    assert str(path) in str(info.value)


def test_unreadable_path_is_refused(tmp_path) -> None:
    # A folder where the file should be: an OSError other than "not found".
    (tmp_path / "gains.json").mkdir()
    with pytest.raises(GainsFileError, match=r"cannot read gains file"):
        load_gains_file(tmp_path / "gains.json", require_validation=False)


def test_non_utf8_file_is_refused(tmp_path) -> None:
    path = tmp_path / "gains.json"
    path.write_bytes(b"\xff\xfe{\x00}")
    _refused(path, r"gains\.json")


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("K_foo", 1.0, r"nominal_parameters: unknown parameter\(s\) K_foo"),
        ("m_link", -0.065, "m_link: "),
        ("eta_m", 1.5, "eta_m: "),
        ("R_m", "2.6", "R_m: "),
    ],
)
def test_bad_parameter_name_or_value_is_refused(tmp_path, good_doc, name, value, match) -> None:
    nominal = {**good_doc["nominal_parameters"], name: value}
    _refused(_edited(tmp_path, good_doc, nominal_parameters=nominal), match)


def test_errors_name_the_file(tmp_path, good_doc) -> None:
    path = _edited(tmp_path, good_doc, friction="none")
    with pytest.raises(GainsFileError) as info:
        load_gains_file(path, require_validation=False)
    assert str(info.value).startswith(str(path))
    assert isinstance(info.value, ConfigError) and isinstance(info.value, ValueError)


# --------------------------------------------------------------------------- atomicity
def _only_file(folder: Path, name: str) -> None:
    assert sorted(p.name for p in folder.iterdir()) == [name], "a temp file was left behind"


def test_failed_rename_leaves_existing_file_untouched(tmp_path, good_file, monkeypatch) -> None:
    before = good_file.read_bytes()

    def boom(src, dst):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(plant._io.os, "replace", boom)
    other = CLGains(a1=120.0, a2=-90.0, a3=100.0, epsilon=10.0, c0=0.5)
    with pytest.raises(OSError, match="simulated"):
        write_gains_file(good_file, other, TABLE1)
    assert good_file.read_bytes() == before
    _only_file(tmp_path, "gains.json")
    monkeypatch.undo()
    assert load_gains_file(good_file, require_validation=False).gains == PAPER_GAINS


def test_failure_while_writing_leaves_existing_file_untouched(
    tmp_path, good_file, monkeypatch
) -> None:
    before = good_file.read_bytes()

    def boom(fd):
        raise KeyboardInterrupt  # even a Ctrl-C mid-write must not leave a temp file

    monkeypatch.setattr(plant._io.os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        write_gains_file(good_file, PAPER_GAINS.replace(epsilon=20.0), TABLE1)
    assert good_file.read_bytes() == before
    _only_file(tmp_path, "gains.json")


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"voltage_limit_V": 0.0}, GainsFileError, r"voltage_limit_V"),
        ({"voltage_limit_V": math.nan}, GainsFileError, r"voltage_limit_V"),
        ({"voltage_limit_V": -4.2}, GainsFileError, r"voltage_limit_V"),
        ({"friction": "none"}, ConfigError, r"friction"),
    ],
)
def test_invalid_document_is_not_written(tmp_path, good_file, kwargs, exc, match) -> None:
    before = good_file.read_bytes()
    with pytest.raises(exc, match=match):
        write_gains_file(good_file, PAPER_GAINS, TABLE1, **kwargs)
    assert good_file.read_bytes() == before
    _only_file(tmp_path, "gains.json")
    fresh = tmp_path / "fresh" / "gains.json"
    with pytest.raises(exc, match=match):
        write_gains_file(fresh, PAPER_GAINS, TABLE1, **kwargs)
    assert not fresh.exists()


def test_gains_document_is_what_is_written(tmp_path) -> None:
    prov = provenance(seed=3)
    doc = gains_document(PAPER_GAINS, TABLE1, prov=prov)
    path = write_gains_file(tmp_path / "g.json", PAPER_GAINS, TABLE1, prov=prov)
    assert _strict_load(path) == json.loads(json.dumps(doc))


def test_written_file_has_the_usual_permissions(tmp_path) -> None:
    umask = os.umask(0)
    os.umask(umask)
    expected = 0o666 & ~umask
    if expected == 0o600:
        pytest.skip("umask makes 0600 the expected mode; the check cannot tell")
    path = write_gains_file(tmp_path / "g.json", PAPER_GAINS, TABLE1)
    assert stat.S_IMODE(path.stat().st_mode) == expected


# --------------------------------------------------------------------------- validation
def _write(tmp_path, validation):
    from tuner.control.cl_gains import PAPER_GAINS

    path = tmp_path / "g.json"
    write_gains_file(path, PAPER_GAINS, TABLE1, validation=validation)
    return path


def test_loader_refuses_a_file_without_validation(tmp_path) -> None:
    path = _write(tmp_path, None)
    with pytest.raises(GainsFileError, match=r"refused: the file records no validation"):
        load_gains_file(path)
    assert load_gains_file(path, require_validation=False).validation is None


def test_loader_refuses_a_failed_validation_and_says_why(tmp_path) -> None:
    rec = {"verdict": "fail", "model": "sampled 3-mode loop", "reason": "unstable: tip"}
    path = _write(tmp_path, rec)
    with pytest.raises(GainsFileError, match=r"validation failed on the sampled 3-mode loop"):
        load_gains_file(path)
    bad = _write(tmp_path, {"verdict": "maybe"})
    with pytest.raises(GainsFileError, match=r"validation.verdict must be 'pass' or 'fail'"):
        load_gains_file(bad)


def test_loader_accepts_a_passed_validation(tmp_path) -> None:
    path = _write(tmp_path, {"verdict": "pass", "model": "m"})
    assert load_gains_file(path).validation["verdict"] == "pass"
