"""Tests of the step-response metrics (tuner/sim/metrics.py, docs/design.md section 3).

Every expected number comes from a closed form or an independent computation, never from the
code under test:

- first-order step y = s (1 - exp(-t/tau)): settling time tau ln(50) (2% band), no overshoot,
  IAE = |s| tau, ISE = s^2 tau / 2, ITAE = |s| tau^2;
- under-damped second order y = 1 - exp(-z w t) (cos(wd t) + z / sqrt(1 - z^2) sin(wd t)):
  overshoot 100 exp(-pi z / sqrt(1 - z^2)), ISE = (1 + 4 z^2) / (4 z w), settling time = last
  crossing of the 2% band found by scipy.optimize.brentq on the analytic expression;
- hand-made records for the band edges, the deflection, the voltage metrics and every
  documented ConfigError.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize
from _shared import V_MAX
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.errors import ConfigError
from tuner.sim.metrics import (
    DEFAULT_SETTLE_HOLD_S,
    METRIC_NAMES,
    StepMetrics,
    settling_time,
    step_metrics,
    step_metrics_batch,
)


def _metrics(
    t, tip, theta_d, *, alpha=None, v_cmd=None, v_max=V_MAX, band=0.02, **kwargs
) -> StepMetrics:
    t = np.asarray(t, dtype=float)
    zeros = np.zeros_like(t)
    return step_metrics(
        t,
        tip,
        theta_d,
        alpha=zeros if alpha is None else alpha,
        v_cmd=zeros if v_cmd is None else v_cmd,
        v_max=v_max,
        band=band,
        **kwargs,
    )


# --------------------------------------------------------------------------- first order
TAU = 0.37
FO_DT = 1e-4
# 40 time constants: the tails exp(-40) ~ 4e-18 of the integrals are far below tolerance.
FO_T = np.arange(0.0, 40 * TAU + FO_DT / 2, FO_DT)
# Trapezoid error on this grid is ~ (dt/tau)^2 / 12 ~ 6e-9 relative.
INTEGRAL_RTOL = 1e-6


@pytest.mark.parametrize("s", [1.0, math.radians(50.0), -0.7, -math.radians(50.0)])
def test_first_order_step_closed_forms(s: float) -> None:
    y = s * (1.0 - np.exp(-FO_T / TAU))
    m = _metrics(FO_T, y, s)

    # |y - s| = |s| exp(-t/tau) <= 0.02 |s|  <=>  t >= tau ln(50)
    t_settle = TAU * math.log(50.0)
    assert t_settle <= m.settling_time_s <= t_settle + FO_DT + 1e-12
    assert m.overshoot_pct == 0.0
    assert m.iae == pytest.approx(abs(s) * TAU, rel=INTEGRAL_RTOL)
    assert m.ise == pytest.approx(s**2 * TAU / 2.0, rel=INTEGRAL_RTOL)
    assert m.itae == pytest.approx(abs(s) * TAU**2, rel=INTEGRAL_RTOL)


@pytest.mark.parametrize("band", [0.01, 0.05, 0.1])
def test_first_order_settling_time_other_bands(band: float) -> None:
    y = 2.0 * (1.0 - np.exp(-FO_T / TAU))
    m = _metrics(FO_T, y, 2.0, band=band)
    t_settle = TAU * math.log(1.0 / band)
    assert t_settle <= m.settling_time_s <= t_settle + FO_DT + 1e-12


# --------------------------------------------------------------------------- second order
def _second_order_error(t: np.ndarray | float, z: float, w: float) -> np.ndarray | float:
    """e = y - 1 of the unit step response of w^2 / (s^2 + 2 z w s + w^2)."""
    wd = w * math.sqrt(1.0 - z**2)
    return -np.exp(-z * w * t) * (np.cos(wd * t) + z / math.sqrt(1.0 - z**2) * np.sin(wd * t))


def _second_order_grid(z: float, w: float) -> tuple[np.ndarray, float]:
    wd = w * math.sqrt(1.0 - z**2)
    dt = (2 * math.pi / wd) / 2000.0  # 2000 samples per damped period
    t_end = 40.0 / (z * w)  # envelope exp(-40): the ISE tail is negligible
    return np.arange(0.0, t_end + dt / 2, dt), dt


def _last_band_crossing(z: float, w: float, band: float, t_end: float) -> float:
    """Last time |e(t)| = band, by a dense scan (10x the record grid) and brentq."""
    wd = w * math.sqrt(1.0 - z**2)
    scan = np.linspace(0.0, t_end, round(t_end / ((2 * math.pi / wd) / 20000.0)) + 1)

    def g(t: float) -> float:
        return abs(_second_order_error(t, z, w)) - band

    outside = np.flatnonzero(np.abs(_second_order_error(scan, z, w)) > band)
    k = outside[-1]
    return scipy.optimize.brentq(g, scan[k], scan[k + 1], xtol=1e-14, rtol=1e-14)


SECOND_ORDER_CASES = [(0.1, 2.0), (0.2, 10.0), (0.3, 5.0), (0.45, 12.5), (0.6, 3.0), (0.75, 8.0)]


@pytest.mark.parametrize(("z", "w"), SECOND_ORDER_CASES)
@pytest.mark.parametrize("s", [1.0, -2.5])
def test_second_order_step_closed_forms(z: float, w: float, s: float) -> None:
    t, dt = _second_order_grid(z, w)
    e_unit = _second_order_error(t, z, w)
    tip = s * (1.0 + e_unit)
    m = _metrics(t, tip, s)

    # Peak of the unit response at t = pi / wd: 1 + exp(-pi z / sqrt(1 - z^2)). The sampled
    # maximum misses the peak by at most ~ y''(t_p) dt^2 / 2, i.e. < 1e-5 % here.
    overshoot = 100.0 * math.exp(-math.pi * z / math.sqrt(1.0 - z**2))
    assert m.overshoot_pct == pytest.approx(overshoot, abs=1e-4)
    assert m.overshoot_pct <= overshoot + 1e-9  # a sample cannot exceed the true peak

    # ISE of the unit step response: (1 + 4 z^2) / (4 z w); scales with s^2.
    assert m.ise == pytest.approx(s**2 * (1 + 4 * z**2) / (4 * z * w), rel=1e-5)

    t_cross = _last_band_crossing(z, w, 0.02, float(t[-1]))
    assert t_cross <= m.settling_time_s <= t_cross + dt + 1e-12


def test_second_order_settling_is_the_last_crossing_not_the_first() -> None:
    # z = 0.1: the response enters the 2% band many times before it stays; the settling time
    # must be the last exit, far later than the first entry.
    z, w = 0.1, 2.0
    t, _ = _second_order_grid(z, w)
    m = _metrics(t, 1.0 + _second_order_error(t, z, w), 1.0)
    first_entry = t[np.argmax(np.abs(_second_order_error(t, z, w)) <= 0.02)]
    assert m.settling_time_s > 5 * first_entry
    # The envelope bound: after ln(50 / sqrt(1 - z^2)) / (z w) the response is inside.
    assert m.settling_time_s <= math.log(50.0 / math.sqrt(1 - z**2)) / (z * w)


# --------------------------------------------------------------------------- band edges
def test_record_ending_outside_the_band_is_not_settled() -> None:
    t = np.linspace(0.0, 1.0, 101)
    tip = np.minimum(t, 0.5)  # stops at 0.5 of a unit step: never within 2%
    m = _metrics(t, tip, 1.0)
    assert m.settling_time_s == math.inf
    # Inside for a long time, but the very last sample leaves the band: still inf.
    tip2 = np.ones_like(t)
    tip2[-1] = 1.03
    assert _metrics(t, tip2, 1.0).settling_time_s == math.inf


def test_record_always_inside_settles_at_first_sample() -> None:
    t = np.linspace(2.5, 3.5, 11)  # a record that does not start at 0
    tip = 1.0 + 0.019 * np.cos(7 * t)
    assert _metrics(t, tip, 1.0).settling_time_s == 2.5
    assert settling_time(t, tip, 1.0, 0.02) == 2.5


def test_settling_time_band_edge_counts_as_inside() -> None:
    # |y - target| <= tolerance is inside (exactly representable numbers). No hold here:
    # this checks the band edge, and settling at the last sample is held for 0 s.
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    y = np.array([0.0, 2.0, 1.5, 0.5, 1.25])
    assert settling_time(t, y, 1.0, 0.5, settle_hold_s=0.0) == 2.0  # t=1 last outside
    assert settling_time(t, y, 1.0, 1.0, settle_hold_s=0.0) == 0.0
    assert settling_time(t, y, 1.0, 0.25, settle_hold_s=0.0) == 4.0  # 0.5 at t=3 is outside
    assert settling_time(t, y, 1.0, 0.1, settle_hold_s=0.0) == math.inf
    # With the default 0.5 s hold, settling at the very last sample does not count.
    assert settling_time(t, y, 1.0, 0.5) == 2.0
    assert settling_time(t, y, 1.0, 0.25) == math.inf


def test_diverged_record_is_not_settled() -> None:
    t = np.linspace(0.0, 1.0, 11)
    tip = np.ones_like(t)
    tip[-3:] = np.nan  # a simulation that blew up
    m = _metrics(t, tip, 1.0)
    assert m.settling_time_s == math.inf
    assert not m.overshoot_pct < 1e9  # never a number that looks good


def test_overshoot_of_a_negative_step_uses_the_sign() -> None:
    t = np.linspace(0.0, 1.0, 5)
    tip = np.array([0.0, -1.0, -1.25, -0.9, -1.0])  # 25% beyond a -1 step
    m = _metrics(t, tip, -1.0)
    assert m.overshoot_pct == pytest.approx(25.0, abs=1e-12)
    # Excursions to the "wrong" side (positive here) are undershoot, not overshoot.
    tip2 = np.array([0.0, 0.5, -0.5, -0.9, -1.0])
    assert _metrics(t, tip2, -1.0).overshoot_pct == 0.0


# --------------------------------------------------------------------------- the hold rule
# A decaying oscillation y = 1 - exp(-SIGMA t) cos(OMEGA t) (y(0) = 0): its envelope reaches
# the 2 % band at ln(50) / SIGMA = 3.91 s; the last exit from the band is found on the
# analytic expression (dense scan, then brentq), independently of the code under test.
SIGMA, OMEGA = 1.0, 2 * math.pi * 5.0
HOLD_DT = 1e-4


def _decaying_error(t):
    return -np.exp(-SIGMA * t) * np.cos(OMEGA * t)


def _decaying_last_exit(band: float = 0.02) -> float:
    scan = np.linspace(0.0, 6.0, 600_001)
    outside = np.flatnonzero(np.abs(_decaying_error(scan)) > band)
    k = outside[-1]
    return scipy.optimize.brentq(
        lambda x: abs(_decaying_error(x)) - band, scan[k], scan[k + 1], xtol=1e-14
    )


def _decaying_record(inside_for: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The oscillation up to ``inside_for`` seconds after its last exit from the band."""
    t_exit = _decaying_last_exit()
    t = np.arange(0.0, t_exit + inside_for + HOLD_DT / 2, HOLD_DT)
    return t, 1.0 + _decaying_error(t), t_exit


def test_record_inside_only_for_its_last_fraction_of_a_second_is_not_settled() -> None:
    t, tip, t_exit = _decaying_record(0.2)
    assert t[-1] - t_exit == pytest.approx(0.2, abs=HOLD_DT)
    assert DEFAULT_SETTLE_HOLD_S == 0.5
    assert _metrics(t, tip, 1.0).settling_time_s == math.inf  # default hold 0.5 s
    assert _metrics(t, tip, 1.0, settle_hold_s=0.5).settling_time_s == math.inf
    assert settling_time(t, tip, 1.0, 0.02) == math.inf
    # The same record with a 0.1 s hold settles at the analytic last exit.
    m = _metrics(t, tip, 1.0, settle_hold_s=0.1)
    assert t_exit <= m.settling_time_s <= t_exit + HOLD_DT + 1e-12
    # The hold is measured from the settling time to the last sample: 0.19 s is enough
    # here, 0.21 s is not.
    assert math.isfinite(_metrics(t, tip, 1.0, settle_hold_s=0.19).settling_time_s)
    assert _metrics(t, tip, 1.0, settle_hold_s=0.21).settling_time_s == math.inf
    # The other metrics do not depend on the hold.
    a = _metrics(t, tip, 1.0, settle_hold_s=0.1).to_dict()
    b = _metrics(t, tip, 1.0).to_dict()
    assert {k: v for k, v in a.items() if k != "settling_time_s"} == {
        k: v for k, v in b.items() if k != "settling_time_s"
    }


def test_decaying_oscillation_held_long_enough_settles_at_the_last_exit() -> None:
    t, tip, t_exit = _decaying_record(0.6)
    m = _metrics(t, tip, 1.0)
    assert t_exit <= m.settling_time_s <= t_exit + HOLD_DT + 1e-12


def test_first_order_settles_at_the_analytic_time_once_held() -> None:
    # y = 1 - exp(-t / tau) enters the band for good at tau ln(50).
    t_settle = TAU * math.log(50.0)
    for extra, settled in ((0.6, True), (0.4, False)):
        t = np.arange(0.0, t_settle + extra + FO_DT / 2, FO_DT)
        m = _metrics(t, 1.0 - np.exp(-t / TAU), 1.0)
        if settled:
            assert t_settle <= m.settling_time_s <= t_settle + FO_DT + 1e-12
        else:
            assert m.settling_time_s == math.inf


def test_hold_of_zero_is_the_plain_last_exit_rule() -> None:
    t = np.linspace(0.0, 1.0, 101)
    tip = np.ones_like(t)
    tip[-2] = 1.05  # the second-last sample is outside: settles at the last sample
    assert _metrics(t, tip, 1.0, settle_hold_s=0.0).settling_time_s == 1.0
    assert _metrics(t, tip, 1.0).settling_time_s == math.inf


def test_record_shorter_than_the_hold_is_not_settled_even_if_always_inside() -> None:
    t = np.linspace(0.0, 0.4, 41)
    tip = np.ones_like(t)
    assert _metrics(t, tip, 1.0).settling_time_s == math.inf
    assert _metrics(t, tip, 1.0, settle_hold_s=0.4).settling_time_s == 0.0


def test_batch_applies_the_hold_row_by_row() -> None:
    t, tip, t_exit = _decaying_record(0.3)
    tips = np.stack([tip, np.ones_like(tip)])
    zeros = np.zeros_like(tips)
    rows = step_metrics_batch(t, tips, 1.0, alpha=zeros, v_cmd=zeros, v_max=V_MAX)
    ts = rows[:, METRIC_NAMES.index("settling_time_s")]
    assert ts[0] == math.inf and ts[1] == 0.0
    rows = step_metrics_batch(
        t, tips, 1.0, alpha=zeros, v_cmd=zeros, v_max=V_MAX, settle_hold_s=0.25
    )
    ts = rows[:, METRIC_NAMES.index("settling_time_s")]
    assert t_exit <= ts[0] <= t_exit + HOLD_DT + 1e-12 and ts[1] == 0.0


# --------------------------------------------------------------------------- deflection, voltage
def test_peak_tip_deflection_is_degrees_of_max_abs_alpha() -> None:
    t = np.linspace(0.0, 1.0, 6)
    alpha = np.array([0.0, 0.1, -0.3, 0.25, -0.05, 0.0])  # the largest |alpha| is negative
    m = _metrics(t, np.ones_like(t), 1.0, alpha=alpha)
    assert m.peak_tip_deflection_deg == pytest.approx(0.3 * 180.0 / math.pi, rel=1e-15)


def test_saturated_fraction_counts_strictly_above_the_limit_and_peak_command() -> None:
    t = np.linspace(0.0, 1.0, 8)
    v_cmd = np.array([0.0, 4.2, -4.2, 4.2000001, -5.0, 3.0, 4.19, -4.3])
    m = _metrics(t, np.ones_like(t), 1.0, v_cmd=v_cmd, v_max=4.2)
    assert m.saturated_fraction == pytest.approx(3 / 8, abs=0)  # 4.2000001, -5.0, -4.3
    assert m.peak_command_V == 5.0
    assert _metrics(t, np.ones_like(t), 1.0, v_cmd=v_cmd, v_max=10.0).saturated_fraction == 0.0


def test_metric_names_and_to_dict() -> None:
    t = np.linspace(0.0, 1.0, 3)
    d = _metrics(t, np.ones_like(t), 1.0).to_dict()
    assert tuple(d) == METRIC_NAMES
    assert set(METRIC_NAMES) == {
        "settling_time_s",
        "overshoot_pct",
        "peak_tip_deflection_deg",
        "peak_command_V",
        "saturated_fraction",
        "iae",
        "ise",
        "itae",
    }


@settings(max_examples=40, deadline=None)
@given(
    scale=st.floats(min_value=1e-3, max_value=1e3),
    negative=st.booleans(),
    z=st.floats(min_value=0.15, max_value=0.9),
)
def test_metrics_scale_with_the_step(scale: float, negative: bool, z: float) -> None:
    """A step k times larger (or mirrored) has the same settling time and overshoot, IAE and
    ITAE k times larger, ISE k^2 times larger."""
    t = np.linspace(0.0, 20.0, 4001)
    e = _second_order_error(t, z, 2.0)
    ref = _metrics(t, 1.0 + e, 1.0)
    s = -scale if negative else scale
    m = _metrics(t, s * (1.0 + e), s)
    # Rounding of s * (1 + e) - s may move a band-edge sample: allow one grid step.
    assert m.settling_time_s == pytest.approx(ref.settling_time_s, abs=t[1] - t[0] + 1e-12)
    assert m.overshoot_pct == pytest.approx(ref.overshoot_pct, rel=1e-9, abs=1e-9)
    assert m.iae == pytest.approx(scale * ref.iae, rel=1e-9)
    assert m.itae == pytest.approx(scale * ref.itae, rel=1e-9)
    assert m.ise == pytest.approx(scale**2 * ref.ise, rel=1e-9)


# --------------------------------------------------------------------------- errors
GOOD_T = np.linspace(0.0, 1.0, 5)


@pytest.mark.parametrize(
    ("t", "tip", "alpha", "v_cmd"),
    [
        (GOOD_T, np.ones(4), np.zeros(5), np.zeros(5)),
        (GOOD_T, np.ones(5), np.zeros(6), np.zeros(5)),
        (GOOD_T, np.ones(5), np.zeros(5), np.zeros(3)),
        (GOOD_T, np.ones((5, 1)), np.zeros(5), np.zeros(5)),
        (np.array([0.0]), np.ones(1), np.zeros(1), np.zeros(1)),
        (np.array([]), np.ones(0), np.zeros(0), np.zeros(0)),
    ],
    ids=["tip-short", "alpha-long", "v_cmd-short", "tip-2d", "length-1", "empty"],
)
def test_mismatched_or_short_records_are_refused(t, tip, alpha, v_cmd) -> None:
    with pytest.raises(ConfigError, match=r"record: expected t, tip, alpha, v_cmd of one length"):
        step_metrics(t, tip, 1.0, alpha=alpha, v_cmd=v_cmd, v_max=V_MAX)


@pytest.mark.parametrize(
    "t", [[0.0, 1.0, 1.0, 2.0, 3.0], [0.0, 1.0, 0.5, 2.0, 3.0], [3.0, 2.0, 1.0, 0.5, 0.0]]
)
def test_non_increasing_times_are_refused(t) -> None:
    with pytest.raises(ConfigError, match=r"t: sample times must be strictly increasing"):
        _metrics(t, np.ones(5), 1.0)


@pytest.mark.parametrize("theta_d", [0.0, -0.0, math.nan, math.inf, -math.inf])
def test_bad_step_is_refused(theta_d: float) -> None:
    with pytest.raises(ConfigError, match=r"theta_d: must be a finite non-zero step"):
        _metrics(GOOD_T, np.ones(5), theta_d)


@pytest.mark.parametrize("v_max", [0.0, -4.2, math.nan, math.inf])
def test_bad_voltage_limit_is_refused(v_max: float) -> None:
    with pytest.raises(ConfigError, match=r"v_max: must be finite and > 0"):
        _metrics(GOOD_T, np.ones(5), 1.0, v_max=v_max)


@pytest.mark.parametrize("band", [0.0, 1.0, -0.02, 1.5, math.nan])
def test_band_outside_unit_interval_is_refused(band: float) -> None:
    with pytest.raises(ConfigError, match=r"band: must be in \(0, 1\)"):
        _metrics(GOOD_T, np.ones(5), 1.0, band=band)


def test_config_error_is_a_value_error() -> None:
    # Callers that only know the built-ins can still catch the refusal.
    with pytest.raises(ValueError, match="band"):
        _metrics(GOOD_T, np.ones(5), 1.0, band=2.0)


@pytest.mark.parametrize("hold", [-0.1, math.nan, math.inf, -math.inf])
def test_bad_settle_hold_is_refused(hold: float) -> None:
    with pytest.raises(ConfigError, match=r"^settle_hold_s: must be finite and >= 0, got"):
        _metrics(GOOD_T, np.ones(5), 1.0, settle_hold_s=hold)
    zeros = np.zeros((1, 5))
    with pytest.raises(ConfigError, match=r"^settle_hold_s: must be finite and >= 0, got"):
        step_metrics_batch(
            GOOD_T, np.ones((1, 5)), 1.0, alpha=zeros, v_cmd=zeros, v_max=V_MAX, settle_hold_s=hold
        )
    with pytest.raises(ConfigError, match=r"^settle_hold_s: must be finite and >= 0, got"):
        settling_time(GOOD_T, np.ones(5), 1.0, 0.02, settle_hold_s=hold)


@pytest.mark.parametrize("hold", ["0.5", None, True, [0.5]])
def test_non_numeric_settle_hold_is_refused(hold) -> None:
    with pytest.raises(ConfigError, match=r"^settle_hold_s: expected a real number, got"):
        _metrics(GOOD_T, np.ones(5), 1.0, settle_hold_s=hold)


def test_settle_hold_error_is_one_line() -> None:
    with pytest.raises(ConfigError) as info:
        _metrics(GOOD_T, np.ones(5), 1.0, settle_hold_s=-1.0)
    assert "\n" not in str(info.value)


def test_batch_integrals_equal_numpy_trapezoid_on_a_non_uniform_grid() -> None:
    """iae, ise, itae of step_metrics_batch (one product with trapezoid weights) against
    numpy's own trapezoid rule, on a non-uniform grid, with a blown-up record."""
    rng = np.random.default_rng(5)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(5e-4, 2e-3, 2999))])
    tip = 0.8 * (1 - np.exp(-t / rng.uniform(0.1, 0.5, (6, 1)))) + 0.01 * rng.standard_normal(
        (6, t.size)
    )
    tip[5, 1000:] = np.inf
    zero = np.zeros_like(tip)
    rows = step_metrics_batch(t, tip, 0.8, alpha=zero, v_cmd=zero, v_max=V_MAX)
    names = list(METRIC_NAMES)
    err = tip - 0.8
    with np.errstate(invalid="ignore"):
        for name, y in (("iae", np.abs(err)), ("ise", err**2), ("itae", t * np.abs(err))):
            ref = np.trapezoid(y, t, axis=1)
            got = rows[:, names.index(name)]
            np.testing.assert_allclose(got[:5], ref[:5], rtol=1e-12, atol=0)
            assert got[5] == ref[5] == math.inf


@pytest.mark.parametrize("samples", [4001, 9000, 20001])
def test_batch_metrics_of_a_record_do_not_depend_on_the_records_beside_it(samples: int) -> None:
    """The same record gives the same metrics to the last bit whether it comes alone, in a
    batch of 7 or of 64 (a Monte Carlo's result must not depend on its chunking; records
    longer than numpy's einsum buffer, 8192, were split where the batch put them)."""
    rng = np.random.default_rng(5)
    t = np.arange(samples) * 1e-3
    tip = 0.8 + 0.1 * rng.standard_normal((64, samples))
    alpha = 0.01 * rng.standard_normal((64, samples))
    v = rng.standard_normal((64, samples))

    def rows(sl: slice) -> np.ndarray:
        return step_metrics_batch(t, tip[sl], 0.8, alpha=alpha[sl], v_cmd=v[sl], v_max=V_MAX)

    whole = rows(slice(0, 64))
    for size in (1, 7):
        parts = np.vstack([rows(slice(i, min(i + size, 64))) for i in range(0, 64, size)])
        np.testing.assert_array_equal(parts, whole)
