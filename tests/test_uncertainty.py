"""Tests of the parameter-uncertainty box (plant/uncertainty.py).

Samples are checked against bounds computed by hand from Table 1 (tests/_reference.py), the
corners against the vertices enumerated independently with itertools, and every documented
refusal with the field it names.
"""

from __future__ import annotations

import itertools
import math

import _reference as ref
import numpy as np
import pytest
from _shared import TABLE1

from plant.errors import ConfigError
from plant.parameters import PARAM_NAMES, FlexibleLinkParams
from plant.uncertainty import DEFAULT_BOX_SPEC, SAMPLERS, Interval, UncertaintyBox

# The default box written out by hand: [lo, hi] in SI (rel r -> nominal (1 -+ r), eta <= 1).
DEFAULT_BOUNDS_BY_HAND = {
    "K_st": (1.30, 1.992),
    "m_link": (ref.M_LINK * 0.9, ref.M_LINK * 1.1),
    "L_link": (0.381, ref.L_LINK * 1.05),
    "J_hub": (ref.J_HUB * 0.85, ref.J_HUB * 1.15),
    "B_eq": (0.002, 0.015),
    "eta_m": (ref.ETA_M * 0.9, ref.ETA_M * 1.1),
    "eta_g": (ref.ETA_G * 0.9, ref.ETA_G * 1.1),  # 0.99 < 1: not capped
    "K_t": (ref.K_T * 0.9, ref.K_T * 1.1),
    "R_m": (ref.R_M * 0.9, ref.R_M * 1.1),
}
LOOP_BOUNDS_BY_HAND = {"modal_damping": (0.005, 0.02), "gauge_gain": (0.95, 1.05)}
UNCERTAIN = set(DEFAULT_BOUNDS_BY_HAND) | {"K_m"}  # K_m is tied to K_t


@pytest.fixture(scope="module")
def box() -> UncertaintyBox:
    return UncertaintyBox.default()


# --------------------------------------------------------------------------- construction
def test_default_box_bounds_match_hand_values(box) -> None:
    assert box.dimension == 11
    assert box.nominal == TABLE1
    got = {iv.name: (iv.lo, iv.hi) for iv in box.intervals}
    assert set(got) == set(DEFAULT_BOUNDS_BY_HAND) | set(LOOP_BOUNDS_BY_HAND)
    for name, (lo, hi) in {**DEFAULT_BOUNDS_BY_HAND, **LOOP_BOUNDS_BY_HAND}.items():
        assert got[name] == pytest.approx((lo, hi), rel=1e-12), name
    ties = {iv.name: iv.tied for iv in box.intervals}
    assert ties["K_t"] == ("K_m",)
    assert all(t == () for n, t in ties.items() if n != "K_t")


def test_default_box_covers_quanser_spreads(box) -> None:
    # docs/design.md section 2: B_eq 0.004 vs 0.015, link 0.419 vs 0.381 m, K_st 1.3..1.66.
    b = {iv.name: (iv.lo, iv.hi) for iv in box.intervals}
    for name, values in (
        ("B_eq", (0.004, 0.015)),
        ("L_link", (0.381, 0.4191)),
        ("K_st", (1.3, 1.66)),
    ):
        lo, hi = b[name]
        assert all(lo <= v <= hi for v in values), name


def test_rel_bounds_are_computed_from_the_nominal_given() -> None:
    nominal = FlexibleLinkParams(m_link=0.2, R_m=5.0)
    b = UncertaintyBox.from_spec({"m_link": {"rel": 0.25}, "R_m": {"rel": 0.5}}, nominal)
    (m, r) = b.intervals
    assert (m.lo, m.hi) == pytest.approx((0.15, 0.25), rel=1e-14)
    assert (r.lo, r.hi) == pytest.approx((2.5, 7.5), rel=1e-14)
    assert b.nominal == nominal


@pytest.mark.parametrize(("name", "rel", "lo"), [("eta_m", 0.5, 0.345), ("eta_g", 0.2, 0.72)])
def test_rel_bounds_of_efficiencies_are_capped_at_one(name, rel, lo) -> None:
    (iv,) = UncertaintyBox.from_spec({name: {"rel": rel}}).intervals
    assert iv.hi == 1.0  # nominal (1 + rel) > 1 is capped
    assert iv.lo == pytest.approx(lo, rel=1e-14)
    # and every sample is a valid parameter set (an efficiency > 1 would be refused)
    samples = UncertaintyBox.from_spec({name: {"rel": rel}}).sample(64, seed=2)
    assert max(getattr(p, name) for p in samples) <= 1.0


def test_min_max_and_ints_accepted_and_to_spec_round_trips() -> None:
    spec = {"K_st": {"min": 1, "max": 2}, "K_t": {"rel": 0.1, "tie": ["K_m"]}}
    b = UncertaintyBox.from_spec(spec)
    assert b.intervals[0] == Interval(name="K_st", lo=1.0, hi=2.0)
    absolute = b.to_spec()
    assert absolute["K_st"] == {"min": 1.0, "max": 2.0}
    assert absolute["K_t"]["tie"] == ["K_m"]
    assert UncertaintyBox.from_spec(absolute) == b


# --------------------------------------------------------------------------- sampling
@pytest.mark.parametrize("method", SAMPLERS)
def test_samples_lie_in_the_box_tied_equal_others_nominal(box, method) -> None:
    samples = box.sample(64, seed=7, method=method)
    assert len(samples) == 64
    assert all(isinstance(p, FlexibleLinkParams) for p in samples)
    for p in samples:
        for name, (lo, hi) in DEFAULT_BOUNDS_BY_HAND.items():
            assert lo - 1e-15 <= getattr(p, name) <= hi + 1e-15, name
        assert p.K_t == p.K_m
        for name in set(PARAM_NAMES) - UNCERTAIN:
            assert getattr(p, name) == ref.TABLE1_BY_HAND[name], name
    # The samples spread over the box (not all in a corner, not all equal): each uncertain
    # parameter's samples cover most of its interval.
    for name, (lo, hi) in DEFAULT_BOUNDS_BY_HAND.items():
        v = np.array([getattr(p, name) for p in samples])
        assert (v.max() - v.min()) > 0.8 * (hi - lo), name


def test_lhs_puts_one_sample_per_stratum(box) -> None:
    # Latin hypercube: with n samples, each of the n equal slices of every interval holds one.
    n = 16
    samples = box.sample(n, seed=3, method="lhs")
    for name, (lo, hi) in DEFAULT_BOUNDS_BY_HAND.items():
        u = (np.array([getattr(p, name) for p in samples]) - lo) / (hi - lo)
        strata = np.floor(np.clip(u, 0, 1 - 1e-12) * n).astype(int)
        assert sorted(strata.tolist()) == list(range(n)), name


@pytest.mark.parametrize("method", SAMPLERS)
def test_same_seed_same_samples_different_seed_different(box, method) -> None:
    a = box.sample(10, seed=11, method=method)
    b = box.sample(10, seed=11, method=method)
    c = box.sample(10, seed=12, method=method)
    assert a == b
    va = np.array([p.to_vector() for p in a])
    vc = np.array([p.to_vector() for p in c])
    assert not np.any(np.all(np.isclose(va, vc), axis=1))  # no sample repeats


def test_sobol_and_lhs_differ(box) -> None:
    assert box.sample(8, seed=1, method="sobol") != box.sample(8, seed=1, method="lhs")


def test_corners_add_the_vertices(box) -> None:
    n = 5
    samples = box.sample(n, seed=4, corners=True)
    d = box.dimension
    assert len(samples) == n + 2**d
    assert samples[:n] == box.sample(n, seed=4)
    # Vertices enumerated independently from the hand-typed bounds.
    names = list(DEFAULT_BOUNDS_BY_HAND)
    expected = set()
    for choice in itertools.product((0, 1), repeat=len(names)):
        expected.add(
            tuple(
                round(DEFAULT_BOUNDS_BY_HAND[nm][c], 12)
                for nm, c in zip(names, choice, strict=True)
            )
        )
    got = {tuple(round(getattr(p, nm), 12) for nm in names) for p in samples[n:]}
    assert got == expected
    assert all(p.K_t == p.K_m for p in samples[n:])
    assert samples[n:] == box.vertices()


def test_corners_only_with_zero_samples() -> None:
    b = UncertaintyBox.from_spec({"K_st": {"min": 1.0, "max": 2.0}, "B_eq": {"rel": 0.5}})
    pts = b.sample(0, corners=True)
    np.testing.assert_allclose(
        sorted((p.K_st, p.B_eq) for p in pts),
        sorted((k, bb) for k in (1.0, 2.0) for bb in (0.002, 0.006)),
    )


def test_at_unit_maps_the_unit_cube_linearly() -> None:
    b = UncertaintyBox.from_spec(
        {"K_st": {"min": 1.0, "max": 3.0}, "R_m": {"min": 2.0, "max": 4.0}}
    )
    (p,) = b.at_unit(np.array([0.25, 0.5]))
    assert (p.K_st, p.R_m) == pytest.approx((1.5, 3.0))
    assert p.J_hub == TABLE1.J_hub


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ({"K_stiff": {"rel": 0.1}}, r"uncertainty\.K_stiff: unknown parameter; known: m_link"),
        ({"K_t": {"rel": 0.1, "tie": ["K_mm"]}}, r"uncertainty\.K_mm: unknown parameter"),
        (
            {"K_st": {"min": 2.0, "max": 1.0}},
            r"uncertainty\.K_st: bounds must satisfy 0 < min < max",
        ),
        (
            {"K_st": {"min": 1.5, "max": 1.5}},
            r"uncertainty\.K_st: bounds must satisfy 0 < min < max",
        ),
        ({"B_eq": {"min": 0.0, "max": 0.01}}, r"uncertainty\.B_eq: bounds must satisfy 0 < min"),
        ({"B_eq": {"min": -0.01, "max": 0.01}}, r"uncertainty\.B_eq: bounds must satisfy 0 < min"),
        ({"B_eq": {"min": 0.001, "max": math.inf}}, r"uncertainty\.B_eq\.max: must be finite"),
        (
            {"R_m": {"rel": 0.0}},
            r"uncertainty\.R_m\.rel: (must be finite and in \(0, 1\)|expected a real), got 0",
        ),
        (
            {"R_m": {"rel": 1.0}},
            r"uncertainty\.R_m\.rel: (must be finite and in \(0, 1\)|expected a real), got 1",
        ),
        (
            {"R_m": {"rel": -0.1}},
            r"uncertainty\.R_m\.rel: (must be finite and in \(0, 1\)|expected a real)",
        ),
        (
            {"R_m": {"rel": True}},
            r"uncertainty\.R_m\.rel: (must be finite and in \(0, 1\)|expected a real)",
        ),
        (
            {"R_m": {"rel": "10%"}},
            r"uncertainty\.R_m\.rel: (must be finite and in \(0, 1\)|expected a real)",
        ),
        ({"R_m": {"rel": 0.1, "min": 2.0}}, r"uncertainty\.R_m: give either rel or min/max"),
        ({"R_m": {"rel": 0.1, "max": 3.0}}, r"uncertainty\.R_m: give either rel or min/max"),
        ({"R_m": {"min": 2.0}}, r"uncertainty\.R_m: expected both min and max"),
        ({"R_m": {"max": 2.0}}, r"uncertainty\.R_m: expected both min and max"),
        ({"R_m": {}}, r"uncertainty\.R_m: expected both min and max"),
        ({"R_m": {"min": "2", "max": 3.0}}, r"uncertainty\.R_m\.min: expected a real number"),
        ({"R_m": {"min": 2.0, "max": None}}, r"uncertainty\.R_m\.max: expected a real number"),
        ({"R_m": {"rel": 0.1, "width": 2}}, r"uncertainty\.R_m: unknown key\(s\) width"),
        ({"R_m": 0.1}, r"uncertainty\.R_m: expected a table"),
        ({"K_t": {"rel": 0.1, "tie": "K_m"}}, r"uncertainty\.K_t\.tie: expected a list"),
        (
            {"eta_m": {"min": 0.5, "max": 1.1}},
            r"uncertainty\.eta_m: an efficiency \(eta_m\) bound must be <= 1",
        ),
        ({"K_t": {"rel": 0.1, "tie": ["K_t"]}}, r"uncertainty\.K_t: appears more than once"),
        (
            {"K_t": {"rel": 0.1, "tie": ["K_m"]}, "K_m": {"rel": 0.1}},
            r"uncertainty\.K_m: appears more than once",
        ),
        (
            {"K_t": {"rel": 0.1, "tie": ["R_m"]}, "K_m": {"rel": 0.1, "tie": ["R_m"]}},
            r"uncertainty\.R_m: appears more than once",
        ),
        ({}, r"uncertainty: expected at least one uncertain parameter, got none"),
    ],
)
def test_bad_specs_are_refused_naming_the_field(spec, match) -> None:
    with pytest.raises(ConfigError, match=match):
        UncertaintyBox.from_spec(spec)


def test_empty_box_refused_directly() -> None:
    with pytest.raises(ConfigError, match=r"expected at least one uncertain parameter"):
        UncertaintyBox(nominal=TABLE1, intervals=())


def test_interval_bounds_checked_by_the_box() -> None:
    with pytest.raises(ConfigError, match=r"uncertainty\.K_st: bounds must satisfy 0 < min < max"):
        UncertaintyBox(nominal=TABLE1, intervals=(Interval(name="K_st", lo=2.0, hi=1.0),))
    with pytest.raises(ConfigError, match=r"uncertainty\.K_st: bounds must satisfy"):
        UncertaintyBox(nominal=TABLE1, intervals=(Interval(name="K_st", lo=math.nan, hi=1.0),))


@pytest.mark.parametrize("n", [0, -1, 2.5, True, "4"])
def test_bad_scenario_counts_are_refused(box, n) -> None:
    with pytest.raises(ConfigError, match=r"scenarios: expected a whole number >= 1, got"):
        box.sample(n)


def test_unknown_sampler_is_refused(box) -> None:
    with pytest.raises(ConfigError, match=r"sampler: expected one of sobol, lhs, got 'halton'"):
        box.sample(4, method="halton")


def test_efficiency_cap_applies_to_tied_parameters() -> None:
    with pytest.raises(
        ConfigError, match=r"uncertainty\.R_m: an efficiency \(eta_m\) bound must be <= 1"
    ):
        UncertaintyBox.from_spec({"R_m": {"min": 0.5, "max": 2.0, "tie": ["eta_m"]}})


def test_default_spec_constant_is_the_default_box() -> None:
    assert UncertaintyBox.from_spec(DEFAULT_BOX_SPEC) == UncertaintyBox.default()


def test_scenarios_carry_the_loop_quantities_of_the_same_points(box) -> None:
    scen = box.sample_scenarios(16, seed=3)
    params = box.sample(16, seed=3)
    assert [s.params for s in scen] == params
    assert all(0.005 <= s.modal_damping <= 0.02 for s in scen)
    assert all(0.95 <= s.gauge_gain <= 1.05 for s in scen)
    assert len({s.modal_damping for s in scen}) == 16
    corners = box.vertex_scenarios()
    assert len(corners) == 2**11
    assert {s.modal_damping for s in corners} == {0.005, 0.02}


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ({"modal_damping": {"min": 0.0, "max": 0.3}}, r"uncertainty.modal_damping: the range"),
        ({"modal_damping": {"min": -0.1, "max": 0.1}}, r"uncertainty.modal_damping: bounds"),
        ({"gauge_gain": {"min": 0.0, "max": 1.1}}, r"uncertainty.gauge_gain: bounds"),
        ({"gauge_gain": {"rel": 0.1, "tie": ["K_m"]}}, r"gauge_gain.tie: a loop quantity"),
    ],
)
def test_bad_loop_ranges_are_refused(spec, match) -> None:
    with pytest.raises(ConfigError, match=match):
        UncertaintyBox.from_spec(spec)
