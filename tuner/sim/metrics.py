"""Exact step-response metrics (docs/design.md section 3), one implementation for every record.

Simulation, Monte Carlo and rig logs all call :func:`step_metrics` (one record) or
:func:`step_metrics_batch` (many records on one grid, the same code: ``step_metrics`` is
its one-row case), so a number printed anywhere in cltune means the same thing.

Settled means settled: a record counts as settled only if, from its settling time on, it
stays inside the band for at least ``settle_hold_s`` (default
:data:`DEFAULT_SETTLE_HOLD_S` = 0.5 s) before the record ends. A record that merely happens
to be inside the band at its last few samples (a limit cycle caught at a zero crossing, a
record cut short) has settling time ``inf``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from plant.errors import ConfigError
from plant.validation import real

__all__ = [
    "DEFAULT_SETTLE_HOLD_S",
    "METRIC_NAMES",
    "StepMetrics",
    "metric_summary",
    "settling_time",
    "step_metrics",
    "step_metrics_batch",
]

DEFAULT_SETTLE_HOLD_S = 0.5
"""How long a record must stay inside the band after its settling time to count as
settled [s]."""

_HOLD_ROUNDING_S = 1e-9
"""Slack on the hold for the rounding of time stamps (1.9 - 1.4 = 0.49999999999999989) [s]."""

METRIC_NAMES: tuple[str, ...] = (
    "settling_time_s",
    "overshoot_pct",
    "peak_tip_deflection_deg",
    "peak_command_V",
    "saturated_fraction",
    "iae",
    "ise",
    "itae",
)


@dataclass(frozen=True, kw_only=True)
class StepMetrics:
    """Exact metrics of one step response of the tip angle.

    Attributes
    ----------
    settling_time_s : float
        First time after which |tip - theta_d| <= band * |step| for the rest of the record
        [s]; ``inf`` when the record does not then stay inside for at least
        ``settle_hold_s`` before it ends (in particular when it ends outside the band).
    overshoot_pct : float
        max(0, (max(sign * tip) - |step|) / |step| * 100) [%].
    peak_tip_deflection_deg : float
        max |alpha| [deg].
    peak_command_V : float
        max |commanded voltage| (before the clamp) [V].
    saturated_fraction : float
        Fraction of samples whose commanded |V| exceeds the limit [-].
    iae, ise, itae : float
        Integrals of |e|, e^2 and t |e| of the tip error e = tip - theta_d
        [rad s, rad^2 s, rad s^2], trapezoidal rule on the record's grid.
    """

    settling_time_s: float
    overshoot_pct: float
    peak_tip_deflection_deg: float
    peak_command_V: float
    saturated_fraction: float
    iae: float
    ise: float
    itae: float

    def to_dict(self) -> dict[str, float]:
        """The metrics under the keys of :data:`METRIC_NAMES`."""
        return asdict(self)


def _settling_rows(
    t: np.ndarray, y: np.ndarray, target: float, tolerance: float, settle_hold_s: float
) -> np.ndarray:
    """Settling time of each row of y (n, m): the sample after the last one outside the
    band (t[0] if none is outside), inf unless the record then stays inside for at least
    ``settle_hold_s`` before its last sample (so inf if the last sample is outside)."""
    m = t.size
    outside = np.abs(y - target) > tolerance
    last = m - 1 - np.argmax(outside[:, ::-1], axis=1)
    settle = np.where(
        ~outside.any(axis=1),
        t[0],
        np.where(last == m - 1, math.inf, t[np.minimum(last + 1, m - 1)]),
    )
    held = t[-1] - settle >= settle_hold_s - _HOLD_ROUNDING_S
    return np.where(held, settle, math.inf)


def _check_hold(settle_hold_s: Any) -> float:
    return real("settle_hold_s", settle_hold_s, lo=0.0)


def settling_time(
    t: np.ndarray,
    y: np.ndarray,
    target: float,
    tolerance: float,
    *,
    settle_hold_s: float = DEFAULT_SETTLE_HOLD_S,
) -> float:
    """First sample time after which |y - target| <= tolerance to the end; ``inf`` if never.

    The python-control ``step_info`` convention (the time of the sample that follows the
    last sample outside the band, t[0] if no sample is outside), with the hold rule of
    this module: ``inf`` unless the record then stays inside for at least
    ``settle_hold_s`` [s] before it ends.

    Parameters
    ----------
    t : ndarray, (m,)
        Sample times [s], increasing.
    y : ndarray, (m,)
        The signal [any unit].
    target, tolerance : float
        Centre and half-width of the band [unit of y].
    settle_hold_s : float
        Least time inside the band before the record ends [s], finite and >= 0
        (default 0.5).
    """
    hold = _check_hold(settle_hold_s)
    t = np.asarray(t, dtype=float)
    return float(_settling_rows(t, np.asarray(y, dtype=float)[None], target, tolerance, hold)[0])


def _check_common(t: np.ndarray, theta_d: float, v_max: float, band: float) -> None:
    if np.any(np.diff(t) <= 0):
        raise ConfigError("t: sample times must be strictly increasing")
    if not (math.isfinite(theta_d) and theta_d != 0):
        raise ConfigError(f"theta_d: must be a finite non-zero step, got {theta_d!r}")
    if not (math.isfinite(v_max) and v_max > 0):
        raise ConfigError(f"v_max: must be finite and > 0, got {v_max!r}")
    if not 0 < band < 1:
        raise ConfigError(f"band: must be in (0, 1), got {band!r}")


def _metrics_rows(
    t: np.ndarray,
    tip: np.ndarray,
    theta_d: float,
    alpha: np.ndarray,
    v_cmd: np.ndarray,
    v_max: float,
    band: float,
    settle_hold_s: float,
) -> np.ndarray:
    """The metrics of docs/design.md section 3 for records in the rows of (n, m) arrays, columns
    in the order of :data:`METRIC_NAMES` (inputs already checked)."""
    step = abs(theta_d)
    err = tip - theta_d
    sign = math.copysign(1.0, theta_d)
    finite = np.all(np.isfinite(tip), axis=1)
    settle = _settling_rows(t, tip, theta_d, band * step, settle_hold_s)
    overshoot = np.maximum(0.0, (np.max(sign * tip, axis=1) - step) / step * 100.0)
    weights = _trapezoid_weights(t)

    def trapz(y: np.ndarray) -> np.ndarray:
        # a row-wise sum of products, not a BLAS matrix-vector product nor einsum: both sum a
        # row in an order that depends on the rows beside it (BLAS blocking; einsum splits
        # rows longer than its buffer, 8192), so the result would depend on the chunking of
        # a Monte Carlo; numpy's pairwise sum of one contiguous row does not
        return (y * weights).sum(axis=1)

    abs_err = np.abs(err)
    return np.column_stack(
        [
            np.where(finite, settle, math.inf),
            np.where(finite, overshoot, math.inf),
            np.degrees(np.max(np.abs(alpha), axis=1)),
            np.max(np.abs(v_cmd), axis=1),
            np.mean(np.abs(v_cmd) > v_max, axis=1),
            trapz(abs_err),
            trapz(err**2),
            trapz(t * abs_err),
        ]
    )


def _trapezoid_weights(t: np.ndarray) -> np.ndarray:
    """w with y @ w the trapezoidal integral of samples y on the grid ``t`` (m,):
    w_0 = dt_0 / 2, w_i = (dt_(i-1) + dt_i) / 2, w_(m-1) = dt_(m-2) / 2."""
    dt = np.diff(t)
    w = np.zeros(t.size)
    w[:-1] += 0.5 * dt
    w[1:] += 0.5 * dt
    return w


def step_metrics_batch(
    t: np.ndarray,
    tip: np.ndarray,
    theta_d: float,
    *,
    alpha: np.ndarray,
    v_cmd: np.ndarray,
    v_max: float,
    band: float = 0.02,
    settle_hold_s: float = DEFAULT_SETTLE_HOLD_S,
) -> np.ndarray:
    """Exact metrics of n records sharing one time grid, shape (n, len(METRIC_NAMES)).

    The same computation as :func:`step_metrics` (which is its one-record case), done for
    all rows at once: ``tip``, ``alpha`` and ``v_cmd`` are (n, m) arrays, ``t`` is (m,).
    Columns are in the order of :data:`METRIC_NAMES`.

    Parameters
    ----------
    t : ndarray, (m,)
        Sample times [s], strictly increasing, m >= 2.
    tip : ndarray, (n, m)
        Tip angles theta + alpha [rad], one record per row.
    theta_d : float
        Set-point (the step) [rad], finite and non-zero.
    alpha : ndarray, (n, m)
        Tip deflection angles [rad].
    v_cmd : ndarray, (n, m)
        Commanded voltages [V].
    v_max : float
        Voltage limit [V], > 0.
    band : float
        Settling band as a fraction of |step| [-], in (0, 1) (default 0.02).
    settle_hold_s : float
        A record is settled only if it stays inside the band for at least this long
        after its settling time, before the record ends [s]; finite and >= 0 (default
        0.5). Otherwise its settling time is ``inf``.

    Raises
    ------
    ConfigError
        Shapes that do not match, times not increasing, or a bad theta_d, v_max, band or
        settle_hold_s.
    """
    t = np.asarray(t, dtype=float)
    tip = np.asarray(tip, dtype=float)
    alpha = np.asarray(alpha, dtype=float)
    v_cmd = np.asarray(v_cmd, dtype=float)
    m = t.size
    if (
        t.ndim != 1
        or m < 2
        or tip.ndim != 2
        or tip.shape[1] != m
        or alpha.shape != tip.shape
        or v_cmd.shape != tip.shape
    ):
        raise ConfigError(
            f"records: expected t (m >= 2,) and tip, alpha, v_cmd of shape (n, m), got "
            f"{t.shape}, {tip.shape}, {alpha.shape}, {v_cmd.shape}"
        )
    _check_common(t, theta_d, v_max, band)
    hold = _check_hold(settle_hold_s)
    return _metrics_rows(t, tip, theta_d, alpha, v_cmd, v_max, band, hold)


def step_metrics(
    t: np.ndarray,
    tip: np.ndarray,
    theta_d: float,
    *,
    alpha: np.ndarray,
    v_cmd: np.ndarray,
    v_max: float,
    band: float = 0.02,
    settle_hold_s: float = DEFAULT_SETTLE_HOLD_S,
) -> StepMetrics:
    """Exact metrics of one step record of size ``theta_d`` [rad] from rest at 0.

    The one-record case of :func:`step_metrics_batch`: the same parameters, with ``tip``,
    ``alpha`` and ``v_cmd`` 1-D arrays of the length of ``t``.

    Returns
    -------
    StepMetrics

    Raises
    ------
    ConfigError
        Records of different lengths or shorter than 2 samples, times not increasing, or a
        bad theta_d, v_max, band or settle_hold_s.
    """
    shapes = [np.shape(x) for x in (t, tip, alpha, v_cmd)]
    if np.size(t) < 2 or any(shape != (np.size(t),) for shape in shapes):
        got = ", ".join(str(shape) for shape in shapes)
        raise ConfigError(f"record: expected t, tip, alpha, v_cmd of one length >= 2, got {got}")
    row = step_metrics_batch(
        t,
        np.atleast_2d(tip),
        theta_d,
        alpha=np.atleast_2d(alpha),
        v_cmd=np.atleast_2d(v_cmd),
        v_max=v_max,
        band=band,
        settle_hold_s=settle_hold_s,
    )[0]
    return StepMetrics(**{k: float(v) for k, v in zip(METRIC_NAMES, row, strict=True)})


def metric_summary(rows: np.ndarray, names: Sequence[str] = METRIC_NAMES) -> dict[str, Any]:
    """The worst / median table of metric rows, the one summary of cltune's records.

    ``rows`` (n, len(names)) holds one record per row, columns named ``names`` (default
    :data:`METRIC_NAMES`; the first column is the settling time). Returns ``count``, per
    column ``worst`` (max), ``median``, ``best`` (min) and ``mean`` (``inf`` when a value is
    not finite), and ``settled_fraction`` (share of finite settling times; 1 without rows).
    """
    rows = np.asarray(rows, dtype=float).reshape(-1, len(names))
    n = int(rows.shape[0])
    out: dict[str, Any] = {"count": n}
    for j, key in enumerate(names):
        vals = rows[:, j]
        if not n:
            out[key] = {"worst": math.nan, "median": math.nan, "best": math.nan, "mean": math.nan}
            continue
        out[key] = {
            "worst": float(np.max(vals)),
            "median": float(np.median(vals)),
            "best": float(np.min(vals)),
            "mean": float(np.mean(vals)) if np.all(np.isfinite(vals)) else math.inf,
        }
    out["settled_fraction"] = float(np.mean(np.isfinite(rows[:, 0]))) if n else 1.0
    return out
