"""The validation record is bound to what it validated (validation.bound, docs/design.md
section 5): an edited gain, K, clamp or loop is refused by Controller.from_file, the loader,
export and rig, naming the field; a record without a binding (version 1, an older cltune)
does not validate; migrate runs the check again and binds it."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from pathlib import Path

import pytest
from _cli import run_cli
from _schema import assert_gains_schema
from _shared import GOOD, PASSED_500, TABLE1, V1_FILE, write_json

from plant.errors import GainsFileError
from plant.parameters import FlexibleLinkParams
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import gains_document, load_gains_file
from tuner.control.gains_format import bind_validation, canonical_json, read_format
from tuner.controller import Controller

PASSED = {**PASSED_500, "scenarios": {"holdout": 8, "corners": 4}}
REFUSED = "refused: edited after validation: {}; re-validate it"


@pytest.fixture
def doc() -> dict:
    return gains_document(GOOD, TABLE1, validation=PASSED)


def _with_law(doc: dict, gains: CLGains, params: FlexibleLinkParams) -> dict:
    """``doc`` with other gains or parameters and the K of their law (a consistent edit)."""
    new = copy.deepcopy(doc)
    new["gains"] = gains.to_dict()
    new["nominal_parameters"] = params.to_dict()
    new["state_feedback"]["K"] = cl_law(gains, params).K.tolist()
    return new


def _refused(path: Path, fields: str) -> None:
    """Controller.from_file and load_gains_file refuse ``path`` naming ``fields``; both load
    it as unvalidated with require_validation=False."""
    want = REFUSED.format(fields)
    for load in (Controller.from_file, load_gains_file):
        with pytest.raises(GainsFileError) as refusal:
            load(path)
        assert want in str(refusal.value) and "--accept-unvalidated" in str(refusal.value)
        assert "\n" not in str(refusal.value)
    assert not load_gains_file(path, require_validation=False).format.validated
    assert Controller.from_file(path, require_validation=False).format.unvalidated


def test_a_written_validation_is_bound_to_the_file(doc, tmp_path) -> None:
    bound = doc["validation"]["bound"]
    assert set(bound) == {"sha256", "fields"} and len(bound["sha256"]) == 64
    assert {"voltage_limit_V", "state_feedback.K", "gains.a1", "sampling.delay_samples"} <= set(
        bound["fields"]
    )
    assert_gains_schema(doc)
    fmt = Controller.from_file(write_json(tmp_path / "g.json", doc)).format
    assert fmt.validated and fmt.unvalidated == ""
    # the bytes may change (indentation, key order, 4 written as 4.0): the definition is the same
    shuffled = dict(reversed(list(doc.items())))
    shuffled["sampling"] = {**doc["sampling"], "delay_samples": 0.0}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(shuffled), encoding="utf-8")
    assert read_format(json.loads(path.read_text()), require_validation=True).validated


@pytest.mark.parametrize(
    ("edit", "fields"),
    [
        (lambda d: d.update(voltage_limit_V=8.0), "voltage_limit_V"),
        (
            lambda d: d["validation"].update(verdict="pass", scenarios={"holdout": 1}),
            "validation.scenarios",
        ),
        (lambda d: d["validation"]["bound"].update(sha256="0" * 64), "validation.bound"),
    ],
)
def test_an_edit_after_validation_is_refused_naming_the_field(doc, tmp_path, edit, fields) -> None:
    edit(doc)
    _refused(write_json(tmp_path / "g.json", doc), fields)


def test_other_gains_with_a_consistent_K_and_the_old_record_are_refused(doc, tmp_path) -> None:
    """The paper's gains with their own K beside a record of other gains (K recomputed, so
    the K check alone passes), and a consistent edit of a nominal parameter."""
    paper = _with_law(doc, CLGains(), TABLE1)
    fields = sorted(
        [f"gains.{k}" for k, v in CLGains().to_dict().items() if v != GOOD.to_dict()[k]]
        + ["state_feedback.K"]
    )
    _refused(write_json(tmp_path / "paper.json", paper), ", ".join(fields))
    heavier = FlexibleLinkParams(**{**TABLE1.to_dict(), "J_hub": TABLE1.J_hub * 1.2})
    _refused(
        write_json(tmp_path / "p.json", _with_law(doc, GOOD, heavier)),
        "nominal_parameters.J_hub, state_feedback.K",
    )


def test_export_and_rig_refuse_an_edited_clamp(doc, tmp_path, capsys) -> None:
    doc["voltage_limit_V"] = 8.0
    path = write_json(tmp_path / "g.json", doc)
    for argv in (
        ["export", str(path), "--to", "c", "--out", str(tmp_path / "x")],
        ["rig", "--backend", "sim", str(path), "--out", str(tmp_path / "r")],
    ):
        code, out, err = run_cli(argv, capsys)
        assert (code, out) == (2, ""), err
        assert err.count("\n") == 1 and REFUSED.format("voltage_limit_V") in err
    assert not (tmp_path / "x").exists() and not (tmp_path / "r").exists()
    code, out, _ = run_cli(
        [
            "export",
            str(path),
            "--to",
            "python",
            "--out",
            str(tmp_path / "x"),
            "--accept-unvalidated",
        ],
        capsys,
    )
    assert code == 0 and out.endswith(", NOT validated)\n")
    text = (tmp_path / "x" / "cltune_gains.py").read_text(encoding="utf-8")
    assert "none: edited after validation: voltage_limit_V (exported unvalidated)" in text


def test_a_record_without_a_binding_does_not_validate(doc, tmp_path) -> None:
    """A version-2 file of an older cltune (no validation.bound) and a version-1 file."""
    del doc["validation"]["bound"]
    path = write_json(tmp_path / "g.json", doc)
    with pytest.raises(GainsFileError, match="refused: its validation record is not bound") as e:
        Controller.from_file(path)
    assert "cltune simulate FILE" in str(e.value)
    assert (
        Controller.from_file(path, require_validation=False).K.tolist()
        == (doc["state_feedback"]["K"])
    )
    with pytest.raises(GainsFileError, match="not bound"):
        load_gains_file(V1_FILE)
    # binding it again makes it validated
    assert Controller.from_file(
        write_json(tmp_path / "b.json", bind_validation(doc))
    ).format.validated


def test_the_canonical_text_is_the_documented_one() -> None:
    text = canonical_json({"b": 1, "a": [2, 0.1, True, None, "é"], "c": {"z": 1e-300}})
    assert text == '{"a":[2.0,0.1,true,null,"\\u00e9"],"b":1.0,"c":{"z":1e-300}}'
    assert canonical_json(4) == canonical_json(4.0) == "4.0"
    assert hashlib.sha256(text.encode("ascii")).hexdigest()


def test_migrate_runs_the_check_again_and_binds_it(tmp_path, capsys) -> None:
    out = tmp_path / "m.json"
    code, stdout, err = run_cli(["migrate", str(V1_FILE), "--out", str(out)], capsys)
    assert code == 0, err
    assert "stability check run again on sampled 3-mode loop" in stdout and ": pass)" in stdout
    loaded = load_gains_file(out)  # validated: the new record is bound
    v1 = json.loads(V1_FILE.read_text(encoding="utf-8"))
    assert loaded.format.validated and loaded.validation["verdict"] == "pass"
    assert loaded.validation["loop"] == v1["validation"]["loop"]
    assert loaded.validation["scenarios"] == v1["validation"]["scenarios"]
    assert loaded.K.tolist() == v1["state_feedback"]["K"]
    assert set(loaded.validation["box"]) >= {"K_st", "J_hub", "modal_damping"}  # what it drew from
    assert_gains_schema(out)


def test_the_box_and_spec_a_tune_checked_on_are_bound(study_config, tmp_path) -> None:
    """The tune's validation record holds the box its hold-out set and corners came from
    (the provenance's box) and the spec it was checked to, so widening or narrowing either
    after validation is refused."""
    from _configs import TINY_WEIGHTED

    from tuner.tuning.shipping import ship_gains

    cfg = dataclasses.replace(study_config(TINY_WEIGHTED), objective="spec")
    record = {**PASSED, "loop": cfg.loop.to_dict()}
    assert ship_gains(
        tmp_path,
        cfg,
        GOOD,
        friction="compensate",
        metrics={"nominal": {}, "robust": {}},
        solver_status="test",
        validation=record,
        keep_existing=(False, ""),
        progress=lambda _: None,
    )
    path = tmp_path / "gains.json"
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert doc["validation"]["box"] == doc["provenance"]["config"]["box"] == cfg.box.to_spec()
    assert "validation.box" in doc["validation"]["bound"]["fields"]
    assert load_gains_file(path).format.validated
    assert_gains_schema(doc)
    assert doc["validation"]["spec"] == cfg.specification.to_dict()
    assert "validation.spec" in doc["validation"]["bound"]["fields"]
    loose = json.loads(json.dumps(doc))
    loose["validation"]["spec"]["delay_margin_s_min"] = 0.0
    _refused(write_json(tmp_path / "loose.json", loose), "validation.spec")
    doc["validation"]["box"]["K_st"]["min"] = 0.5 * doc["validation"]["box"]["K_st"]["min"]
    _refused(write_json(tmp_path / "wider.json", doc), "validation.box")
    del doc["validation"]["box"]
    _refused(write_json(tmp_path / "nobox.json", doc), "validation.box")


def test_a_gains_json_edited_after_validation_is_not_kept_over_a_new_result(doc, tmp_path) -> None:
    """The tune keeps an existing gains.json only if it is validated as the rig sees it: one
    whose clamp was edited after validation is replaced (a note says why)."""
    from tuner.tuning.shipping import existing_gains

    notes: list[str] = []
    assert (
        existing_gains(write_json(tmp_path / "g.json", doc), notes.append) is not None and not notes
    )
    doc["voltage_limit_V"] = 3.0
    assert existing_gains(write_json(tmp_path / "g.json", doc), notes.append) is None
    assert notes == [
        "tune: existing g.json is not validated (edited after validation: voltage_limit_V) "
        "and will be replaced"
    ]


def test_the_simulated_rig_runs_the_validated_output_delay(tmp_path, capsys) -> None:
    """A file validated with delay_samples 1: the simulated rig delays its output one period
    by default, and --output-delay-samples 0 (another loop) is refused unless accepted."""
    from tuner.control.gains_file import write_gains_file
    from tuner.hardware.log import read_log

    loop = {**PASSED["loop"], "delay_samples": 1}
    path = write_gains_file(tmp_path / "g.json", GOOD, TABLE1, validation={**PASSED, "loop": loop})
    base = ["rig", "--backend", "sim", str(path), "--duration", "0.2"]
    code, _, err = run_cli([*base, "--out", str(tmp_path / "r1")], capsys)
    assert code in (0, 6), err  # 0.2 s is too short to settle: exit 6 is the honest verdict
    assert read_log(tmp_path / "r1" / "log.csv").header["rig"]["output_delay_s"] == 1 / 500.0
    code, _, err = run_cli(
        [*base, "--output-delay-samples", "0", "--out", str(tmp_path / "r2")], capsys
    )
    assert (
        code == 2
        and "--output-delay-samples: 0 is not the gains file's sampling.delay_samples 1" in err
    )
    assert not (tmp_path / "r2").exists()
