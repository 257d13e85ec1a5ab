"""Tests of the tuning-study configuration (tuner/tuning/config.py and default_study.toml).

The embedded default is checked against the values docs/design.md and the paper give, a user TOML
and the overrides dict are checked to change exactly the keys they name, and every documented
refusal is checked to name the table.key it refuses.
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import pytest

from plant.errors import ConfigError, GainsError
from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
from plant.uncertainty import UncertaintyBox
from tuner.control.cl_gains import PAPER_GAINS, CLGains
from tuner.sim.closed_loop import SimulationSpec
from tuner.tuning.config import (
    AGGREGATES,
    MODES,
    TuneConfig,
    load_tune_config,
)
from tuner.tuning.defaults import default_config_document
from tuner.tuning.objective import ObjectiveWeights

TUNE_DIR = Path(__file__).resolve().parent.parent / "tuner" / "tuning"


def _write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --------------------------------------------------------------------------- the default
def test_embedded_default_loads_with_the_documented_values() -> None:
    cfg = load_tune_config()
    assert isinstance(cfg, TuneConfig)
    assert cfg.mode == "all"
    assert cfg.aggregate == "worst"
    assert cfg.scenarios == 32
    assert cfg.spec.theta_d == pytest.approx(math.radians(50.0), rel=1e-15)
    assert cfg.spec.theta_d == pytest.approx(50.0 * math.pi / 180.0, rel=1e-15)
    assert cfg.spec.duration == 4.0
    assert cfg.spec.dt == 0.001
    assert cfg.spec.v_max == ACTUATOR_LIMIT_V
    assert cfg.spec.clamp == "exact"
    assert cfg.friction == "compensate"
    assert cfg.start == CLGains(a1=108.0, a2=-100.0, a3=101.0, epsilon=30.0, c0=0.2)
    assert cfg.start == PAPER_GAINS
    assert cfg.nominal == FlexibleLinkParams()
    assert cfg.jit == "auto"
    assert cfg.holdout_samples > 0 and cfg.holdout_seed != cfg.seed
    assert cfg.sigma_min > 0 and cfg.pole_speed_max > cfg.sigma_min
    assert cfg.weights == ObjectiveWeights()
    assert cfg.bounds["epsilon"][0] > 0 and cfg.bounds["c0"][0] > 0
    assert cfg.bounds["epsilon"][0] <= 30.0 <= cfg.bounds["epsilon"][1]


def test_default_document_is_the_packaged_toml() -> None:
    with (TUNE_DIR / "default_study.toml").open("rb") as fh:
        on_disk = tomllib.load(fh)
    # the clamp has one source, plant.parameters: the file leaves it out
    assert "voltage_limit_V" not in on_disk["experiment"]
    on_disk["experiment"]["voltage_limit_V"] = ACTUATOR_LIMIT_V
    assert default_config_document() == on_disk
    assert load_tune_config().document == on_disk
    assert list(default_config_document()["experiment"])[-1] == "voltage_limit_V"


def test_default_box_is_the_module_default_box() -> None:
    # The TOML box and plant.uncertainty.DEFAULT_BOX_SPEC are written twice; they must agree.
    from_toml = load_tune_config().box
    reference = UncertaintyBox.default()
    assert [iv.name for iv in from_toml.intervals] == [iv.name for iv in reference.intervals]
    for a, b in zip(from_toml.intervals, reference.intervals, strict=True):
        assert (a.lo, a.hi) == pytest.approx((b.lo, b.hi), rel=1e-12), a.name
        assert a.tied == b.tied


def test_smooth_spec_is_the_experiment_with_the_smooth_clamp() -> None:
    cfg = load_tune_config()
    s = cfg.smooth_spec
    assert s.clamp == "smooth"
    assert s.smoothness == cfg.smoothness
    assert (s.theta_d, s.duration, s.dt, s.v_max) == (
        cfg.spec.theta_d,
        cfg.spec.duration,
        cfg.spec.dt,
        cfg.spec.v_max,
    )


def test_the_choices_are_the_documented_ones() -> None:
    assert set(MODES) == {"all", "epsilon,c0"}
    assert set(AGGREGATES) == {"mean", "worst", "cvar"}


# --------------------------------------------------------------------------- overlays
def test_user_toml_overlays_only_the_keys_it_gives(tmp_path) -> None:
    path = _write(
        tmp_path,
        "[tune]\nscenarios = 5\naggregate = 'cvar'\n[experiment]\nduration_s = 1.5\n"
        "[start]\nepsilon = 20.0\n[bounds]\nc0 = [0.01, 10.0]\n",
    )
    cfg = load_tune_config(path)
    assert cfg.scenarios == 5
    assert cfg.aggregate == "cvar"
    assert cfg.spec.duration == 1.5
    assert cfg.start == PAPER_GAINS.replace(epsilon=20.0)
    assert cfg.bounds["c0"] == (0.01, 10.0)
    # Everything else is the default, key by key.
    expected = copy.deepcopy(default_config_document())
    expected["tune"].update(scenarios=5, aggregate="cvar")
    expected["experiment"]["duration_s"] = 1.5
    expected["start"]["epsilon"] = 20.0
    expected["bounds"]["c0"] = [0.01, 10.0]
    assert cfg.document == expected
    default = load_tune_config()
    for name in ("mode", "seed", "multistart", "sigma_min", "max_iter", "voltage", "jit"):
        assert getattr(cfg, name) == getattr(default, name), name
    assert cfg.spec.dt == default.spec.dt and cfg.spec.v_max == default.spec.v_max
    assert cfg.bounds["epsilon"] == default.bounds["epsilon"]
    assert cfg.box == default.box


def test_user_uncertainty_table_replaces_the_default_box(tmp_path) -> None:
    path = _write(tmp_path, "[uncertainty]\nK_st = { min = 1.0, max = 2.0 }\n")
    cfg = load_tune_config(path)
    assert cfg.box.dimension == 1
    assert (cfg.box.intervals[0].lo, cfg.box.intervals[0].hi) == (1.0, 2.0)


def test_user_parameters_change_the_nominal_and_the_rel_bounds(tmp_path) -> None:
    path = _write(tmp_path, "[parameters]\nm_link = 0.1\n")
    cfg = load_tune_config(path)
    assert cfg.nominal == FlexibleLinkParams(m_link=0.1)
    m = next(iv for iv in cfg.box.intervals if iv.name == "m_link")
    assert (m.lo, m.hi) == pytest.approx((0.09, 0.11), rel=1e-14)


def test_params_file_sets_the_nominal(tmp_path) -> None:
    params = FlexibleLinkParams(K_st=1.5)
    path = params.to_toml(tmp_path / "params.toml")
    assert load_tune_config(params_file=path).nominal == params


def test_overrides_win_over_the_file(tmp_path) -> None:
    path = _write(tmp_path, "[tune]\nscenarios = 5\nseed = 4\nmode = 'epsilon,c0'\n")
    tune = {"scenarios": 7, "aggregate": "mean", "objective": "weighted"}
    cfg = load_tune_config(path, overrides={"tune": tune, "loop": {"model": "design"}})
    assert cfg.scenarios == 7  # override beats the file
    assert cfg.seed == 4  # the file beats the default
    assert cfg.mode == "epsilon,c0"
    assert cfg.aggregate == "mean"  # override beats the default
    cfg2 = load_tune_config(overrides={"experiment": {"voltage_limit_V": 6.0}})
    assert cfg2.spec.v_max == 6.0


def test_pole_speed_max_may_be_infinite(tmp_path) -> None:
    cfg = load_tune_config(_write(tmp_path, "[tune]\npole_speed_max = inf\n"))
    assert cfg.pole_speed_max == math.inf


def test_a_config_file_is_not_mutated_into_the_default() -> None:
    before = copy.deepcopy(default_config_document())
    load_tune_config(overrides={"tune": {"scenarios": 3}})
    assert default_config_document() == before


# --------------------------------------------------------------------------- errors
BAD_OVERRIDES: list[tuple[dict[str, Any], type[Exception], str]] = [
    (
        {"tunes": {"mode": "all"}},
        ConfigError,
        r"unknown table \[tunes\]; did you mean tune\? known: tune, ",
    ),
    ({"tune": {"bogus": 1}}, ConfigError, r"unknown key\(s\) in \[tune\]: bogus; known: "),
    ({"objective": {"settling": 1.0}}, ConfigError, r"unknown key\(s\) in \[objective\]: settling"),
    (
        {"experiment": {"step": 1.0}},
        ConfigError,
        r"unknown key\(s\) in \[experiment\]: step; did you mean step_deg\? known: ",
    ),
    (
        {"tune": {"mode": "a2"}},
        ConfigError,
        r"tune\.mode: expected one of all, epsilon,c0, got 'a2'",
    ),
    (
        {"tune": {"aggregate": "max"}},
        ConfigError,
        r"tune\.aggregate: expected one of mean, worst, cvar",
    ),
    (
        {"tune": {"voltage": "none"}},
        ConfigError,
        r"tune\.voltage: expected one of clamp, no_saturation",
    ),
    ({"tune": {"sampler": "halton"}}, ConfigError, r"tune\.sampler: expected one of sobol, lhs"),
    ({"tune": {"hessian": "bfgs"}}, ConfigError, r"tune\.hessian: expected one of"),
    ({"tune": {"jit": "yes"}}, ConfigError, r"tune\.jit: expected one of auto, on, off"),
    (
        {"tune": {"scenarios": 0}},
        ConfigError,
        r"tune\.scenarios: expected a whole number >= 1, got 0",
    ),
    ({"tune": {"scenarios": 2.5}}, ConfigError, r"tune\.scenarios: expected a whole number >= 1"),
    ({"tune": {"scenarios": True}}, ConfigError, r"tune\.scenarios: expected a whole number >= 1"),
    ({"tune": {"max_iter": 0}}, ConfigError, r"tune\.max_iter: expected a whole number >= 1"),
    ({"tune": {"multistart": -1}}, ConfigError, r"tune\.multistart: expected a whole number >= 0"),
    (
        {"tune": {"cvar_beta": 1.0}},
        ConfigError,
        r"tune\.cvar_beta: must be finite and in \[0, 1\), got 1",
    ),
    (
        {"tune": {"cvar_beta": -0.1}},
        ConfigError,
        r"tune\.cvar_beta: must be finite and in \[0, 1\), got -0\.1",
    ),
    ({"tune": {"margin": -1e-3}}, ConfigError, r"tune\.margin: must be finite and >= 0"),
    ({"tune": {"sigma_min": -1.0}}, ConfigError, r"tune\.sigma_min: must be finite and >= 0"),
    ({"tune": {"smoothness": 0.0}}, ConfigError, r"tune\.smoothness: must be finite and > 0"),
    ({"tune": {"corners": 1}}, ConfigError, r"tune\.corners: expected true or false, got 1"),
    (
        {"tune": {"pole_speed_max": 0.1}},
        ConfigError,
        r"tune\.pole_speed_max: must exceed tune\.sigma_min \(0\.1\), got 0\.1",
    ),
    (
        {"tune": {"pole_speed_max": 0.05}},
        ConfigError,
        r"tune\.pole_speed_max: must exceed tune\.sigma_min",
    ),
    (
        {"tune": {"pole_speed_max": -5.0}},
        ConfigError,
        r"tune\.pole_speed_max: must be finite and > 0",
    ),
    (
        {"tune": {"holdout_seed": 1}},
        ConfigError,
        r"tune\.holdout_seed: must differ from tune\.seed",
    ),
    ({"tune": {"seed": 20261214}}, ConfigError, r"tune\.holdout_seed: must differ from tune\.seed"),
    (
        {"bounds": {"epsilon": [100.0, 1.0]}},
        ConfigError,
        r"bounds\.epsilon: must be finite with min < max, got \[100\.0, 1\.0\]",
    ),
    (
        {"bounds": {"epsilon": [5.0, 5.0]}},
        ConfigError,
        r"bounds\.epsilon: must be finite with min < max",
    ),
    ({"bounds": {"epsilon": [0.0, 50.0]}}, ConfigError, r"bounds\.epsilon: min must be > 0, got 0"),
    ({"bounds": {"epsilon": [-1.0, 50.0]}}, ConfigError, r"bounds\.epsilon: min must be > 0"),
    ({"bounds": {"c0": [0.0, 5.0]}}, ConfigError, r"bounds\.c0: min must be > 0"),
    ({"bounds": {"a2": [10.0, -10.0]}}, ConfigError, r"bounds\.a2: must be finite with min < max"),
    ({"bounds": {"c0": [1.0]}}, ConfigError, r"bounds\.c0: expected \[min, max\]"),
    ({"bounds": {"c0": "0.1..1"}}, ConfigError, r"bounds\.c0: expected \[min, max\]"),
    ({"start": {"a2": -110.0}}, GainsError, r"start: .*a1 \+ a2 > 0 \(got -2\)"),
    ({"start": {"a3": 90.0}}, GainsError, r"start: .*a1\*a3 - a2\^2 > 0 \(got -280\)"),
    ({"start": {"epsilon": 0.0}}, GainsError, r"start: .*epsilon > 0"),
    ({"start": {"c0": -0.2}}, GainsError, r"start: .*c0 > 0"),
    ({"start": {"a1": "x"}}, ConfigError, r"start\.a1: expected a real number"),
    # (40) holds but not with the margin: a1*a3 - a2^2 = 0.8 < 1
    (
        {"start": {"a3": 92.6}, "tune": {"margin": 1.0}},
        GainsError,
        r"start: the start gains break \(40\) with margin 1: a1\*a3 - a2\^2 > 1",
    ),
    (
        {"start": {"epsilon": 30.0}, "bounds": {"epsilon": [1.0, 10.0]}},
        ConfigError,
        r"start\.epsilon: 30 lies outside bounds\.epsilon \[1, 10\]",
    ),
    ({"bounds": {"c0": [1.0, 10.0]}}, ConfigError, r"start\.c0: 0\.2 lies outside bounds\.c0"),
    (
        {"objective": {"itae": 0, "alpha_peak": 0, "alpha_ise": 0, "effort": 0}},
        ConfigError,
        r"objective: all weights are zero",
    ),
    ({"objective": {"itae": -1.0}}, ConfigError, r"objective\.itae: must be finite and >= 0"),
    (
        {"objective": {"peak_p": 7}},
        ConfigError,
        r"objective\.peak_p: must be an even whole number >= 2, got 7",
    ),
    ({"objective": {"peak_p": 0}}, ConfigError, r"objective\.peak_p: must be an even whole number"),
    (
        {"experiment": {"voltage_limit_V": "4.2"}},
        ConfigError,
        r"experiment\.voltage_limit_V: expected a real number, got '4\.2' \(str\)",
    ),
    (
        {"experiment": {"dt_s": math.nan}},
        ConfigError,
        r"experiment\.dt_s: must be finite, got nan",
    ),
    (
        {"uncertainty": {"K_st": {"min": 2.0, "max": 1.0}}},
        ConfigError,
        r"uncertainty\.K_st: bounds must satisfy",
    ),
    ({"parameters": {"K_stt": 1.0}}, ConfigError, r"parameters: unknown parameter\(s\) K_stt"),
    (  # one tuning path per model (the default loop.model is sampled)
        {"tune": {"objective": "weighted"}},
        ConfigError,
        r"^tune\.objective: 'weighted' with loop\.model = 'sampled' is not a tuning path: the "
        r"weighted objective tunes the design model \(loop\.model = 'design'\); the sampled "
        r"loop is tuned by objective = 'spec'$",
    ),
]


@pytest.mark.parametrize(("overrides", "exc", "match"), BAD_OVERRIDES)
def test_bad_entries_are_refused_naming_the_field(overrides, exc, match) -> None:
    with pytest.raises(exc, match=match):
        load_tune_config(overrides=overrides)


def test_errors_in_a_file_name_the_file(tmp_path) -> None:
    path = _write(tmp_path, "[tuning]\nmode = 'all'\n")
    with pytest.raises(ConfigError, match=rf"{path.name}: unknown table \[tuning\]"):
        load_tune_config(path)
    path = _write(tmp_path, "[tune]\nmodee = 'all'\n", "b.toml")
    with pytest.raises(ConfigError, match=r"b\.toml: unknown key\(s\) in \[tune\]: modee"):
        load_tune_config(path)
    path = _write(tmp_path, "tune = 3\n", "c.toml")
    with pytest.raises(ConfigError, match=r"c\.toml: \[tune\] must be a table"):
        load_tune_config(path)


def test_missing_config_file(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml: config file not found"):
        load_tune_config(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    "text",
    ["[tune\nmode = 'all'\n", "[tune]\nmode = all\n", "[tune]\nscenarios = 3\nscenarios = 4\n"],
)
def test_malformed_toml(tmp_path, text) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=r"study\.toml: config file is not valid TOML"):
        load_tune_config(path)


def test_non_utf8_config(tmp_path) -> None:
    path = tmp_path / "latin.toml"
    path.write_bytes("[tune]\nmode = 'é'\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin\.toml: config file is not UTF-8 text"):
        load_tune_config(path)


# The experiment's own numbers: refused (by SimulationSpec) but the message must name the
# config field (docs/design.md section 8: errors name the field), not SimulationSpec's attribute.
EXPERIMENT_BAD = [
    ("voltage_limit_V", 0),
    ("voltage_limit_V", 0.0),
    ("voltage_limit_V", -4.2),
    ("dt_s", 0.0),
    ("dt_s", -0.001),
    ("duration_s", 0.0),
    ("step_deg", 0.0),
]


@pytest.mark.parametrize(("key", "value"), EXPERIMENT_BAD)
def test_bad_experiment_numbers_are_refused(key, value) -> None:
    with pytest.raises(ConfigError, match=r"^experiment"):
        load_tune_config(overrides={"experiment": {key: value}})


@pytest.mark.parametrize(("key", "value"), EXPERIMENT_BAD)
def test_bad_experiment_numbers_name_the_config_field(key, value) -> None:
    with pytest.raises(ConfigError, match=rf"experiment\.{key}: must be "):
        load_tune_config(overrides={"experiment": {key: value}})


def test_dt_longer_than_duration_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"^experiment.*dt.*<= duration"):
        load_tune_config(overrides={"experiment": {"dt_s": 5.0}})


def test_bad_friction_names_the_config_field() -> None:
    with pytest.raises(ConfigError, match=r"tune\.friction: expected one of compensate, keep"):
        load_tune_config(overrides={"tune": {"friction": "ignore"}})


def test_bad_friction_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"friction: expected one of compensate, keep"):
        load_tune_config(overrides={"tune": {"friction": "ignore"}})


def test_errors_from_a_user_file(tmp_path) -> None:
    # The same rules apply to values that come from a file, not only from overrides.
    for text, match in (
        ("[tune]\nscenarios = 0\n", r"tune\.scenarios: expected a whole number >= 1"),
        ("[bounds]\nepsilon = [40.0, 20.0]\n", r"bounds\.epsilon: must be finite with min < max"),
        ("[objective]\npeak_p = 3\n", r"objective\.peak_p"),
    ):
        with pytest.raises(ConfigError, match=match):
            load_tune_config(_write(tmp_path, text))


def test_valid_config_spec_is_a_simulation_spec() -> None:
    cfg = load_tune_config(overrides={"experiment": {"duration_s": 1.0, "dt_s": 0.002}})
    assert cfg.spec == SimulationSpec(duration=1.0, dt=0.002)


# --------------------------------------------------------------------------- [tune.ipopt]
IPOPT_BEFORE: dict[str, Any] = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-5,
    "acceptable_tol": 1e-3,
    "acceptable_iter": 5,
    "mu_strategy": "adaptive",
}
"""The IPOPT options the optimiser hard-coded before the table existed (typed as then)."""


def test_ipopt_table_defaults_are_the_former_options() -> None:
    ipopt = load_tune_config().ipopt
    assert ipopt == IPOPT_BEFORE
    assert {k: type(v) for k, v in ipopt.items()} == {k: type(v) for k, v in IPOPT_BEFORE.items()}


def test_ipopt_options_merge_option_by_option(tmp_path) -> None:
    path = _write(tmp_path, "[tune.ipopt]\ntol = 1e-7\nlinear_solver = 'mumps'\n")
    cfg = load_tune_config(path)
    assert cfg.ipopt == {**IPOPT_BEFORE, "tol": 1e-7, "linear_solver": "mumps"}
    assert cfg.document["tune"]["ipopt"] == cfg.ipopt
    both = load_tune_config(path, overrides={"tune": {"ipopt": {"tol": 1e-6}, "scenarios": 4}})
    assert both.ipopt == {**IPOPT_BEFORE, "tol": 1e-6, "linear_solver": "mumps"}
    assert both.scenarios == 4
    # an override of other [tune] keys leaves the options alone
    assert load_tune_config(path, overrides={"tune": {"scenarios": 4}}).ipopt == cfg.ipopt


BAD_IPOPT = [
    ({"tol": True}, r"tune\.ipopt\.tol: expected a string, a whole number or a real number"),
    ({"tol": [1e-5]}, r"tune\.ipopt\.tol: expected a string, a whole number or a real number"),
    ({"tol": math.inf}, r"tune\.ipopt\.tol: must be finite, got inf"),
    ({"max_iter": 10}, r"tune\.ipopt\.max_iter: set by tune\.max_iter, not here"),
    (
        {"hessian_approximation": "exact"},
        r"tune\.ipopt\.hessian_approximation: set by tune\.hessian",
    ),
    (3, r"command line: \[tune\.ipopt\] must be a table of IPOPT options"),
]


@pytest.mark.parametrize(("ipopt", "match"), BAD_IPOPT)
def test_bad_ipopt_entries_are_refused_naming_the_option(ipopt, match) -> None:
    with pytest.raises(ConfigError, match=match):
        load_tune_config(overrides={"tune": {"ipopt": ipopt}})


def test_a_nested_ipopt_table_in_a_file_is_refused(tmp_path) -> None:
    path = _write(tmp_path, "[tune.ipopt.warm]\nstart = 'yes'\n")
    with pytest.raises(ConfigError, match=r"tune\.ipopt\.warm: expected a string"):
        load_tune_config(path)
