"""Figures for people: labelled axes with units, legends, the voltage limit and the 2% band.

The style helpers every figure of :mod:`tuner.plots` shares live here: :func:`save_figure`,
the set-point with its settling band (:func:`_band`), the symmetric limit lines
(:func:`_limit`), the median and min-max envelope over scenarios (:func:`_envelope`) and the
legends outside the axes, so that they never cover data (:func:`_legend_below`,
:func:`_legend_outside` under the figure, :func:`_legend_under_each` under each panel); the
ones with a leading underscore are for the modules of this package. matplotlib is imported
inside the functions that draw, so importing :mod:`tuner` neither loads it nor changes its
backend.
"""

from __future__ import annotations

import io
import math
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from plant._io import atomic_write_bytes
from tuner.sim.closed_loop import SimulationResult

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.legend import Legend
    from matplotlib.lines import Line2D

__all__ = [
    "BAND",
    "plot_damping_scan",
    "plot_envelope",
    "plot_paper_layout",
    "plot_response",
    "plot_spec_envelope",
    "save_figure",
]

BAND = 0.02
"""Half-width of the settling band, relative to the step (2 %)."""


def save_figure(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Save ``fig`` as PNG (120 dpi) atomically to ``path`` and close it; returns the path.
    A figure made without pyplot (:func:`plot_response`) needs no closing, and pyplot is not
    imported for it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt = sys.modules.get("matplotlib.pyplot")
    if plt is not None:
        plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------- style helpers
def _band(ax: Axes, theta_d: float, t_end: float, label: bool = True) -> None:
    """The set-point ``theta_d`` [rad] drawn in deg with the 2 % band; x from 0 to ``t_end``
    [s]."""
    ref = math.degrees(theta_d)
    half = BAND * abs(ref)
    ax.axhline(ref, color="k", lw=0.8, ls="--", label="set-point" if label else None)
    ax.axhspan(
        ref - half, ref + half, color="tab:green", alpha=0.15, label="2% band" if label else None
    )
    ax.set_xlim(0, t_end)


def _limit(
    ax: Axes, v_max: float, label: bool = True, *, text: str | None = None, lw: float = 1.0
) -> None:
    """Dotted red lines (width ``lw``) at +-``v_max``; when ``label``, the legend names the
    upper one ``text`` (default ``"±v_max V limit"``, for a voltage limit [V])."""
    text = f"±{v_max:g} V limit" if text is None else text
    for s in (1, -1):
        ax.axhline(
            s * v_max, color="tab:red", lw=lw, ls=":", label=text if (label and s == 1) else None
        )


GROUP_COLORS = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:cyan")
"""Colours of the laws of the envelope figures, in order (green and red are the band's and
the limits')."""


def _envelope(
    ax: Axes,
    t: np.ndarray,
    data: np.ndarray,
    label: str,
    *,
    color: str | None = None,
    zorder: float = 2.0,
    lw: float = 1.1,
) -> Line2D:
    """The median of ``data`` (scenarios x time) and its min-max band, in one colour."""
    (line,) = ax.plot(
        t, np.median(data, axis=0), lw=lw, color=color, zorder=zorder, label=f"{label} (median)"
    )
    ax.fill_between(
        t,
        data.min(axis=0),
        data.max(axis=0),
        color=line.get_color(),
        alpha=0.25,
        zorder=zorder,
        label=f"{label} (min-max, {data.shape[0]} scenarios)",
    )
    return line


def _legend_below(fig: Figure, handles: Sequence[Any], ncol: int) -> None:
    """One legend for every panel, centred below them, without a frame."""
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=8, frameon=False)


def _legend_outside(
    fig: Figure, axes: Sequence[Axes], *, ncol: int | None = None, fontsize: float = 8
) -> Legend | None:
    """One legend for every entry of ``axes`` (each label once, in the order drawn), centred
    under the figure, outside every axes, so that it never covers data; ``ncol`` default: up
    to 3. Call it after the layout (``fig.tight_layout()``): :func:`save_figure` keeps the
    legend in the saved image (tight bounding box). None when nothing is labelled."""
    entries: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            entries.setdefault(label, handle)
    if not entries:
        return None
    return fig.legend(
        list(entries.values()),
        list(entries),
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),
        ncol=ncol or min(3, len(entries)),
        fontsize=fontsize,
        frameon=False,
    )


def _legend_under_each(fig: Figure, axes: Sequence[Axes], *, fontsize: float = 7) -> None:
    """A legend of each of ``axes`` (its own entries) centred under it, below its tick and
    axis labels, outside every axes; for panels whose entries differ. Call it after the
    layout (``fig.tight_layout()``)."""
    renderer = fig.canvas.get_renderer()
    to_fig = fig.transFigure.inverted()
    for ax in axes:
        handles, labels = ax.get_legend_handles_labels()
        if not handles:
            continue
        bb = ax.get_tightbbox(renderer).transformed(to_fig)
        fig.legend(
            handles,
            labels,
            loc="upper center",
            bbox_to_anchor=(0.5 * (bb.x0 + bb.x1), bb.y0),
            fontsize=fontsize,
            frameon=False,
        )


def _legend_right_each(axes: Sequence[Axes], *, fontsize: float = 7) -> None:
    """A legend of each of ``axes`` (its own entries) right of it, outside the axes, for
    stacked panels whose entries differ; call it before the layout (``fig.tight_layout()``
    makes room for them)."""
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(
                loc="upper left",
                bbox_to_anchor=(1.01, 1.0),
                borderaxespad=0.0,
                fontsize=fontsize,
                frameon=False,
            )


# --------------------------------------------------------------------------- responses
def plot_response(result: SimulationResult, title: str = "") -> Figure:
    """Tip angle with the 2% band, tip deflection, commanded and applied voltage.

    A bare :class:`~matplotlib.figure.Figure` on an Agg canvas, not pyplot's: ``cltune
    simulate`` does not import pyplot (docs/performance.md, "Light commands")."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 8.5))
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    t = result.t
    t_end = float(t[-1])
    _band(ax1, result.spec.theta_d, t_end)
    ax1.plot(t, [math.degrees(v) for v in result.tip], label="tip angle θ+α")
    ax1.plot(t, [math.degrees(v) for v in result.theta], lw=0.9, alpha=0.7, label="hub angle θ")
    ax1.set_ylabel("angle [deg]")
    ax2.plot(
        t, [math.degrees(v) for v in result.alpha], color="tab:purple", label="tip deflection α"
    )
    ax2.set_ylabel("α [deg]")
    ax3.plot(t, result.v_cmd, color="tab:gray", lw=0.9, label="commanded V")
    ax3.plot(t, result.v_applied, color="tab:blue", label="applied V")
    _limit(ax3, result.spec.v_max)
    ax3.set_ylabel("voltage [V]")
    ax3.set_xlabel("time [s]")
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
    fig.suptitle(title or result.label)
    fig.tight_layout()
    _legend_outside(fig, (ax1, ax2, ax3), ncol=4)
    return fig


def plot_paper_layout(
    results: Sequence[SimulationResult], labels: Sequence[str], title: str = ""
) -> Figure:
    """The paper's figure layout: (a) tracking of the reference, (b) control effort.

    One colour per case in both panels; a shared legend below the panels.
    """
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.6))
    t_end = max(float(r.t[-1]) for r in results)
    _band(ax1, results[0].spec.theta_d, t_end)
    for r, lab in zip(results, labels, strict=True):
        (line,) = ax1.plot(r.t, [math.degrees(v) for v in r.tip], lw=1.2, label=lab)
        ax2.plot(r.t, r.v_applied, lw=1.0, color=line.get_color())
    _limit(ax2, results[0].spec.v_max)
    ax1.set_title("(a) tracking reference input")
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("tip angle θ+α [deg]")
    ax2.set_title("(b) control effort (applied voltage)")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("applied voltage [V]")
    ax2.set_xlim(0, t_end)
    ax2.set_ylim(-1.25 * results[0].spec.v_max, 1.25 * results[0].spec.v_max)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    handles = ax1.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    _legend_below(fig, handles, ncol=min(4, len(handles)))
    if title:
        fig.suptitle(title)
    rows = math.ceil(len(handles) / min(4, len(handles)))
    fig.tight_layout(rect=(0, 0.02 + 0.04 * rows, 1, 1))
    return fig


def _curves(ax: Axes, t: np.ndarray, data: np.ndarray, label: str, k: int) -> None:
    """Group ``k`` (its colour from :data:`GROUP_COLORS`; later ones thinner, on top): one record
    (``data`` 1 x time) as the curve itself, more as :func:`_envelope`."""
    color = GROUP_COLORS[k % len(GROUP_COLORS)]
    lw, zorder = max(1.0, 2.0 - 0.6 * k), 2.0 + 0.1 * k  # identical laws stay visible
    if data.shape[0] == 1:
        ax.plot(t, data[0], lw=lw, color=color, zorder=zorder, label=label)
    else:
        _envelope(ax, t, data, label, color=color, zorder=zorder, lw=lw)


def plot_envelope(groups: dict[str, Sequence[SimulationResult]], title: str = "") -> Figure:
    """Envelope (min-max band and median) of tip angle, tip deflection and applied voltage
    over scenarios, one colour per group (label -> results; one result: its curve); one
    legend under the panels."""
    import matplotlib.pyplot as plt

    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(8, 8.5), sharex=True)
    first = next(iter(groups.values()))[0]
    t = first.t
    _band(ax1, first.spec.theta_d, float(t[-1]))
    for k, (label, results) in enumerate(groups.items()):
        tip = np.degrees(np.array([r.tip for r in results]))
        alpha = np.degrees(np.array([r.alpha for r in results]))
        volts = np.array([r.v_applied for r in results])
        for ax, data in ((ax1, tip), (ax2, alpha), (ax3, volts)):
            _curves(ax, t, data, label, k)
    _limit(ax3, first.spec.v_max)
    ax1.set_ylabel("tip angle θ+α [deg]")
    ax2.set_ylabel("tip deflection α [deg]")
    ax3.set_ylabel("applied voltage [V]")
    ax3.set_xlabel("time [s]")
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    _legend_outside(fig, (ax1, ax2, ax3), ncol=2)
    return fig


def _spec_limits(
    axes: Sequence[Axes],
    ref: float,
    *,
    band: float,
    overshoot_pct_max: float,
    peak_alpha_deg_max: float,
    v_max: float,
) -> None:
    """The set-point ``ref`` [deg] with the settling band and the overshoot limit (first
    panel), the deflection limit (the two alpha panels) and the clamp (the voltage panel)."""
    half = band * abs(ref)
    ax = axes[0]
    ax.axhline(ref, color="k", lw=0.8, ls="--", label="set-point")
    ax.axhspan(ref - half, ref + half, color="tab:green", alpha=0.15, label=f"{band:.0%} band")
    ax.axhline(
        ref * (1 + overshoot_pct_max / 100),
        color="tab:red",
        lw=1.0,
        ls=":",
        label=f"{overshoot_pct_max:g} % overshoot limit",
    )
    for a in axes[1:3]:
        _limit(a, peak_alpha_deg_max, text=f"±{peak_alpha_deg_max:g} deg limit")
    _limit(axes[3], v_max)


def plot_spec_envelope(
    groups: dict[str, object],
    *,
    peak_alpha_deg_max: float,
    overshoot_pct_max: float,
    band: float,
    title: str = "",
) -> Figure:
    """Envelopes (min-max over scenarios, and the median) of one step on the sampled loop,
    against the specification: tip angle with the settling band and the overshoot limit,
    alpha as the gauge reads it and true with the deflection limit, the applied voltage
    with the clamp. ``groups``: label -> :class:`tuner.sim.sampled_loop.LoopRecords` (same step).
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(8, 10.5), sharex=True)
    first: Any = next(iter(groups.values()))
    every = max(1, first.t.size // 1000)  # ~1000 points per curve are plenty on screen
    t = first.t[::every]
    _spec_limits(
        axes,
        math.degrees(first.theta_d),
        band=band,
        overshoot_pct_max=overshoot_pct_max,
        peak_alpha_deg_max=peak_alpha_deg_max,
        v_max=first.v_max,
    )
    for k, (label, rec) in enumerate(groups.items()):
        applied = np.clip(rec.v_cmd, -rec.v_max, rec.v_max)
        channels = (np.degrees(rec.tip), np.degrees(rec.alpha_meas), np.degrees(rec.alpha), applied)
        for a, d in zip(axes, (c[:, ::every] for c in channels), strict=True):
            _curves(a, t, d, label, k)
    axes[0].set_ylabel("tip angle θ+α [deg]")
    axes[1].set_ylabel("α as the gauge reads it [deg]")
    axes[2].set_ylabel("true tip deflection α [deg]")
    axes[3].set_ylabel("applied voltage [V]")
    axes[3].set_xlabel("time [s]")
    for a in axes:
        a.grid(alpha=0.3)
        a.set_xlim(0, float(t[-1]))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    _legend_outside(fig, axes, ncol=2)
    return fig


def plot_damping_scan(scan: Mapping[str, Any]) -> Figure:
    """Smallest closed-loop damping ratio against c0 (log axis), one curve per epsilon and
    friction mode, the paper's c0 range shaded. ``scan``: the ``damping_vs_c0.json`` document
    (``c0`` and ``curves`` of ``epsilon``, ``friction`` and ``min_zeta``)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for curve in scan["curves"]:
        friction = curve["friction"]
        ax.semilogx(
            scan["c0"],
            curve["min_zeta"],
            ls="-" if friction == "compensate" else "--",
            label=f"ε={curve['epsilon']:g}, friction {friction}",
        )
    ax.axvspan(0.15, 0.25, color="tab:orange", alpha=0.2, label="paper's c0 range 0.15-0.25")
    ax.set_xlabel("damping-injection gain c0 [-]")
    ax.set_ylabel("smallest closed-loop damping ratio ζ [-]")
    ax.set_title("Damping of the unsaturated CL loop (Table 1, a = (108, -100, 101))")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    _legend_outside(fig, [ax])
    return fig
