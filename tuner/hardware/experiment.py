"""What a rig run does: the experiment (a closed-loop step or open-loop doublets) and its limits.

:class:`RunSpec` is checked when it is made, so bad input is refused before a rig is opened
(:class:`plant.errors.ConfigError`, naming the field).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from plant.errors import ConfigError
from plant.sensors import FILTER_CUTOFF_RAD_S, FILTER_DAMPING
from plant.validation import choice, positive, real, whole
from tuner.control.sampled_law import SampledController

__all__ = [
    "EXPERIMENTS",
    "LIMIT_CYCLE_SATURATED_FRACTION",
    "LIMIT_CYCLE_WINDOW_S",
    "LOG_BYTES_PER_ROW",
    "MAX_LOG_BYTES",
    "RUN_BYTES_PER_SAMPLE",
    "WATCHDOG_MIN_S",
    "WATCHDOG_PERIODS",
    "RunSpec",
]

LIMIT_CYCLE_WINDOW_S = 1.0
"""A step that is not settled is a limit cycle when, over the last this-many seconds [s] ..."""

LIMIT_CYCLE_SATURATED_FRACTION = 0.10
"""... it still oscillates with the voltage saturated more than this fraction of them [-]."""

FREE_SEGMENT_S = 0.3
"""Least free-oscillation time after a doublet [s] (a few cycles of the first link mode)."""

_POSITIVE_FIELDS = (
    "rate_hz",
    "duration",
    "pulse_V",
    "pulse_width",
    "pulse_period",
    "alpha_limit",
    "theta_limit",
    "filter_cutoff",
    "filter_damping",
)
"""The :class:`RunSpec` fields that must be finite and > 0."""

WATCHDOG_PERIODS = 10
"""The board's watchdog expires after this many sample periods without a write ..."""
WATCHDOG_MIN_S = 0.05
"""... and never sooner than this [s]: a Python loop on a desktop kernel can be held up for
tens of milliseconds by the scheduler, which is not a dead controller (docs/hardware.md)."""

LOG_BYTES_PER_ROW = 200
"""Size of a row of log.csv [bytes] (167-168 measured on 10 s and 40 s runs at 1 kHz)."""
MAX_LOG_BYTES = 2 * 1024**3
"""The largest log.csv a run may write, and the reader reads [bytes] (about 3 h at 1 kHz)."""
RUN_BYTES_PER_SAMPLE = 2048
"""Peak memory of a run per sample [bytes]: the rows in memory, the log read back, the
prediction and the figure (peak RSS growth 1.92 kB/sample for 10 s and 1.56 kB/sample for
40 s at 1 kHz, simulated rig; rounded up)."""

EXPERIMENTS: tuple[str, ...] = ("step", "pulse")
"""``step``: the gains file's law tracks a set-point; ``pulse``: open-loop voltage doublets."""


@dataclass(frozen=True, kw_only=True)
class RunSpec:
    """A rig experiment and its safety limits.

    Attributes
    ----------
    rate_hz : float
        Loop rate [Hz] (default 1000), between 10 and 20000.
    duration : float
        Length of the experiment [s] (default 4).
    theta_d : float
        Step set-point [rad] (default 50 deg); must lie inside the hub limit.
    experiment : str
        ``"step"`` (closed loop, default) or ``"pulse"`` (open loop, for identification:
        0 V for ``pulse_start``, then every ``pulse_period`` a voltage doublet +-pulse_V of
        two halves of ``pulse_width``, alternating in sign so the hub does not walk away,
        each followed by 0 V: a free-oscillation segment).
    pulse_V : float
        Doublet amplitude [V] (default 1.5), at most the gains file's voltage limit.
    pulse_width : float
        Length of each half of a doublet [s] (default 0.1).
    pulse_start : float
        Rest before the first doublet [s] (default 0.2).
    pulse_period : float
        Time from one doublet to the next [s] (default 1.0); at least 2 pulse_width + 0.3 s
        so every free segment shows a few oscillation cycles.
    alpha_limit : float
        Stop when |alpha| exceeds this [rad] (default 20 deg).
    theta_limit : float
        Stop when |theta| exceeds this [rad] (default 100 deg).
    max_deadline_misses : int
        Stop when more iterations than this end after the next tick (default 50).
    filter_cutoff, filter_damping : float
        Derivative filter [rad/s] and [-] (default 2 pi 50, 0.9).

    Raises
    ------
    ConfigError
        A field out of range or inconsistent with another (the message names the field).
    """

    rate_hz: float = 1000.0
    duration: float = 4.0
    theta_d: float = math.radians(50.0)
    experiment: str = "step"
    pulse_V: float = 1.5
    pulse_width: float = 0.1
    pulse_start: float = 0.2
    pulse_period: float = 1.0
    alpha_limit: float = math.radians(20.0)
    theta_limit: float = math.radians(100.0)
    max_deadline_misses: int = 50
    filter_cutoff: float = FILTER_CUTOFF_RAD_S
    filter_damping: float = FILTER_DAMPING

    def __post_init__(self) -> None:
        for name in _POSITIVE_FIELDS:
            object.__setattr__(self, name, positive(name, getattr(self, name)))
        self._check_rate_and_duration()
        choice("experiment", self.experiment, EXPERIMENTS)
        self._check_set_point()
        self._check_pulses()
        misses = whole("max_deadline_misses", self.max_deadline_misses, lo=0)
        object.__setattr__(self, "max_deadline_misses", misses)
        if self.filter_cutoff >= math.pi * self.rate_hz:
            raise ConfigError(
                f"filter_cutoff: must be below the Nyquist frequency {self.rate_hz / 2:g} Hz "
                f"({math.pi * self.rate_hz:.4g} rad/s) at {self.rate_hz:g} Hz, got "
                f"{self.filter_cutoff / (2 * math.pi):.4g} Hz; lower it or raise the rate"
            )

    def _check_rate_and_duration(self) -> None:
        if not 10.0 <= self.rate_hz <= 20000.0:
            raise ConfigError(f"rate_hz: must be between 10 and 20000 Hz, got {self.rate_hz:g}")
        if self.duration * self.rate_hz < 2:
            raise ConfigError(
                f"duration: must cover at least 2 samples at {self.rate_hz:g} Hz, "
                f"got {self.duration:g} s"
            )
        longest = MAX_LOG_BYTES / LOG_BYTES_PER_ROW / self.rate_hz
        if self.duration > longest:
            raise ConfigError(
                f"duration: at most {longest:.0f} s at {self.rate_hz:g} Hz (a log.csv of at "
                f"most {MAX_LOG_BYTES / 1024**3:g} GiB), got {self.duration:g} s"
            )

    def _check_set_point(self) -> None:
        th = real("theta_d", self.theta_d)
        object.__setattr__(self, "theta_d", th)
        if self.experiment == "step" and th == 0.0:
            raise ConfigError("theta_d: a step experiment needs a non-zero set-point, got 0")
        if abs(th) >= self.theta_limit:
            raise ConfigError(
                f"theta_d: the set-point {math.degrees(th):g} deg must lie inside the hub "
                f"limit {math.degrees(self.theta_limit):g} deg"
            )

    def _check_pulses(self) -> None:
        ps = real("pulse_start", self.pulse_start, lo=0)
        object.__setattr__(self, "pulse_start", ps)
        doublet = 2 * self.pulse_width + FREE_SEGMENT_S
        if self.pulse_period < doublet:
            raise ConfigError(
                f"pulse_period: must be >= 2 pulse_width + 0.3 s = {doublet:g} s (room for a "
                f"free segment), got {self.pulse_period:g}"
            )
        needed = ps + 2 * self.pulse_width + FREE_SEGMENT_S
        if self.experiment == "pulse" and needed > self.duration:
            raise ConfigError(
                f"duration: the pulse experiment needs at least pulse_start + 2 pulse_width "
                f"+ 0.3 s = {needed:g} s (one doublet and a free segment), "
                f"got {self.duration:g}"
            )

    @property
    def period(self) -> float:
        """1 / rate_hz [s]."""
        return 1.0 / self.rate_hz

    def controller(self, K: Any, v_max: float) -> SampledController:
        """The one sampled law (:class:`tuner.control.sampled_law.SampledController`) with
        the gains ``K`` and clamp ``v_max`` [V] at this experiment's rate, set-point and
        derivative filters."""
        return SampledController(
            K,
            theta_d=self.theta_d,
            v_max=float(v_max),
            dt=self.period,
            cutoff=self.filter_cutoff,
            damping=self.filter_damping,
        )

    @property
    def watchdog_timeout(self) -> float:
        """The board's watchdog timeout [s]: :data:`WATCHDOG_PERIODS` periods, at least
        :data:`WATCHDOG_MIN_S`."""
        return max(WATCHDOG_PERIODS * self.period, WATCHDOG_MIN_S)

    @property
    def n_samples(self) -> int:
        """Samples of the record, round(duration * rate) + 1 (t = 0 .. duration)."""
        return round(self.duration * self.rate_hz) + 1

    def pulse_voltage(self, t: float) -> tuple[float, str]:
        """(voltage [V], phase) of the pulse experiment at time ``t`` [s]."""
        t = t + 1e-9  # time stamps carry rounding: a tick at 0.3 s may read 0.29999999999999998
        if t < self.pulse_start:
            return 0.0, "rest"
        j, tau = divmod(t - self.pulse_start, self.pulse_period)
        sign = 1.0 if int(j) % 2 == 0 else -1.0
        if tau < self.pulse_width:
            return sign * self.pulse_V, "pulse"
        if tau < 2.0 * self.pulse_width:
            return -sign * self.pulse_V, "pulse"
        return 0.0, "free"

    def to_dict(self) -> dict[str, Any]:
        """Header form (degrees at the edge, with the _deg suffix)."""
        d: dict[str, Any] = {
            "experiment": self.experiment,
            "rate_hz": self.rate_hz,
            "duration_s": self.duration,
            "theta_d_deg": math.degrees(self.theta_d),
            "alpha_limit_deg": math.degrees(self.alpha_limit),
            "theta_limit_deg": math.degrees(self.theta_limit),
            "max_deadline_misses": self.max_deadline_misses,
            "filter_cutoff_rad_s": self.filter_cutoff,
            "filter_damping": self.filter_damping,
            "watchdog_timeout_s": self.watchdog_timeout,
        }
        if self.experiment == "pulse":
            d |= {
                "pulse_V": self.pulse_V,
                "pulse_width_s": self.pulse_width,
                "pulse_start_s": self.pulse_start,
                "pulse_period_s": self.pulse_period,
            }
        return d
