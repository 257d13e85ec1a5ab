"""Tests of the sensor models (plant/sensors.py) and the derivative filter
(tuner/control/sampled_law.py).

Closed forms: the encoder step is 2 pi / 4096, the gauge reads 1 V per inch of tip deflection
(Appendix A: alpha = 0.0254 V / L), the ADC code is 20 V / 2^12. The Tustin derivative filter
is checked against scipy's bilinear discretisation, for a DC gain of exactly 0 and for
derivative behaviour (|H| = omega, phase +90 deg) well below the cut-off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from _shared import TABLE1

from plant.errors import ConfigError
from plant.parameters import INCH
from plant.sensors import (
    ENCODER_COUNTS_PER_REV,
    Sensors,
    SensorSpec,
    alpha_to_gauge_volts,
    counts_to_theta,
    encoder_resolution,
    gauge_volts_to_alpha,
    theta_to_counts,
)
from tuner.control.sampled_law import DerivativeFilter

L = TABLE1.L_link
Q = 2 * math.pi / 4096


# --- encoder --------------------------------------------------------------------------------


def test_encoder_step_is_2pi_over_4096():
    assert ENCODER_COUNTS_PER_REV == 4096
    assert encoder_resolution() == pytest.approx(Q, rel=1e-15)
    assert counts_to_theta(1) == pytest.approx(Q, rel=1e-15)
    assert counts_to_theta(4096) == pytest.approx(2 * math.pi, rel=1e-15)
    assert counts_to_theta(-7) == pytest.approx(-7 * Q, rel=1e-15)


def test_encoder_quantisation_error_is_at_most_half_a_count():
    theta = np.linspace(-3.0, 3.0, 20001)
    counts = np.array([theta_to_counts(t) for t in theta])
    err = np.array([counts_to_theta(c) for c in counts]) - theta
    assert np.max(np.abs(err)) <= Q / 2 * (1 + 1e-12)
    # The reading moves in steps of exactly one count.
    steps = np.diff(counts)
    assert set(np.unique(steps)) <= {0, 1}
    # Transitions sit half a count from each code: floor(theta / q + 1/2).
    assert theta_to_counts(0.49 * Q) == 0
    assert theta_to_counts(0.51 * Q) == 1
    assert theta_to_counts(-0.51 * Q) == -1


def test_encoder_other_resolution():
    assert encoder_resolution(1024) == pytest.approx(2 * math.pi / 1024)
    assert theta_to_counts(math.pi, 1024) == 512


# --- strain gauge (Appendix A) -------------------------------------------------------------------


def test_gauge_reads_one_volt_per_inch_of_tip_deflection():
    # A tip deflection of one inch is alpha = 0.0254 / L.
    alpha_one_inch = INCH / L
    assert alpha_to_gauge_volts(alpha_one_inch, L) == pytest.approx(1.0, rel=1e-15)
    assert gauge_volts_to_alpha(1.0, L) == pytest.approx(0.0254 / L, rel=1e-15)
    assert gauge_volts_to_alpha(-2.5, L) == pytest.approx(-2.5 * 0.0254 / L, rel=1e-15)
    # Round trip.
    for a in (-0.3, 0.0, 0.01, 0.2):
        assert gauge_volts_to_alpha(alpha_to_gauge_volts(a, L), L) == pytest.approx(a, abs=1e-15)
    # A mis-calibrated gauge (2 V per inch) halves the angle of a given voltage.
    assert gauge_volts_to_alpha(1.0, L, v_per_inch=2.0) == pytest.approx(0.5 * 0.0254 / L)


def test_ideal_sensors_return_the_true_angles():
    s = Sensors(SensorSpec.ideal(), L)
    assert SensorSpec.ideal().is_ideal
    r = s.read(0.123456, -0.654321)
    assert r.alpha == pytest.approx(0.123456, rel=1e-14)
    assert r.theta == -0.654321
    assert r.encoder_counts == theta_to_counts(-0.654321)


def test_default_sensors_quantise_both_channels():
    spec = SensorSpec(gauge_noise_V=0.0)
    assert spec.adc_lsb_V == pytest.approx(20.0 / 4096)
    s = Sensors(spec, L)
    r = s.read(0.05, 0.3)
    assert r.theta == pytest.approx(round(0.3 / Q) * Q, rel=1e-14)
    assert r.gauge_volts / spec.adc_lsb_V == pytest.approx(round(r.gauge_volts / spec.adc_lsb_V))
    assert abs(r.gauge_volts - alpha_to_gauge_volts(0.05, L)) <= spec.adc_lsb_V / 2 + 1e-15
    assert r.alpha == pytest.approx(gauge_volts_to_alpha(r.gauge_volts, L))
    # The ADC clips at its range.
    big = s.read(20 * INCH / L, 0.0)  # 20 inch -> 20 V, beyond +-10 V
    assert big.gauge_volts == pytest.approx(10.0 - spec.adc_lsb_V)


def test_gauge_gain_error_offset_and_seeded_noise():
    spec = SensorSpec(adc_bits=None, gauge_noise_V=0.0, gauge_gain_error=0.05, gauge_offset_V=0.01)
    r = Sensors(spec, L).read(0.1, 0.0)
    assert r.gauge_volts == pytest.approx(1.05 * alpha_to_gauge_volts(0.1, L) + 0.01)
    noisy = SensorSpec(adc_bits=None, gauge_noise_V=0.002)
    a = Sensors(noisy, L, seed=3)
    b = Sensors(noisy, L, seed=3)
    va = np.array([a.read(0.0, 0.0).gauge_volts for _ in range(4000)])
    vb = np.array([b.read(0.0, 0.0).gauge_volts for _ in range(4000)])
    np.testing.assert_array_equal(va, vb)
    assert np.std(va) == pytest.approx(0.002, rel=0.05)
    a.reset()
    assert a.read(0.0, 0.0).gauge_volts == va[0]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"counts_per_rev": 0}, "counts_per_rev: expected a whole number between 1 and"),
        ({"counts_per_rev": 4096.0}, "counts_per_rev: expected a whole number"),
        ({"adc_bits": 40}, "adc_bits: expected a whole number between 1 and 32"),
        ({"adc_range_V": 0.0}, "adc_range_V: must be finite and > 0"),
        ({"gauge_noise_V": -1e-3}, "gauge_noise_V: must be finite and >= 0"),
        ({"gauge_gain_error": -1.0}, "gauge_gain_error: must be > -1"),
        ({"gauge_offset_V": math.inf}, "gauge_offset_V: must be finite"),
    ],
)
def test_sensor_spec_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SensorSpec(**kwargs)


def test_sensors_errors():
    with pytest.raises(ConfigError, match="spec: expected a SensorSpec"):
        Sensors({}, L)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="L_link: must be finite and > 0"):
        Sensors(SensorSpec(), 0.0)


# --- derivative filter ---------------------------------------------------------------------------

DT = 1e-3
WC = 2 * math.pi * 50
ZETA = 0.9


def test_filter_coefficients_match_scipy_bilinear():
    f = DerivativeFilter(DT, WC, ZETA)
    num, den, _ = scipy.signal.cont2discrete(
        ([WC**2, 0.0], [1.0, 2 * ZETA * WC, WC**2]), DT, method="bilinear"
    )
    num = np.ravel(num) / den[0]
    den = np.ravel(den) / den[0]
    np.testing.assert_allclose(f.b, num, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(f.a, den, rtol=1e-12, atol=1e-12)


def test_filter_has_zero_dc_gain():
    f = DerivativeFilter(DT, WC, ZETA)
    assert abs(f.frequency_response(np.array([0.0]))[0]) < 1e-12
    assert abs(np.sum(f.b)) < 1e-12  # H(z = 1) = sum(b) / sum(a) = 0
    f.reset(0.7)  # at rest on a constant: output stays exactly 0
    out = [f.step(0.7) for _ in range(500)]
    assert max(abs(v) for v in out) < 1e-12


def test_filter_is_a_derivative_below_the_cutoff():
    f = DerivativeFilter(DT, WC, ZETA)
    for hz in (0.5, 1.0, 2.0):
        w = 2 * math.pi * hz
        h = f.frequency_response(np.array([w]))[0]
        # |H| = w (1 + O((w/wc)^2)), phase = 90 deg - 2 zeta w / wc.
        assert abs(h) / w == pytest.approx(1.0, rel=5 * (w / WC) ** 2)
        assert math.degrees(np.angle(h)) == pytest.approx(
            90.0 - math.degrees(2 * ZETA * w / WC), abs=0.05
        )
    # Time domain: a ramp of slope 3 rad/s is estimated as 3 rad/s once the filter settles
    # (time constant ~ 1 / (zeta wc) = 3.5 ms).
    f.reset(0.0)
    est = [f.step(3.0 * k * DT) for k in range(200)]
    assert est[-1] == pytest.approx(3.0, rel=1e-9)
    # Above the cut-off the gain rolls off (wc^2 / w) instead of growing.
    mags = np.abs(f.frequency_response(np.array([WC, 3 * WC, 6 * WC])))
    assert mags[0] > mags[1] > mags[2]
    assert mags[2] < 0.3 * 6 * WC


def test_filter_errors():
    with pytest.raises(ConfigError, match="Nyquist"):
        DerivativeFilter(1e-2, 2 * math.pi * 60)  # Nyquist is 314 rad/s at 100 Hz
    with pytest.raises(ConfigError, match="dt: must be finite and > 0"):
        DerivativeFilter(0.0)
    with pytest.raises(ConfigError, match="filter damping: must be finite and > 0"):
        DerivativeFilter(DT, WC, 0.0)
    with pytest.raises(ConfigError, match="filter cutoff: must be finite and > 0"):
        DerivativeFilter(DT, -1.0)
