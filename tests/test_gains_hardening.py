"""Gains files that would drive the motor wrong, and the inputs that broke the parser (issue 10,
sections 2 and 5).

Every number of a gains file must be finite and plausible (the five gains |g| <= GAIN_MAX, the
nominal parameters within plant.parameters.PLAUSIBLE_RANGES, the clamp in (0, 24] V), K must
agree with the law entry by entry with a finite tolerance, and the nominal closed loop of K
must be stable. ``simulate`` validates its gains file as a controller loads it before writing
it and never replaces an existing gains.json. A property test mutates valid files and checks
that the loader either refuses naming the field or returns something safe to run.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import numpy as np
import pytest
from _cli import run_cli
from _shared import TABLE1, write_json
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant.design_model import linearise
from plant.errors import ConfigError, GainsFileError
from plant.parameters import VOLTAGE_LIMIT_MAX_V, FlexibleLinkParams
from plant.validation import finite_array, is_real, real
from tuner.control.cl_gains import PAPER_GAINS, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import (
    gains_document,
    load_gains_file,
    nominal_loop_problem,
    write_gains_file,
)

HUGE_INT = 10**400  # 401 digits: float() of it overflows


def _paper_doc() -> dict[str, Any]:
    return json.loads(json.dumps(gains_document(PAPER_GAINS, TABLE1)))


def _max_real_part(K: np.ndarray, params: FlexibleLinkParams) -> float:
    A, B = linearise(params)
    return float(np.max(np.linalg.eigvals(A + B @ np.asarray(K)[None, :]).real))


# --------------------------------------------------------------------------- the issue's files
def test_huge_gains_with_the_original_K_are_refused(tmp_path) -> None:
    # The issue: a1 = a3 = 1e200, a2 = 0 with the paper's K passed (tolerance 1e-12 ||K|| = inf)
    # and the rig commanded 3.7e198 V.
    doc = _paper_doc()
    doc["gains"] |= {"a1": 1e200, "a2": 0.0, "a3": 1e200}
    with pytest.raises(
        GainsFileError, match=r"gains\.a1: must be finite and in \[-1e\+06, 1e\+06\]"
    ):
        load_gains_file(write_json(tmp_path / "g.json", doc), require_validation=False)


@pytest.mark.parametrize(
    ("name", "value", "rule"),
    [
        ("K_st", 1e300, r"K_st: must be finite and in \[0\.0166, 166\], got 1e\+300"),
        ("m_link", 1e-300, r"m_link: must be finite and in \[0\.00065, 6\.5\], got 1e-300"),
        ("eta_m", 0.001, r"eta_m: must be finite and in \[0\.01, 1\]"),
        ("K_g", HUGE_INT, r"K_g: must be finite and in \[0\.7, 7000\], got an integer of"),
    ],
)
def test_implausible_nominal_parameters_are_refused(tmp_path, name, value, rule) -> None:
    doc = _paper_doc()
    doc["nominal_parameters"][name] = value
    with pytest.raises(GainsFileError, match=r"nominal_parameters: " + rule):
        load_gains_file(write_json(tmp_path / "g.json", doc), require_validation=False)


@pytest.mark.parametrize("nominal", [1.66, [0.065, 0.42], "Table 1", None])
def test_nominal_parameters_that_are_not_an_object_are_refused(tmp_path, nominal) -> None:
    doc = _paper_doc() | {"nominal_parameters": nominal}
    with pytest.raises(GainsFileError, match=r"nominal_parameters must be an object") as info:
        load_gains_file(write_json(tmp_path / "g.json", doc), require_validation=False)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("data", [1.66, [0.065], "K_st"])
def test_from_mapping_refuses_what_is_not_a_mapping(data) -> None:
    # A rig log's header or a study's [parameters] reach from_mapping directly.
    with pytest.raises(ConfigError, match=r"header: expected a table of parameters"):
        FlexibleLinkParams.from_mapping(data, where="header")


def test_K_tolerance_is_finite_when_the_law_is_huge(tmp_path) -> None:
    # In range, these gains give a law K of 6e157: ||K_law|| overflows to inf, and the old
    # tolerance 1e-12 ||K_law|| let any K through. Entry by entry, the paper's K disagrees.
    gains = {"a1": 1e-150, "a2": 0.0, "a3": 1e-150, "epsilon": 30.0, "c0": 1e6}
    K_law = cl_law(CLGains(**gains), TABLE1).K
    with np.errstate(over="ignore"):
        assert np.all(np.isfinite(K_law)) and not math.isfinite(np.linalg.norm(K_law))
    doc = _paper_doc()
    doc["gains"] = gains
    with pytest.raises(GainsFileError, match=r"state_feedback\.K .* disagrees with the CL law"):
        load_gains_file(write_json(tmp_path / "g.json", doc), require_validation=False)


def test_consistent_file_with_an_unstable_nominal_loop_is_refused(tmp_path) -> None:
    # (40) holds and K is the law's, but at 1e-150 the law is round-off: the nominal loop's
    # poles reach +1e137 1/s. The message gives the largest real part.
    gains = CLGains(a1=1e-150, a2=0.0, a3=1e-150, epsilon=30.0, c0=0.2)
    assert _max_real_part(cl_law(gains, TABLE1).K, TABLE1) > 1e100
    path = write_json(tmp_path / "g.json", gains_document(gains, TABLE1))
    with pytest.raises(
        GainsFileError,
        match=r"state_feedback\.K: the nominal closed loop .* not stable: the largest real "
        r"part of its poles is \+\d\.\d+e\+1\d\d 1/s, must be < 0",
    ):
        load_gains_file(path, require_validation=False)
    with pytest.raises(GainsFileError, match=r"not stable"):
        write_gains_file(tmp_path / "w.json", gains, TABLE1)
    assert not (tmp_path / "w.json").exists()


@pytest.mark.parametrize(
    ("K", "unstable"),
    [
        ([0.0, 5.0, 0.0, 0.0], True),  # positive position feedback: a pole in the right half
        ([0.0, 0.0, 0.0, 0.0], True),  # open loop: theta is an integrator (pole at 0)
        (None, False),  # the paper's K
    ],
)
def test_nominal_loop_problem(K, unstable) -> None:
    K = cl_law(PAPER_GAINS, TABLE1).K if K is None else np.array(K)
    problem = nominal_loop_problem(K, TABLE1)
    assert bool(problem) == unstable == (_max_real_part(K, TABLE1) >= 0)
    if unstable:
        assert "largest real part of its poles" in problem


def test_nominal_loop_problem_of_an_overflowing_K() -> None:
    assert "overflows" in nominal_loop_problem(np.array([1e308, 1e308, 1e308, 1e308]), TABLE1)


@pytest.mark.parametrize("K", [[HUGE_INT, 1, 2, 3], [[1.0, 2.0, 3.0, 4.0]], [1, 2, 3, "4"]])
def test_K_that_is_not_4_numbers_is_refused(tmp_path, K) -> None:
    doc = _paper_doc()
    doc["state_feedback"]["K"] = K
    with pytest.raises(GainsFileError, match=r"state_feedback\.K must be 4"):
        load_gains_file(write_json(tmp_path / "g.json", doc), require_validation=False)


# --------------------------------------------------------------------------- JSON and numbers
def test_deeply_nested_json_is_one_line(tmp_path) -> None:
    path = tmp_path / "deep.json"
    path.write_text('{"metrics": ' + "[" * 100_000 + "]" * 100_000 + "}", encoding="utf-8")
    with pytest.raises(GainsFileError, match=r"deep\.json: not valid JSON .*nested too deeply"):
        load_gains_file(path, require_validation=False)


def test_integer_longer_than_json_reads_is_one_line(tmp_path) -> None:
    text = json.dumps(_paper_doc()).replace(
        '"voltage_limit_V": 4.2', '"voltage_limit_V": ' + "9" * 5000
    )
    path = tmp_path / "long.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(GainsFileError, match=r"long\.json: not valid JSON .*an integer of more"):
        load_gains_file(path, require_validation=False)


@pytest.mark.parametrize(
    ("where", "key"),
    [("gains", "epsilon"), ("nominal_parameters", "R_m"), (None, "voltage_limit_V")],
)
def test_400_digit_integer_is_refused_naming_the_field(tmp_path, where, key) -> None:
    doc = _paper_doc()
    (doc if where is None else doc[where])[key] = HUGE_INT
    with pytest.raises(
        GainsFileError, match=rf"{key}: must be finite .*got an integer of about 401 digits"
    ):
        load_gains_file(write_json(tmp_path / "g.json", doc), require_validation=False)


def test_validation_helpers_refuse_huge_integers_in_one_line() -> None:
    assert not is_real(HUGE_INT) and not is_real(-HUGE_INT) and is_real(10**300)
    with pytest.raises(
        ConfigError, match=r"^x: must be finite and > 0, got an integer of about 401"
    ):
        real("x", HUGE_INT, lo=0.0, lo_open=True)
    with pytest.raises(ConfigError, match=r"^x: must be finite, got an integer of about 5001"):
        real("x", -(10**5000))  # beyond what str() of an int converts
    with pytest.raises(ConfigError, match=r"^K: expected an array of real numbers"):
        finite_array("K", [HUGE_INT, 1.0])
    assert real("x", 10**300) == 1e300


def test_long_values_are_shortened_in_messages() -> None:
    with pytest.raises(ConfigError) as info:
        real("x", "y" * 10_000)
    assert len(str(info.value)) < 120


# --------------------------------------------------------------------------- --params
@pytest.mark.parametrize(
    ("line", "rule"),
    [
        ("K_st = 1e100", r"K_st: must be finite and in \[0\.0166, 166\], got 1e\+100"),
        ("m_link = 1e-300", r"m_link: must be finite and in \[0\.00065, 6\.5\], got 1e-300"),
    ],
)
def test_simulate_refuses_implausible_params_file(tmp_path, capsys, line, rule) -> None:
    # The issue: NaN metrics and exit 0.
    params = tmp_path / "p.toml"
    params.write_text(f"[parameters]\n{line}\n", encoding="utf-8")
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", "--params", str(params), "--out", str(out)], capsys)
    assert code == 2
    assert stderr.count("\n") == 1
    assert f"{params} [parameters]: " in stderr
    assert re.search(rule, stderr)
    assert not out.exists()


def test_from_toml_accepts_the_range_ends(tmp_path) -> None:
    path = tmp_path / "p.toml"
    path.write_text("[parameters]\nK_st = 166\neta_g = 1\n", encoding="utf-8")
    p = FlexibleLinkParams.from_toml(path)
    assert (p.K_st, p.eta_g) == (166.0, 1.0)


# --------------------------------------------------------------------------- the voltage limit
def test_simulate_refuses_a_huge_voltage_limit(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    code, _, stderr = run_cli(["simulate", "--voltage-limit", "1e300", "--out", str(out)], capsys)
    assert code == 2
    assert "--voltage-limit: must be finite and in (0, 24], got 1e+300" in stderr
    assert not out.exists()
    assert VOLTAGE_LIMIT_MAX_V == 24.0


# --------------------------------------------------------------------------- simulate writes
def test_simulate_writes_no_gains_file_a_controller_would_refuse(tmp_path, capsys) -> None:
    # The issue: --a1 1e200 --a2 0 --a3 1e200 gave exit 0, a gains file, and a pole at
    # +4.2e84 printed. Such gains are now bad input (no loop can be simulated with them).
    out = tmp_path / "out"
    argv = ["simulate", "--a1", "1e200", "--a2", "0", "--a3", "1e200", "--duration", "0.3"]
    code, _, stderr = run_cli([*argv, "--out", str(out)], capsys)
    assert code == 2 and stderr.count("\n") == 1 and not out.exists()
    assert "--a1: must be finite and in [-1e+06, 1e+06], got 1e+200" in stderr


def test_simulate_writes_no_gains_file_the_loader_refuses(tmp_path, capsys, monkeypatch) -> None:
    """The last line of defence: whatever CLGains lets through, simulate writes the gains
    file only if the controller's own check (validate_gains_document) accepts it. No CL
    gains that simulate reach that refusal today (CLGains refuses the same bounds), so the
    loader's check is made to refuse, as a future disagreement between the two would."""
    import tuner.control.gains_file as gains_file_module
    from plant.errors import GainsFileError

    def refuse(doc, where):
        raise GainsFileError(f"{where}: state_feedback.K: refused for this test")

    monkeypatch.setattr(gains_file_module, "validate_gains_document", refuse)
    out = tmp_path / "out"
    code, stdout, stderr = run_cli(["simulate", "--duration", "0.3", "--out", str(out)], capsys)
    assert code == 11
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "response.png"]
    assert stderr.count("\n") == 1
    assert "no gains file written: a controller would refuse the simulated gains: " in stderr
    assert "closed-loop poles" in stdout  # the user still sees what happened


def test_gains_refused_is_a_documented_exit_code() -> None:
    from tuner.cli._common import EXIT_MEANINGS, ExitCode, exit_codes_help

    assert ExitCode.GAINS_REFUSED == 11
    assert "no gains file written (simulate)" in EXIT_MEANINGS["GAINS_REFUSED"]
    assert "no gains file written (simulate)" in exit_codes_help()


@pytest.mark.slow
def test_simulate_never_replaces_a_gains_file(tmp_path, capsys) -> None:
    # The issue: `simulate --out T` replaced a tuned T/gains.json with the paper gains, and
    # `simulate T/gains.json --voltage-limit 12 --out T` rewrote it in place. The
    # metrics and figure of the kept result stay too (the folder stays consistent).
    out = tmp_path / "T"
    tuned = CLGains(a1=108.0, a2=-90.0, a3=95.0, epsilon=25.0, c0=0.3)
    kept = write_gains_file(out / "gains.json", tuned, TABLE1, friction="keep")
    (out / "metrics.json").write_text('{"from": "the tune"}')
    before = kept.read_bytes()

    code, stdout, stderr = run_cli(["simulate", "--duration", "0.3", "--out", str(out)], capsys)
    assert code == 0, stderr
    assert kept.read_bytes() == before
    new = out / "gains.new.json"
    assert f"{kept} exists and is kept with its files (simulate never replaces them)" in stdout
    assert "this run's files are gains.new.json, metrics.new.json, response.new.png" in stdout
    assert load_gains_file(new, require_validation=False).gains == PAPER_GAINS

    argv = ["simulate", str(kept), "--voltage-limit", "12", "--duration", "0.3"]
    code, stdout, stderr = run_cli([*argv, "--out", str(out)], capsys)
    assert code == 0, stderr
    assert kept.read_bytes() == before
    second = load_gains_file(new, require_validation=False)  # gains.new.json may be replaced
    assert (second.gains, second.friction, second.voltage_limit_V) == (tuned, "keep", 12.0)
    assert sorted(p.name for p in out.iterdir()) == [
        "gains.json",
        "gains.new.json",
        "metrics.json",
        "metrics.new.json",
        "response.new.png",
    ]
    assert (out / "metrics.json").read_text() == '{"from": "the tune"}'
    new_metrics = json.loads((out / "metrics.new.json").read_text())
    nominal = second.document["metrics"]["nominal"]  # the run the new gains file records
    assert new_metrics["settling_time_s"] == nominal["settling_time_s"]


# --------------------------------------------------------------------------- property test
ODD_VALUES = st.one_of(
    st.floats(1e154, 1e308).flatmap(lambda x: st.sampled_from([x, -x])),
    st.floats(1e-320, 1e-250, allow_subnormal=True).flatmap(lambda x: st.sampled_from([x, -x])),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -1.0, 0, 1]),
    st.sampled_from(["NaN", "nan", "inf", "-Infinity", "1e300", "4.2", ""]),
    st.integers(10**399, 10**400).flatmap(lambda n: st.sampled_from([n, -n])),
    st.recursive(
        st.none() | st.booleans() | st.floats(-10, 10) | st.text(max_size=3),
        lambda inner: (
            st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner, max_size=3)
        ),
        max_leaves=6,
    ),
)


def _near(value: Any) -> st.SearchStrategy[Any]:
    """A plausible edit of a number: scaled, negated, or a value of another kind."""
    if not is_real(value):
        return ODD_VALUES
    return st.one_of(
        st.floats(1e-3, 1e3).map(lambda f: value * f),
        st.just(-value),
        st.just(int(value)) if float(value).is_integer() else st.just(value),
        ODD_VALUES,
    )


def _numeric_paths(doc: dict[str, Any]) -> list[tuple[Any, ...]]:
    """Every number the loader reads, and the containers that hold them."""
    paths: list[tuple[Any, ...]] = [("schema_version",), ("voltage_limit_V",), ("friction",)]
    paths += [("gains", k) for k in doc["gains"]] + [("gains",)]
    paths += [("nominal_parameters", k) for k in doc["nominal_parameters"]]
    paths += [("nominal_parameters",), ("state_feedback",), ("state_feedback", "K")]
    paths += [("state_feedback", "K", i) for i in range(4)]
    return paths


def _container(doc: Any, path: tuple[Any, ...]) -> Any:
    """The dict or list that holds ``path``'s entry, or None when an earlier edit replaced
    it (or the entry) by something else."""
    for key in path[:-1]:
        doc = doc[key] if _holds(doc, key) else None
    return doc if _holds(doc, path[-1]) else None


def _holds(doc: Any, key: Any) -> bool:
    if isinstance(doc, dict):
        return key in doc
    return isinstance(doc, list) and isinstance(key, int) and key < len(doc)


def _field_name(path: tuple[Any, ...]) -> str:
    """The name a refusal of ``path`` must show: the parameter or gain's own name, the
    dotted name under state_feedback, or the top-level key."""
    if path[0] in ("gains", "nominal_parameters") and len(path) > 1:
        return path[1]
    if path[0] == "state_feedback" and len(path) > 1:
        return "state_feedback.K"
    return path[0]


CONSISTENCY_RULES = ("disagrees with the CL law", "(40)", "no finite K", "not stable")
"""Refusals of a whole file (the law against K, the gains' inequalities, the loop): they name
the top-level field instead of the entry."""

BASE_DOCS = [
    _paper_doc(),
    json.loads(
        json.dumps(
            gains_document(
                CLGains(a1=60.0, a2=-20.0, a3=45.0, epsilon=12.0, c0=1.5),
                FlexibleLinkParams(K_st=1.3, B_eq=0.015, L_link=0.381),
                friction="keep",
                voltage_limit_V=6.0,
            )
        )
    ),
]


@st.composite
def _mutated(draw: st.DrawFn) -> tuple[dict[str, Any], list[tuple[Any, ...]]]:
    doc = json.loads(json.dumps(draw(st.sampled_from(BASE_DOCS))))
    paths = draw(
        st.lists(st.sampled_from(_numeric_paths(doc)), min_size=1, max_size=3, unique=True)
    )
    done: list[tuple[Any, ...]] = []
    for path in paths:
        holder = _container(doc, path)
        if holder is None:  # an earlier edit replaced its container
            continue
        holder[path[-1]] = draw(_near(holder[path[-1]]))
        done.append(path)
    return doc, done


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(case=_mutated())
def test_mutated_gains_files_are_refused_naming_the_field_or_safe(tmp_path, case) -> None:
    doc, paths = case
    path = tmp_path / "mutated.json"
    path.write_text(json.dumps(doc), encoding="utf-8")  # NaN / Infinity as Python writes them
    try:
        loaded = load_gains_file(path, require_validation=False)
    except GainsFileError as exc:  # any other exception fails the test
        message = str(exc)
        assert "\n" not in message
        assert message.startswith(f"{path}: ")
        named = [_field_name(p) for p in paths]
        consistency = any(rule in message for rule in CONSISTENCY_RULES)
        tops = [p[0] for p in paths]
        assert any(n in message for n in named) or (
            consistency and any(t in message for t in tops)
        ), (
            message,
            paths,
        )
        return
    assert np.all(np.isfinite(loaded.K))
    assert _max_real_part(loaded.K, loaded.params) < 0
    assert 0 < loaded.voltage_limit_V <= VOLTAGE_LIMIT_MAX_V
    np.testing.assert_allclose(loaded.K, doc["state_feedback"]["K"], rtol=1e-9)


@pytest.mark.parametrize(
    ("where", "changes", "field"),
    [
        ("gains", {"a1": 1e200, "a2": 0.0, "a3": 1e200}, "gains.a1"),
        ("nominal_parameters", {"K_st": 1e300}, "K_st"),
        ("nominal_parameters", {"m_link": 1e-300}, "m_link"),
    ],
)
def test_rig_refuses_the_issues_files(tmp_path, capsys, where, changes, field) -> None:
    # The issue: `cltune rig` ran these (exit 0) with a peak command of 3.7e198 V.
    doc = _paper_doc() | {"validation": {"verdict": "pass"}}
    doc[where] |= changes
    gains = write_json(tmp_path / "g.json", doc)
    out = tmp_path / "rig"
    argv = [
        "rig",
        "--backend",
        "sim",
        "--duration",
        "0.2",
        str(gains),
        "--out",
        str(out),
    ]
    code, _, stderr = run_cli(argv, capsys)
    assert code == 2
    assert f"{field}: must be finite and in " in stderr
    assert not (out / "log.csv").exists()
