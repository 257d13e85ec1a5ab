"""Sensors of the SRV02 + flexible link, and the velocity estimate the real rig must use.

The rig measures two things (docs/hardware.md):

- the hub angle theta by an incremental encoder, 1024 lines = 4096 counts per revolution in
  quadrature, zeroed when the run starts: theta = counts * 2 pi / 4096;
- the tip deflection by a strain gauge near the clamp, calibrated (Appendix A of the paper)
  to read 1 V per inch of tip deflection, so with the deflection D = L alpha (alpha = D / L,
  text before eq. 28) the gauge reads V = L alpha / 0.0254 and alpha = 0.0254 V / L.
  The gauge voltage is sampled by the board's ADC (Q2-USB: 12 bit over +-10 V), so it is
  quantised, it carries noise, and a mis-set gain potentiometer scales it.

Neither sensor gives velocities: the law's alpha_dot and theta_dot come from the measured
angles through the second-order high-pass "derivative filter" of Quanser's controllers,

    H(s) = s wc^2 / (s^2 + 2 zeta wc s + wc^2),

a derivative s below the cut-off wc and a roll-off above it. The filter itself (its Tustin
discretisation) is part of the sampled law, ``tuner.control.sampled_law.DerivativeFilter``;
this module keeps what the rig fixes: the default cut-off and damping
(:data:`FILTER_CUTOFF_RAD_S`, :data:`FILTER_DAMPING`) and the Nyquist rule
(:func:`check_below_nyquist`).

Everything here is numeric and seeded; nothing imports from ``tuner``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.errors import ConfigError
from plant.parameters import INCH
from plant.validation import real, whole

__all__ = [
    "COUNTS_PER_REV_MAX",
    "ENCODER_COUNTS_PER_REV",
    "FILTER_CUTOFF_RAD_S",
    "FILTER_DAMPING",
    "GAUGE_V_PER_INCH",
    "LOOP_RATE_HZ",
    "SensorBatch",
    "SensorReading",
    "SensorSpec",
    "Sensors",
    "alpha_to_gauge_volts",
    "check_below_nyquist",
    "counts_to_theta",
    "encoder_resolution",
    "gauge_volts_to_alpha",
    "quantise",
    "theta_to_counts",
]

ENCODER_COUNTS_PER_REV = 4096
"""SRV02 load-shaft encoder: 1024 lines, 4096 counts per revolution in quadrature."""
COUNTS_PER_REV_MAX = 2**32
"""Most encoder counts per revolution cltune accepts (a 32-bit counter's range; it also keeps
2 pi / counts_per_rev a float: an integer beyond float range is refused, not an overflow)."""

GAUGE_V_PER_INCH = 1.0
"""Strain-gauge calibration of Appendix A: 1 V per inch of tip deflection."""


# --- encoder ------------------------------------------------------------------------------


def encoder_resolution(counts_per_rev: int = ENCODER_COUNTS_PER_REV) -> float:
    """Angle of one encoder count, 2 pi / counts_per_rev [rad] (1.534e-3 rad for 4096)."""
    return 2.0 * math.pi / whole("counts_per_rev", counts_per_rev, lo=1, hi=COUNTS_PER_REV_MAX)


def theta_to_counts(theta: float, counts_per_rev: int = ENCODER_COUNTS_PER_REV) -> int:
    """Counts of an encoder zeroed at theta = 0: floor(theta / q + 1/2), q = 2 pi / cpr.

    The count is the number of code edges crossed; placing the zero half a count from an edge
    makes the quantisation error |theta - counts q| <= q / 2, symmetric about the true angle.
    """
    return quantise(theta, encoder_resolution(counts_per_rev))


def quantise(theta: float, resolution: float) -> int:
    """floor(theta / resolution + 1/2): :func:`theta_to_counts` for a resolution [rad] known
    to be valid (the per-sample form, without re-checking counts_per_rev)."""
    return math.floor(theta / resolution + 0.5)


def counts_to_theta(counts: int, counts_per_rev: int = ENCODER_COUNTS_PER_REV) -> float:
    """Hub angle of an encoder reading, counts * 2 pi / counts_per_rev [rad]."""
    return float(counts) * encoder_resolution(counts_per_rev)


# --- strain gauge (Appendix A) --------------------------------------------------------------


def gauge_volts_to_alpha(
    volts: float, L_link: float, v_per_inch: float = GAUGE_V_PER_INCH
) -> float:
    """Tip deflection angle from the gauge voltage, Appendix A: alpha = 0.0254 V / L [rad].

    Parameters
    ----------
    volts : float
        Gauge output [V].
    L_link : float
        Link length [m] (the L of alpha = D / L).
    v_per_inch : float
        Calibration of the gauge [V per inch of tip deflection] (Appendix A: 1).
    """
    return INCH * float(volts) / (v_per_inch * L_link)


def alpha_to_gauge_volts(
    alpha: float, L_link: float, v_per_inch: float = GAUGE_V_PER_INCH
) -> float:
    """Inverse of :func:`gauge_volts_to_alpha`: V = v_per_inch * L alpha / 0.0254 [V]."""
    return v_per_inch * L_link * float(alpha) / INCH


@dataclass(frozen=True, kw_only=True)
class SensorSpec:
    """How the simulated sensors depart from the true angles (all seeded, SI / volts).

    Attributes
    ----------
    counts_per_rev : int or None
        Encoder counts per revolution (default 4096); ``None`` = not quantised.
    adc_bits : int or None
        Resolution of the ADC that samples the gauge (default 12, the Q2-USB); ``None`` = not
        quantised.
    adc_range_V : float
        The ADC reads [-adc_range_V, +adc_range_V] [V] and clips beyond (default 10).
    gauge_noise_V : float
        Standard deviation of white noise on the gauge voltage [V], >= 0 (default 0.002).
    gauge_gain_error : float
        Relative calibration error of the gauge: it reads (1 + error) V per inch where the
        conversion assumes 1 (default 0; > -1).
    gauge_offset_V : float
        Offset left after the zero adjustment of Appendix A [V] (default 0).
    """

    counts_per_rev: int | None = ENCODER_COUNTS_PER_REV
    adc_bits: int | None = 12
    adc_range_V: float = 10.0
    gauge_noise_V: float = 0.002
    gauge_gain_error: float = 0.0
    gauge_offset_V: float = 0.0

    def __post_init__(self) -> None:
        if self.counts_per_rev is not None:
            whole("counts_per_rev", self.counts_per_rev, lo=1, hi=COUNTS_PER_REV_MAX)
        if self.adc_bits is not None:
            whole("adc_bits", self.adc_bits, lo=1, hi=32)
        object.__setattr__(
            self, "adc_range_V", real("adc_range_V", self.adc_range_V, lo=0, lo_open=True)
        )
        object.__setattr__(self, "gauge_noise_V", real("gauge_noise_V", self.gauge_noise_V, lo=0))
        gain = real("gauge_gain_error", self.gauge_gain_error)
        if gain <= -1.0:
            raise ConfigError(f"gauge_gain_error: must be > -1, got {gain!r}")
        object.__setattr__(self, "gauge_gain_error", gain)
        object.__setattr__(self, "gauge_offset_V", real("gauge_offset_V", self.gauge_offset_V))

    @classmethod
    def ideal(cls) -> SensorSpec:
        """Sensors that return the true angles: no quantisation, noise or calibration error."""
        return cls(counts_per_rev=None, adc_bits=None, gauge_noise_V=0.0)

    @property
    def is_ideal(self) -> bool:
        """True when the readings equal the true angles."""
        return (
            self.counts_per_rev is None
            and self.adc_bits is None
            and self.gauge_noise_V == 0.0
            and self.gauge_gain_error == 0.0
            and self.gauge_offset_V == 0.0
        )

    @property
    def adc_lsb_V(self) -> float:
        """One ADC code [V]: 2 adc_range_V / 2^adc_bits (4.88 mV for 12 bit over +-10 V)."""
        if self.adc_bits is None:
            return 0.0
        return 2.0 * self.adc_range_V / 2**self.adc_bits


@dataclass(frozen=True)
class SensorReading:
    """One sample of both sensors.

    Attributes
    ----------
    encoder_counts : int
        Encoder count (the nearest count when the encoder is not quantised).
    gauge_volts : float
        Gauge voltage as the ADC returns it [V].
    theta : float
        Hub angle from the encoder [rad] (the true angle when not quantised).
    alpha : float
        Tip deflection angle from the gauge by Appendix A [rad].
    """

    encoder_counts: int
    gauge_volts: float
    theta: float
    alpha: float


class Sensors:
    """Encoder + strain gauge + ADC, turning true angles into readings (seeded noise).

    Parameters
    ----------
    spec : SensorSpec
        Quantisation, noise and calibration.
    L_link : float
        Link length used by the gauge's physics (D = L alpha) and by the conversion back
        (alpha = 0.0254 V / L) [m]; a calibrated rig on a measured link uses the same length.
    seed : int
        Seed of the noise generator (:func:`numpy.random.default_rng`).
    """

    def __init__(self, spec: SensorSpec, L_link: float, seed: int = 0) -> None:
        if not isinstance(spec, SensorSpec):
            raise ConfigError(f"spec: expected a SensorSpec, got {type(spec).__name__}")
        self.spec = spec
        self.L_link = real("L_link", L_link, lo=0, lo_open=True)
        # one encoder count [rad], computed once (read() runs every sample)
        self._q = encoder_resolution(spec.counts_per_rev or ENCODER_COUNTS_PER_REV)
        self._seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Restart the noise sequence from the seed."""
        self.rng = np.random.default_rng(self._seed)

    def read(self, alpha: float, theta: float) -> SensorReading:
        """Readings of the sensors for the true angles ``alpha``, ``theta`` [rad]."""
        s = self.spec
        counts = quantise(theta, self._q)
        theta_m = float(theta) if s.counts_per_rev is None else counts * self._q
        volts = (1.0 + s.gauge_gain_error) * alpha_to_gauge_volts(alpha, self.L_link)
        volts += s.gauge_offset_V
        if s.gauge_noise_V > 0.0:
            volts += s.gauge_noise_V * float(self.rng.standard_normal())
        if s.adc_bits is not None:
            lsb = s.adc_lsb_V
            # A bipolar ADC: codes -2^(b-1) .. 2^(b-1) - 1, the input clipped to its range.
            code = min(max(round(volts / lsb), -(2 ** (s.adc_bits - 1))), 2 ** (s.adc_bits - 1) - 1)
            volts = code * lsb
        return SensorReading(
            encoder_counts=counts,
            gauge_volts=float(volts),
            theta=theta_m,
            alpha=gauge_volts_to_alpha(volts, self.L_link),
        )


class SensorBatch:
    """P :class:`Sensors` read together, each with its own spec, link length and noise seed,
    elementwise the arithmetic of :meth:`Sensors.read` (numpy arrays over the plant axis).

    Parameters
    ----------
    specs : list of SensorSpec
    L_links : list of float
        Each plant's link length [m] (as :class:`Sensors`).
    seeds : list of int
        Each plant's noise seed: its ``n_samples`` draws are taken up front from
        ``numpy.random.default_rng(seed)``, the numbers :meth:`Sensors.read` draws one by one.
    n_samples : int
        Readings per plant (samples k = 0..n_samples-1).
    """

    def __init__(
        self, specs: list[SensorSpec], L_links: list[float], seeds: list[int], n_samples: int
    ) -> None:
        one = [Sensors(s, L, seed) for s, L, seed in zip(specs, L_links, seeds, strict=True)]
        self.L = np.array([s.L_link for s in one])
        self._v_per_rad = GAUGE_V_PER_INCH * self.L  # volts = this * alpha / INCH
        self.q = np.array([s._q for s in one])
        self.encoder = np.array([s.counts_per_rev is not None for s in specs])
        self.gain = np.array([1.0 + s.gauge_gain_error for s in specs])
        self.offset = np.array([s.gauge_offset_V for s in specs])
        self.adc = np.array([s.adc_bits is not None for s in specs])
        self._all_encoder, self._any_adc, self._all_adc = (
            self.encoder.all(),
            self.adc.any(),
            self.adc.all(),
        )
        self.lsb = np.array([s.adc_lsb_V if s.adc_bits is not None else 1.0 for s in specs])
        half = np.array([2.0 ** ((s.adc_bits or 1) - 1) for s in specs])
        self.code_lo, self.code_hi = -half, half - 1.0
        noise = [s.gauge_noise_V for s in specs]
        self.noise = np.zeros((n_samples, len(specs)))  # each plant's noise [V], by sample
        for i, (sigma, sensors) in enumerate(zip(noise, one, strict=True)):
            if sigma > 0.0:
                self.noise[:, i] = sigma * sensors.rng.standard_normal(n_samples)
        # terms that change nothing for any plant are skipped (x * 1.0 and x + 0.0 are x)
        self._gain = bool(np.any(self.gain != 1.0))
        self._offset = bool(np.any(self.offset != 0.0))
        self._noise = any(sigma > 0.0 for sigma in noise)

    def read(
        self, k: int, alpha: np.ndarray, theta: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample ``k`` of every plant for the true angles (P,) [rad]: (encoder counts as
        floats, gauge volts, [theta; alpha] (2, P)) as :class:`SensorReading` holds them."""
        angles = np.empty((2, theta.shape[0]))
        counts = np.floor(theta / self.q + 0.5)
        if self._all_encoder:
            np.multiply(counts, self.q, out=angles[0])
        else:
            angles[0] = np.where(self.encoder, counts * self.q, theta)
        volts = self._v_per_rad * alpha / INCH
        if self._gain:
            volts = self.gain * volts
        if self._offset:
            volts = volts + self.offset
        if self._noise:
            volts = volts + self.noise[k]
        if self._any_adc:
            code = np.minimum(np.maximum(np.rint(volts / self.lsb), self.code_lo), self.code_hi)
            volts = code * self.lsb if self._all_adc else np.where(self.adc, code * self.lsb, volts)
        np.divide(INCH * volts, self._v_per_rad, out=angles[1])
        return counts, volts, angles


# --- velocity estimate -----------------------------------------------------------------------

LOOP_RATE_HZ = 1000.0
"""Default loop rate of the rig [Hz] (Quanser's controllers run at 1 kHz or 500 Hz)."""

FILTER_CUTOFF_RAD_S = 2.0 * math.pi * 50.0
"""Default cut-off wc of the derivative filters that estimate the velocities [rad/s] (50 Hz)."""

FILTER_DAMPING = 0.9
"""Default damping ratio zeta of the derivative filters [-]."""


def check_below_nyquist(cutoff: float, dt: float) -> None:
    """Refuse a derivative-filter cut-off ``cutoff`` [rad/s] at or above the Nyquist
    frequency pi / dt of the sample period ``dt`` [s] (the Tustin filter needs wc < pi / dt).

    Raises
    ------
    ConfigError
        ``cutoff >= pi / dt`` (the message names ``filter cutoff``).
    """
    if cutoff >= math.pi / dt:
        raise ConfigError(
            f"filter cutoff: must be below the Nyquist frequency pi / dt = "
            f"{math.pi / dt:.4g} rad/s, got {cutoff:.4g} rad/s; "
            "lower the cut-off or raise the sample rate"
        )
