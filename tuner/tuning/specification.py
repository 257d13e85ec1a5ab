"""A performance specification of a step move, and its exact check on the sampled loop.

A control engineer states what the move must do, not weights of surrogates:

- ``overshoot_pct_max``: overshoot of the tip angle [%] (default 5);
- ``peak_alpha_deg_max``: peak tip deflection [deg] (default 6), both as the strain gauge
  reads it (what the law and a rig log see) and as the true tip deflection (what the link
  does); both must hold;
- the settling band (``band``, 2 % of the step) and hold (``settle_hold_s``, 0.5 s: the
  record must stay inside for that long, :mod:`tuner.sim.metrics`);
- optionally ``settling_s_max``: an upper limit on the settling time [s];
- the stability margins of the loop broken at the plant input (:mod:`tuner.sim.margins`)
  on every plant the gains are checked on, both alpha readings: ``disk_margin_min``, the
  balanced disk margin (default 0.3: +-2.6 dB together with +-17 deg), and
  ``delay_margin_s_min``, the exact delay margin [s] (default 0.001, one period of the
  1 kHz loop); 0 drops the limit;
- ``steps_deg``: the step sizes the gains must serve (default 50 and 30 deg); every
  scenario runs at each;
- the voltage limit is the experiment's clamp (``experiment.voltage_limit_V``, by default
  :data:`plant.parameters.ACTUATOR_LIMIT_V`), applied in the loop.

The objective is the settling time itself: the worst case (or the CVaR) over every
scenario and step size. :func:`spec_rows` gives the exact metrics of each record (exact
clamp, :mod:`tuner.sim.metrics`), :func:`spec_summary` the worst and median of each and the
verdict.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from plant.errors import ConfigError
from plant.validation import is_real, real
from tuner.sim.metrics import metric_summary

if TYPE_CHECKING:
    from tuner.sim.sampled_loop import LoopRecords

__all__ = ["SPEC_COLUMNS", "Specification", "spec_columns", "spec_rows", "spec_summary"]

SPEC_COLUMNS: tuple[str, ...] = (
    "settling_time_s",
    "overshoot_pct",
    "peak_tip_deflection_deg",
    "peak_alpha_read_deg",
    "peak_command_V",
)
"""Columns of :func:`spec_rows`: exact settling time (inf if not settled), overshoot,
peak |true alpha|, peak |alpha as the law reads it| (the gauge), peak |commanded V|."""


@dataclass(frozen=True, kw_only=True)
class Specification:
    """What a step move must do (module docstring); every field validated.

    Attributes
    ----------
    overshoot_pct_max : float
        Largest overshoot of the tip angle [%], >= 0.
    peak_alpha_deg_max : float
        Largest |alpha| [deg], > 0, read by the gauge and true.
    settling_s_max : float
        Largest settling time [s], > 0 (``inf``: no limit, settling is only minimised).
    band : float
        Settling band as a fraction of the step, in (0, 1).
    settle_hold_s : float
        Time the record must stay inside the band [s], >= 0.
    steps_deg : tuple of float
        Step sizes [deg], each finite and non-zero, at least one.
    horizon_s : float
        Length of the optimiser's records [s]; must exceed ``settle_hold_s``. The exact
        checks run the experiment's duration.
    disk_margin_min : float
        Least balanced disk margin [-], in [0, 2) (0: no limit).
    delay_margin_s_min : float
        Least exact delay margin [s], >= 0 (0: no limit).
    """

    overshoot_pct_max: float = 5.0
    peak_alpha_deg_max: float = 6.0
    settling_s_max: float = math.inf
    band: float = 0.02
    settle_hold_s: float = 0.5
    steps_deg: tuple[float, ...] = (50.0, 30.0)
    horizon_s: float = 2.5
    disk_margin_min: float = 0.3
    delay_margin_s_min: float = 0.001

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "overshoot_pct_max", real("overshoot_pct_max", self.overshoot_pct_max, lo=0))
        put(
            self,
            "peak_alpha_deg_max",
            real("peak_alpha_deg_max", self.peak_alpha_deg_max, lo=0, lo_open=True),
        )
        s_max = self.settling_s_max
        if not (is_real(s_max) and s_max > 0):
            raise ConfigError(f"settling_s_max: expected a time > 0 [s] (or inf), got {s_max!r}")
        put(self, "settling_s_max", float(s_max))
        band = real("band", self.band, lo=0, lo_open=True)
        if band >= 1:
            raise ConfigError(f"band: must be a fraction in (0, 1), got {band}")
        put(self, "band", band)
        put(self, "settle_hold_s", real("settle_hold_s", self.settle_hold_s, lo=0))
        steps = self.steps_deg
        if is_real(steps) or not hasattr(steps, "__iter__"):
            raise ConfigError(f"steps_deg: expected a list of step sizes [deg], got {steps!r}")
        steps = tuple(real("steps_deg", s) for s in steps)
        if not steps or any(s == 0 for s in steps):
            raise ConfigError(f"steps_deg: expected non-zero step sizes [deg], got {steps!r}")
        if len(set(steps)) != len(steps):
            raise ConfigError(f"steps_deg: step sizes must differ, got {steps!r}")
        put(self, "steps_deg", steps)
        horizon = real("horizon_s", self.horizon_s, lo=0, lo_open=True)
        if horizon <= self.settle_hold_s:
            raise ConfigError(
                f"horizon_s: must exceed settle_hold_s ({self.settle_hold_s:g} s), got {horizon}"
            )
        put(self, "horizon_s", horizon)
        disk = real("disk_margin_min", self.disk_margin_min, lo=0, hi=2, hi_open=True)
        put(self, "disk_margin_min", disk)
        put(self, "delay_margin_s_min", real("delay_margin_s_min", self.delay_margin_s_min, lo=0))

    @property
    def steps_rad(self) -> np.ndarray:
        """The step sizes [rad], largest |step| first (the one that saturates first)."""
        s = np.radians(np.array(self.steps_deg))
        return s[np.argsort(-np.abs(s), kind="stable")]

    def limits(self) -> dict[str, float]:
        """Upper limit of each column of :data:`SPEC_COLUMNS` (the voltage is clamped, so
        its column has none)."""
        return {
            "settling_time_s": self.settling_s_max,
            "overshoot_pct": self.overshoot_pct_max,
            "peak_tip_deflection_deg": self.peak_alpha_deg_max,
            "peak_alpha_read_deg": self.peak_alpha_deg_max,
            "peak_command_V": math.inf,
        }

    def passed(self, rows: np.ndarray, names: Sequence[str] = SPEC_COLUMNS) -> np.ndarray:
        """Pass mask of metric rows (n, len(names)): settled (a finite settling time) and
        every column of ``names`` that has a limit (:meth:`limits`) inside it; a column the
        rows lack (the gauge's reading on the design model) is not judged."""
        rows = np.atleast_2d(np.asarray(rows, dtype=float))
        ok = np.isfinite(rows[:, list(names).index("settling_time_s")])
        for name, limit in self.limits().items():
            if name in names and math.isfinite(limit):
                col = rows[:, list(names).index(name)]
                ok &= np.isfinite(col) & (col <= limit)
        return ok

    def describe(self) -> str:
        """The limits as one phrase, e.g. ``settled (2% band, 0.5 s hold), overshoot <= 5%,
        peak tip deflection <= 6 deg``."""
        parts = [f"settled ({100 * self.band:g}% band, {self.settle_hold_s:g} s hold)"]
        if math.isfinite(self.settling_s_max):
            parts.append(f"settling <= {self.settling_s_max:g} s")
        parts.append(f"overshoot <= {self.overshoot_pct_max:g}%")
        parts.append(f"peak tip deflection <= {self.peak_alpha_deg_max:g} deg")
        return ", ".join(parts)

    @classmethod
    def from_dict(cls, table: Mapping[str, Any], where: str = "spec") -> Specification:
        """The specification of a ``[spec]`` table or a gains file's ``validation.spec``
        (:meth:`to_dict`; ``settling_s_max`` None is inf); an unknown field or a bad value is
        a :class:`ConfigError` naming ``where``."""
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where}: expected a table of specification fields")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ConfigError(
                f"{where}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        kw = dict(table)
        if kw.get("settling_s_max", 0) is None:
            kw["settling_s_max"] = math.inf
        if isinstance(kw.get("steps_deg"), list):
            kw["steps_deg"] = tuple(kw["steps_deg"])
        try:
            return cls(**kw)
        except ConfigError as exc:
            raise ConfigError(f"{where}.{exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """The fields as TOML/JSON-ready values (``settling_s_max`` inf as None)."""
        d = asdict(self)
        d["steps_deg"] = list(self.steps_deg)
        if not math.isfinite(self.settling_s_max):
            d["settling_s_max"] = None
        return d


def spec_rows(
    K: np.ndarray,
    plants: Any,
    spec: Specification,
    *,
    duration: float,
    v_max: float,
    largest: LoopRecords | None = None,
) -> np.ndarray:
    """Exact metrics of every record, scenario by scenario for each step of
    ``spec.steps_rad`` in turn: shape (S * n_steps, len(SPEC_COLUMNS)).

    The loop is :func:`tuner.sim.sampled_loop.simulate_sampled` (exact clamp at ``v_max``) for
    ``duration`` seconds; settling and overshoot are those of :mod:`tuner.sim.metrics` with the
    spec's band and hold. A scenario whose largest step never reaches the clamp is linear,
    so its smaller steps are exact scaled copies (same settling time and overshoot, peaks
    scaled by the step ratio); only the scenarios that saturate are simulated again.
    ``largest``: the records of the largest step on ``plants``, when the caller has them
    (they are then not simulated again).
    """
    from tuner.sim.sampled_loop import simulate_sampled

    def run(pl: Any, step: float, rec: LoopRecords | None = None) -> tuple[np.ndarray, np.ndarray]:
        if rec is None:
            rec = simulate_sampled(K, pl, theta_d=step, duration=duration, v_max=v_max)
        with np.errstate(invalid="ignore"):
            peak_v = np.max(np.abs(rec.v_cmd), axis=1)
        return spec_columns(rec, spec), ~(peak_v <= v_max)  # NaN (blown up): saturated

    steps = spec.steps_rad
    big, saturated = run(plants, float(steps[0]), largest)
    out = [big]
    for step in steps[1:]:
        ratio = abs(float(step) / float(steps[0]))
        rows = big * np.array([1.0, 1.0, ratio, ratio, ratio])
        idx = np.flatnonzero(saturated)
        if idx.size:
            rows[idx] = run(plants.subset(idx), float(step))[0]
        out.append(rows)
    return np.vstack(out)


def spec_columns(rec: LoopRecords, spec: Specification) -> np.ndarray:
    """The :data:`SPEC_COLUMNS` of each record of ``rec``, shape (S, 5): the exact metrics
    with the spec's band and hold, and the peak deflection the gauge read [deg] (inf for a
    record that blew up)."""
    m = rec.metrics_rows(band=spec.band, settle_hold_s=spec.settle_hold_s)
    with np.errstate(invalid="ignore"):
        read = np.degrees(np.max(np.abs(rec.alpha_meas), axis=1))
    read = np.where(np.isfinite(read), read, math.inf)
    return np.column_stack([m[:, 0], m[:, 1], m[:, 2], read, m[:, 3]])


def spec_summary(rows: np.ndarray, spec: Specification) -> dict[str, Any]:
    """Worst and median of each column over the records (:func:`tuner.sim.metrics.metric_summary`),
    the settled fraction and the verdict: ``met`` (every record inside every limit and
    settled) and ``violations`` (one line per broken limit, with the worst value and how many
    records break it)."""
    rows = np.asarray(rows, dtype=float).reshape(-1, len(SPEC_COLUMNS))
    n = rows.shape[0]
    limits = spec.limits()
    table = metric_summary(rows, SPEC_COLUMNS)
    worst = {c: table[c]["worst"] for c in SPEC_COLUMNS}
    median = {c: table[c]["median"] for c in SPEC_COLUMNS}
    violations = []
    if table["settled_fraction"] < 1:
        violations.append(f"not settled: {int(n - np.isfinite(rows[:, 0]).sum())} of {n} records")
    for j, c in enumerate(SPEC_COLUMNS):
        lim = limits[c]
        if not math.isfinite(lim):
            continue
        bad = int(np.sum(rows[:, j] > lim))
        if bad:
            unit = _UNITS[c]
            violations.append(f"{c} {worst[c]:.4g} {unit} > {lim:g} {unit} ({bad} of {n} records)")
    return {
        "records": n,
        "worst": worst,
        "median": median,
        "settled_fraction": table["settled_fraction"],
        "met": not violations,
        "violations": violations,
    }


_UNITS = {
    "settling_time_s": "s",
    "overshoot_pct": "%",
    "peak_tip_deflection_deg": "deg",
    "peak_alpha_read_deg": "deg",
}
