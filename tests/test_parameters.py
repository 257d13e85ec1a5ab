"""Parameters of Table 1: values, derived quantities, validation, TOML round trip."""

import dataclasses
import math

import numpy as np
import pytest
from _reference import B_EQ, BETA, D_EQ, J_HUB, J_LINK, K_G, K_ST, M_LINK, R_M, TABLE1_BY_HAND

from plant.errors import ConfigError
from plant.parameters import (
    PARAM_NAMES,
    PLAUSIBLE_FACTOR,
    PLAUSIBLE_RANGES,
    FlexibleLinkParams,
    plausible_parameter,
)


def test_table1_defaults_in_si():
    p = FlexibleLinkParams()
    assert p.to_dict() == TABLE1_BY_HAND  # every value, exactly, against the one literal copy
    assert p.m_link == M_LINK
    assert p.L_link == pytest.approx(0.4191, abs=1e-12)  # 16.5 in
    assert p.J_hub == pytest.approx(J_HUB)
    assert (p.K_st, p.B_eq, p.K_g, p.R_m) == (K_ST, B_EQ, K_G, R_M)


def test_derived_quantities_match_hand_values():
    p = FlexibleLinkParams()
    assert p.J_link == pytest.approx(J_LINK, rel=1e-14)
    assert p.beta == pytest.approx(BETA, rel=1e-14)
    assert p.D_eq == pytest.approx(D_EQ, rel=1e-14)
    # magnitudes worked out on paper: 3.806e-3 kg m^2, 0.1282 N m/V, 0.07285 N m s/rad
    assert p.J_link == pytest.approx(3.806e-3, rel=1e-3)
    assert p.beta == pytest.approx(0.12824, rel=1e-4)
    assert p.D_eq == pytest.approx(0.07285, rel=1e-4)


def test_vector_round_trip_and_order():
    p = FlexibleLinkParams(K_st=1.3, B_eq=0.015)
    v = p.to_vector()
    assert v.shape == (len(PARAM_NAMES),)
    assert v[PARAM_NAMES.index("K_st")] == 1.3
    assert FlexibleLinkParams.from_vector(v) == p


def test_toml_round_trip(tmp_path):
    p = FlexibleLinkParams(L_link=0.381, B_eq=0.015, K_st=1.3)
    path = p.to_toml(tmp_path / "p.toml")
    assert FlexibleLinkParams.from_toml(path) == p


def test_toml_missing_values_default_to_table1(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[parameters]\nK_st = 1.5\n")
    p = FlexibleLinkParams.from_toml(f)
    assert p == dataclasses.replace(FlexibleLinkParams(), K_st=1.5)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("m_link", -1.0, r"m_link: must be finite and > 0"),
        ("K_st", 0.0, r"K_st: must be finite and > 0"),
        ("R_m", math.nan, r"R_m: must be finite and > 0"),
        ("B_eq", math.inf, r"B_eq: must be finite and > 0"),
        ("eta_g", 1.2, r"eta_g: an efficiency must be <= 1"),
        ("J_hub", "big", r"J_hub: expected a real number"),
        ("K_g", True, r"K_g: expected a real number"),
    ],
)
def test_invalid_parameters_are_refused(field, value, match):
    with pytest.raises(ConfigError, match=match):
        FlexibleLinkParams(**{field: value})


def test_unknown_names_and_bad_files(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) K_stiff"):
        FlexibleLinkParams.from_mapping({"K_stiff": 1.0})
    with pytest.raises(ConfigError, match="parameters file not found"):
        FlexibleLinkParams.from_toml(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[parameters\nK_st = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        FlexibleLinkParams.from_toml(bad)
    notable = tmp_path / "notable.toml"
    notable.write_text("K_st = 1.0\n")
    with pytest.raises(ConfigError, match=r"expected a \[parameters\] table"):
        FlexibleLinkParams.from_toml(notable)
    with pytest.raises(ConfigError, match="expected 11 values"):
        FlexibleLinkParams.from_vector(np.ones(3))


# --------------------------------------------------------------------------- plausible ranges
def test_plausible_ranges_cover_every_parameter_around_table1():
    assert set(PLAUSIBLE_RANGES) == set(PARAM_NAMES)
    table1 = FlexibleLinkParams()
    for name, (lo, hi) in PLAUSIBLE_RANGES.items():
        value = getattr(table1, name)
        assert 0 < lo < value <= hi, name
        if name in ("eta_m", "eta_g"):
            assert (lo, hi) == (0.01, 1.0)  # an efficiency is at most 1
        else:
            assert (lo, hi) == pytest.approx((value / 100, value * 100), rel=1e-15)
    assert PLAUSIBLE_FACTOR == 100


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("K_st", 1e300, r"^K_st: must be finite and in \[0\.0166, 166\], got 1e\+300$"),
        ("m_link", 1e-300, r"^m_link: must be finite and in \[0\.00065, 6\.5\], got 1e-300$"),
        ("R_m", 261.0, r"^R_m: must be finite and in \[0\.026, 260\]"),
        ("eta_g", 1.2, r"^eta_g: must be finite and in \[0\.01, 1\]"),
        ("K_t", math.nan, r"^K_t: must be finite"),
        ("J_hub", "big", r"^J_hub: expected a real number"),
        ("K_g", 10**400, r"^K_g: must be finite and in \[0\.7, 7000\], got an integer of about"),
    ],
)
def test_implausible_parameters_from_a_mapping_are_refused(name, value, match):
    with pytest.raises(ConfigError, match=match):
        plausible_parameter(name, value)
    with pytest.raises(ConfigError, match="^where: " + match.removeprefix("^")):
        FlexibleLinkParams.from_mapping({name: value}, where="where")


@pytest.mark.parametrize(
    ("loader", "text", "match"),
    [
        # `--params` with K_st = 1e100 gave NaN metrics and exit 0 (issue 10).
        ("from_toml", "K_st = 1e100", r"p\.toml \[parameters\]: K_st: must be finite and in"),
        ("load_tune_config", "m_link = 1e-300", r"^parameters: m_link: must be finite and in"),
    ],
    ids=["parameters-file", "study-config"],
)
def test_implausible_parameters_in_a_file_are_refused(tmp_path, loader, text, match):
    from tuner.tuning.config import load_tune_config

    load = {"from_toml": FlexibleLinkParams.from_toml, "load_tune_config": load_tune_config}
    f = tmp_path / ("p.toml" if loader == "from_toml" else "study.toml")
    f.write_text(f"[parameters]\n{text}\n")
    with pytest.raises(ConfigError, match=match):
        load[loader](f)


def test_code_may_still_build_any_positive_plant():
    # Only what is read from a file is held to the plausible ranges (limit cases in code).
    assert FlexibleLinkParams(B_eq=1e-12).B_eq == 1e-12
