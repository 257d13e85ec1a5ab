"""Figures of a Monte Carlo validation (:mod:`tuner.analysis.montecarlo`): histograms, ECDFs
and the yield against the spec, every controller of the run on the same axes.

The functions take a :class:`tuner.analysis.montecarlo.MonteCarloResult` (read through its
attributes only: this layer does not import the analysis); matplotlib is imported when a
figure is drawn.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from tuner.plots.common import _legend_outside
from tuner.progress import format_yield

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["METRIC_LABELS", "PLOT_METRICS", "plot_ecdf", "plot_histograms", "plot_yield"]

METRIC_LABELS: dict[str, str] = {
    "settling_time_s": "settling time (2% band) [s]",
    "overshoot_pct": "overshoot [%]",
    "peak_tip_deflection_deg": "peak tip deflection |α| [deg]",
    "peak_alpha_read_deg": "peak deflection read by the gauge [deg]",
    "peak_command_V": "peak commanded voltage [V]",
    "saturated_fraction": "fraction of time saturated [-]",
    "iae": "IAE of tip error [rad s]",
    "ise": "ISE of tip error [rad² s]",
    "itae": "ITAE of tip error [rad s²]",
}
"""Axis label (with unit) of every metric of :data:`tuner.sim.metrics.METRIC_NAMES`."""

PLOT_METRICS = ("settling_time_s", "overshoot_pct", "peak_tip_deflection_deg", "peak_command_V")
"""The four metrics of the histogram and ECDF panels (2 x 2, in this order)."""


def _reference_lines(ax: Axes, metric: str, res: Any, vertical: bool) -> None:
    """The spec's limit of ``metric`` (dashed) and, for the voltage, the clamp (dotted)."""
    line = ax.axvline if vertical else ax.axhline
    limit = res.specification.limits().get(metric, math.inf)
    if math.isfinite(limit):
        unit = METRIC_LABELS[metric].rsplit("[", 1)[-1].rstrip("]")
        line(limit, color="k", ls="--", lw=1.2, label=f"spec ≤ {limit:g} {unit}")
    if metric == "peak_command_V":
        vmax = res.spec.v_max
        line(vmax, color="tab:red", ls=":", lw=1.2, label=f"{vmax:g} V limit")


def _finite(col: np.ndarray) -> tuple[np.ndarray, int]:
    """The finite entries of ``col`` and how many were not finite."""
    fin = col[np.isfinite(col)]
    return fin, int(col.size - fin.size)


def _histogram_bins(metric: str, finite: np.ndarray) -> tuple[Any, bool]:
    """Common bins of one panel (50, log-spaced for a voltage spread > 30x) and whether the
    axis is logarithmic."""
    log = bool(
        metric == "peak_command_V" and finite.size and finite.max() / max(finite.min(), 1e-9) > 30
    )
    if not finite.size:
        return 10, log
    lo, hi = float(finite.min()), float(finite.max())
    if log:
        return np.geomspace(max(lo, 1e-3), hi * 1.01, 50), log
    return np.linspace(lo, hi if hi > lo else lo + 1.0, 50), log


def plot_histograms(res: Any) -> Figure:
    """Histograms of settling time, overshoot, peak |alpha| and peak voltage per controller
    (``res``: a :class:`~tuner.analysis.montecarlo.MonteCarloResult`)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    for ax, metric in zip(axes.ravel(), PLOT_METRICS, strict=True):
        cols = {n: _finite(c.column(metric)) for n, c in res.controllers.items()}
        finite = np.concatenate([v for v, _ in cols.values()] + [np.zeros(0)])
        bins, log = _histogram_bins(metric, finite)
        for name, (vals, _) in cols.items():
            ax.hist(vals, bins=bins, histtype="step", lw=1.5, label=name)
        unsettled = [f"{n} {k}" for n, (_, k) in cols.items() if k]
        if metric == "settling_time_s" and unsettled:  # not in the legend: one entry each
            ax.set_title(f"not settled (not drawn): {', '.join(unsettled)}", fontsize=8)
        if log:
            ax.set_xscale("log")
        _reference_lines(ax, metric, res, vertical=True)
        ax.set_xlabel(METRIC_LABELS[metric])
        ax.set_ylabel("samples")
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"Monte Carlo on the {res.model}: {res.samples} iid plants of the uncertainty box "
        f"(seed {res.seed}), {math.degrees(res.spec.theta_d):g} deg step, "
        f"±{res.spec.v_max:g} V clamp"
    )
    fig.tight_layout()
    _legend_outside(fig, axes.ravel(), ncol=3)
    return fig


def plot_ecdf(res: Any) -> Figure:
    """Empirical CDFs of the same four metrics, every controller on one axis per metric
    (``res``: a :class:`~tuner.analysis.montecarlo.MonteCarloResult`).

    A curve that ends below 1 is the share of plants that never settle within the record.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    for ax, metric in zip(axes.ravel(), PLOT_METRICS, strict=True):
        log = False
        never: list[str] = []
        for name, c in res.controllers.items():
            col = c.column(metric)
            vals = np.sort(col[np.isfinite(col)])
            y = np.arange(1, vals.size + 1) / col.size
            if vals.size < col.size:
                never.append(f"{name} {100 * (1 - vals.size / col.size):.0f}%")
            ax.step(vals, y, where="post", lw=1.5, label=name)
        if never:  # in the panel's title: the legend has one entry per controller
            ax.set_title(f"never settle: {', '.join(never)}", fontsize=8)
            if metric == "peak_command_V" and vals.size and vals.max() > 30 * max(vals.min(), 1e-9):
                log = True
        if metric == "peak_command_V":
            spread = np.concatenate([c.column(metric) for c in res.controllers.values()])
            if np.nanmax(spread) > 30 * max(np.nanmin(spread), 1e-9) or log:
                ax.set_xscale("log")
        _reference_lines(ax, metric, res, vertical=True)
        ax.set_xlabel(METRIC_LABELS[metric])
        ax.set_ylabel("fraction of plants ≤ x")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"Monte Carlo ECDFs on the {res.model}, {res.samples} iid plants (seed {res.seed})"
    )
    fig.tight_layout()
    _legend_outside(fig, axes.ravel(), ncol=3)
    return fig


def plot_yield(res: Any) -> Figure:
    """Yield against the spec per controller, with the bound on the violation probability
    (``res``: a :class:`~tuner.analysis.montecarlo.MonteCarloResult`)."""
    import matplotlib.pyplot as plt

    names = list(res.controllers)
    yields = [100 * res.controllers[n].yield_fraction for n in names]
    lower = [100 * (1 - res.controllers[n].bound) for n in names]
    fig, ax = plt.subplots(figsize=(max(5.5, 1.6 * len(names) + 2), 4.2))
    x = np.arange(len(names))
    ax.bar(x, yields, color="tab:blue", alpha=0.8, label="measured yield")
    ax.hlines(
        lower,
        x - 0.3,
        x + 0.3,
        color="k",
        lw=2,
        zorder=3,
        label=f"yield lower bound ({100 * res.confidence:g}% confidence)",
    )
    for xi, n in zip(x, names, strict=True):
        c = res.controllers[n]
        ax.annotate(
            f"{format_yield(res.samples - c.violations, res.samples)}\n"
            f"P(viol.) ≤ {100 * c.bound:.3g}%",
            (xi, min(100.0, 100 * c.yield_fraction)),
            textcoords="offset points",
            xytext=(0, 4),
            ha="center",
            fontsize=8,
        )
    ax.set_xticks(x, names)
    ax.set_ylim(0, 118)
    ax.set_ylabel("plants meeting the spec [%]")
    ax.set_title(
        f"Yield against {res.specification.describe()}\n({res.samples} iid plants, {res.model})",
        fontsize=9,
    )
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    _legend_outside(fig, [ax], ncol=2)
    return fig
