"""Figures of a margins study (:mod:`tuner.analysis.margin_study`): the Nyquist curves of
the loop broken at the plant input with the disk-margin exclusion region, and the disk
margin against frequency (worst and median over the scenarios, the flexible modes marked),
as MATLAB's ``diskmarginplot`` / ``wcdiskmarginplot`` draw them.

The functions read a :class:`~tuner.analysis.margin_study.MarginStudy` through its
attributes only (this layer does not import the analysis); matplotlib is imported when a
figure is drawn.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["exclusion_disk", "plot_disk_envelope", "plot_nyquist"]

READING_STYLE = {"gauge": "tab:blue", "tip": "tab:green"}


def exclusion_disk(alpha: float) -> tuple[float, float]:
    """Centre and radius of the region L must avoid for a balanced (skew 0) disk margin
    ``alpha`` < 2: the image under f -> -1/f of the gain-and-phase disk, which meets the
    real axis at -(2 + alpha) / (2 - alpha) and -(2 - alpha) / (2 + alpha)."""
    a = min(float(alpha), 1.999)
    lo, hi = -(2 + a) / (2 - a), -(2 - a) / (2 + a)
    return (lo + hi) / 2, (hi - lo) / 2


def _nyquist_panel(ax: Axes, study: Any, src: str, lim: tuple[float, ...], legend: bool) -> None:
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle

    c = study.curves[src]
    L = c["L"]  # each row on its own grid (dense at the modes); ends at the Nyquist frequency
    # only what the panel shows (with one point either side), so that drawing stays quick
    x0, x1, y0, y1 = lim
    pad = 0.5 * max(x1 - x0, y1 - y0)
    inside = (L.real > x0 - pad) & (L.real < x1 + pad) & (np.abs(L.imag) < max(-y0, y1) + pad)
    near = inside | np.roll(inside, 1, axis=1) | np.roll(inside, -1, axis=1)
    segs = []
    for row, keep in zip(L, near, strict=True):
        pts = np.where(keep, row, np.nan + 0j)
        segs.append(np.column_stack([pts.real, pts.imag]))
        segs.append(np.column_stack([pts.real, -pts.imag]))  # negative frequencies
    ax.add_collection(
        LineCollection(segs, colors=READING_STYLE[src], linewidths=0.3, alpha=0.06, zorder=1)
    )
    alpha = study.worst[src]["disk"]["value"]
    centre, radius = exclusion_disk(alpha)
    ax.add_patch(
        Circle(
            (centre, 0),
            radius,
            facecolor="tab:red",
            edgecolor="tab:red",
            alpha=0.25,
            zorder=2,
            label=f"exclusion disk of the worst disk margin α = {alpha:.3f} "
            f"(±{study.worst[src]['disk']['gain_db']:.2f} dB, "
            f"±{study.worst[src]['disk']['phase_deg']:.1f} deg at once)",
        )
    )
    worst = c["worst_L"]
    w = study.worst[src]["disk"]
    ax.plot(
        worst.real,
        worst.imag,
        color="k",
        lw=1.2,
        zorder=3,
        label=f"worst plant ({w['set']} #{w['index']}), ω > 0",
    )
    ax.plot(worst.real, -worst.imag, color="k", lw=0.8, ls=":", zorder=3, label="its ω < 0")
    ax.plot([-1], [0], "r+", ms=12, mew=2, zorder=4, label="critical point -1")
    ax.axhline(0, color="0.6", lw=0.5, zorder=0)
    ax.axvline(0, color="0.6", lw=0.5, zorder=0)
    ax.set_xlim(lim[0], lim[1])
    ax.set_ylim(lim[2], lim[3])
    ax.set_aspect("equal")
    ax.set_xlabel("Re L(e^{jωT})")
    ax.set_ylabel("Im L(e^{jωT})")
    ax.grid(True, lw=0.3)
    if legend:
        ax.legend(loc="upper left", fontsize=7, framealpha=0.9)


def plot_nyquist(study: Any, title: str = "") -> Figure:
    """Nyquist curves of L for every scenario of the study (thin), the worst plant (black),
    -1 and the exclusion disk of the worst disk margin; one row per reading, an overview
    and a zoom on -1."""
    import matplotlib.pyplot as plt

    readings = list(study.curves)
    fig, axes = plt.subplots(len(readings), 2, figsize=(12, 5.6 * len(readings)), squeeze=False)
    n = sum(study.counts.values())
    for row, src in zip(axes, readings, strict=True):
        _nyquist_panel(row[0], study, src, (-3.0, 2.0, -2.5, 2.5), legend=True)
        row[0].set_title(f"{src} reading: {n} plants (overview)", fontsize=10)
        _, radius = exclusion_disk(study.worst[src]["disk"]["value"])
        r = max(0.05, 3 * study.worst[src]["modulus"]["value"], 2.5 * radius)
        _nyquist_panel(row[1], study, src, (-1 - r, -1 + r, -r, r), legend=False)
        closest = study.worst[src]["modulus"]["value"]
        row[1].set_title(f"{src} reading: zoom on -1 (closest approach {closest:.3f})", fontsize=10)
    fig.suptitle(
        title
        or "Loop broken at the plant input, closed loop 1/(1 + L): Nyquist curves over the "
        "scenarios",
        fontsize=11,
    )
    fig.tight_layout()
    return fig


def plot_disk_envelope(study: Any, title: str = "") -> Figure:
    """Disk margin against frequency: worst and median over the scenarios per reading,
    the worst value marked, the flexible modes' frequency ranges over the scenarios
    shaded."""
    import matplotlib.pyplot as plt

    readings = list(study.curves)
    fig, axes = plt.subplots(len(readings), 1, figsize=(10, 3.8 * len(readings)), squeeze=False)
    for ax, src in zip(axes[:, 0], readings, strict=True):
        c = study.curves[src]
        f = c["f_hz"]
        lo, med = np.minimum(c["disk_worst"], 2.0), np.minimum(c["disk_median"], 2.0)
        colour = READING_STYLE[src]
        ax.fill_between(f, lo, med, color=colour, alpha=0.15, lw=0)
        ax.semilogx(f, lo, color=colour, lw=1.2, label="worst over the scenarios")
        ax.semilogx(f, med, color=colour, lw=1.0, ls="--", label="median")
        w = study.worst[src]["disk"]
        ax.axhline(w["value"], color="tab:red", lw=0.8, ls=":")
        ax.plot(
            [w["freq_hz"]],
            [w["value"]],
            "v",
            color="tab:red",
            label=f"worst disk margin (refined per plant) {w['value']:.3f} at "
            f"{w['freq_hz']:.1f} Hz "
            f"(±{w['gain_db']:.2f} dB, ±{w['phase_deg']:.1f} deg)",
        )
        found = study.search.get(src, {}).get("disk")
        if found and found["value"] < w["value"]:
            ax.axhline(
                found["value"],
                color="tab:red",
                lw=1.0,
                ls="--",
                label=f"worst-case search over the box: {found['value']:.3f}",
            )
        for k, (lo, hi) in enumerate(c["mode_bands_hz"]):
            if math.isfinite(lo):
                ax.axvspan(
                    lo,
                    hi,
                    color="0.5",
                    alpha=0.2,
                    lw=0,
                    label="link modes: frequency range over the scenarios" if k == 0 else None,
                )
                ax.text(
                    math.sqrt(lo * hi), 1.93, f"mode {k + 1}", ha="center", va="top", fontsize=7
                )
        ax.axvline(0.5 / study.dt, color="k", lw=0.6)
        ax.set_xlim(f[0], 0.5 / study.dt)
        ax.set_ylim(0, 2.0)
        ax.set_xlabel("frequency [Hz] (Nyquist frequency at the right edge)")
        ax.set_ylabel("disk margin α [-]")
        ax.set_title(f"{src} reading: {study.labels[src]}", fontsize=9)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(loc="lower left", fontsize=7, framealpha=0.9)
    fig.suptitle(
        title or "Balanced disk margin against frequency (loop broken at the plant input)",
        fontsize=11,
    )
    fig.tight_layout()
    return fig
