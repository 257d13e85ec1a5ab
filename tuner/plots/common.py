"""Figures for people: labelled axes with units, legends, the voltage limit and the 2% band."""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from plant._io import atomic_write_bytes
from tuner.sim.closed_loop import SimulationResult

__all__ = [
    "plot_envelope",
    "plot_paper_layout",
    "plot_response",
    "plot_spec_envelope",
    "plot_spec_pareto",
    "save_figure",
]

BAND = 0.02


def save_figure(fig: plt.Figure, path: str | os.PathLike[str]) -> Path:
    """Save ``fig`` as PNG atomically and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _band(ax: plt.Axes, theta_d: float, t_end: float, label: bool = True) -> None:
    ref = math.degrees(theta_d)
    half = BAND * abs(ref)
    ax.axhline(ref, color="k", lw=0.8, ls="--", label="set-point" if label else None)
    ax.axhspan(
        ref - half, ref + half, color="tab:green", alpha=0.15, label="2% band" if label else None
    )
    ax.set_xlim(0, t_end)


def _limit(ax: plt.Axes, v_max: float, label: bool = True) -> None:
    for s in (1, -1):
        ax.axhline(
            s * v_max,
            color="tab:red",
            lw=1.0,
            ls=":",
            label=f"±{v_max:g} V limit" if (label and s == 1) else None,
        )


def plot_response(result: SimulationResult, title: str = "") -> plt.Figure:
    """Tip angle with the 2% band, tip deflection, commanded and applied voltage."""
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(8, 8.5), sharex=True)
    t = result.t
    t_end = float(t[-1])
    _band(ax1, result.spec.theta_d, t_end)
    ax1.plot(t, [math.degrees(v) for v in result.tip], label="tip angle θ+α")
    ax1.plot(t, [math.degrees(v) for v in result.theta], lw=0.9, alpha=0.7, label="hub angle θ")
    ax1.set_ylabel("angle [deg]")
    ax1.legend(loc="lower right", fontsize=8)
    ax2.plot(
        t, [math.degrees(v) for v in result.alpha], color="tab:purple", label="tip deflection α"
    )
    ax2.set_ylabel("α [deg]")
    ax2.legend(loc="upper right", fontsize=8)
    ax3.plot(t, result.v_cmd, color="tab:gray", lw=0.9, label="commanded V")
    ax3.plot(t, result.v_applied, color="tab:blue", label="applied V")
    _limit(ax3, result.spec.v_max)
    ax3.set_ylabel("voltage [V]")
    ax3.set_xlabel("time [s]")
    ax3.legend(loc="upper right", fontsize=8)
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
    fig.suptitle(title or result.label)
    fig.tight_layout()
    return fig


def plot_paper_layout(
    results: Sequence[SimulationResult], labels: Sequence[str], title: str = ""
) -> plt.Figure:
    """The paper's figure layout: (a) tracking of the reference, (b) control effort.

    One colour per case in both panels; a shared legend below the panels.
    """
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
    fig.legend(
        handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=8, frameon=False
    )
    if title:
        fig.suptitle(title)
    rows = math.ceil(len(handles) / min(4, len(handles)))
    fig.tight_layout(rect=(0, 0.02 + 0.04 * rows, 1, 1))
    return fig


def plot_envelope(groups: dict[str, Sequence[SimulationResult]], title: str = "") -> plt.Figure:
    """Envelope (min-max band and median) of tip angle and tip deflection over scenarios."""
    import numpy as np

    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(8, 8.5), sharex=True)
    first = next(iter(groups.values()))[0]
    t = first.t
    _band(ax1, first.spec.theta_d, float(t[-1]))
    for label, results in groups.items():
        tip = np.degrees(np.array([r.tip for r in results]))
        alpha = np.degrees(np.array([r.alpha for r in results]))
        volts = np.array([r.v_applied for r in results])
        for ax, data in ((ax1, tip), (ax2, alpha), (ax3, volts)):
            (line,) = ax.plot(t, np.median(data, axis=0), lw=1.1, label=f"{label} (median)")
            ax.fill_between(
                t,
                data.min(axis=0),
                data.max(axis=0),
                color=line.get_color(),
                alpha=0.25,
                label=f"{label} (min-max, {len(results)} scenarios)",
            )
    _limit(ax3, first.spec.v_max)
    ax1.set_ylabel("tip angle θ+α [deg]")
    ax2.set_ylabel("tip deflection α [deg]")
    ax3.set_ylabel("applied voltage [V]")
    ax3.set_xlabel("time [s]")
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
    ax1.legend(fontsize=7, loc="lower right")
    ax3.legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_spec_envelope(
    groups: dict[str, object],
    *,
    peak_alpha_deg_max: float,
    overshoot_pct_max: float,
    band: float,
    title: str = "",
) -> plt.Figure:
    """Envelopes (min-max over scenarios, and the median) of one step on the sampled loop,
    against the specification: tip angle with the settling band and the overshoot limit,
    alpha as the gauge reads it and true with the deflection limit, the applied voltage
    with the clamp. ``groups``: label -> :class:`tuner.sim.sampled_loop.LoopRecords` (same step).
    """
    import numpy as np

    fig, axes = plt.subplots(4, 1, figsize=(8, 10.5), sharex=True)
    first = next(iter(groups.values()))
    every = max(1, first.t.size // 1000)  # ~1000 points per curve are plenty on screen
    t, ref = first.t[::every], math.degrees(first.theta_d)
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
    for k, s in enumerate((1, -1)):
        for a in axes[1:3]:
            a.axhline(
                s * peak_alpha_deg_max,
                color="tab:red",
                lw=1.0,
                ls=":",
                label=f"±{peak_alpha_deg_max:g} deg limit" if k == 0 else None,
            )
    _limit(axes[3], first.v_max)
    for label, rec in groups.items():
        applied = np.clip(rec.v_cmd, -rec.v_max, rec.v_max)
        data = tuple(
            d[:, ::every]
            for d in (
                np.degrees(rec.tip),
                np.degrees(rec.alpha_meas),
                np.degrees(rec.alpha),
                applied,
            )
        )
        for a, d in zip(axes, data, strict=True):
            if d.shape[0] == 1:  # one record: the curve itself, no envelope
                a.plot(t, d[0], lw=1.1, label=label)
                continue
            (line,) = a.plot(t, np.median(d, axis=0), lw=1.1, label=f"{label} (median)")
            a.fill_between(
                t,
                d.min(axis=0),
                d.max(axis=0),
                color=line.get_color(),
                alpha=0.25,
                label=f"{label} (min-max, {d.shape[0]} scenarios)",
            )
    axes[0].set_ylabel("tip angle θ+α [deg]")
    axes[1].set_ylabel("α as the gauge reads it [deg]")
    axes[2].set_ylabel("true tip deflection α [deg]")
    axes[3].set_ylabel("applied voltage [V]")
    axes[3].set_xlabel("time [s]")
    for a in axes:
        a.grid(alpha=0.3)
        a.set_xlim(0, float(t[-1]))
    axes[0].legend(fontsize=7, loc="lower right")
    for a in axes[1:]:
        a.legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_spec_pareto(doc: dict) -> plt.Figure:
    """Minimum worst-case settling time against the deflection limit (the spec sweep of
    :mod:`tuner.analysis.spec_pareto`), each point marked by its high-fidelity verdict, with the
    paper, PFL and LQR as reference points."""
    fig, ax = plt.subplots(figsize=(8, 5.5))
    pts = [p for p in doc["points"] if p["met"]]
    if pts:
        x = [p["peak_alpha_deg_max"] for p in pts]
        y = [p["worst_settling_s"] for p in pts]
        ax.plot(x, y, color="tab:blue", lw=1.2, label="minimum worst-case settling (tuning + pool)")
        for verdict, marker, color in (("pass", "o", "tab:green"), ("fail", "X", "tab:red")):
            sel = [p for p in pts if p["verdict"] == verdict]
            if sel:
                ax.scatter(
                    [p["peak_alpha_deg_max"] for p in sel],
                    [p["worst_settling_s"] for p in sel],
                    marker=marker,
                    s=60,
                    color=color,
                    zorder=3,
                    label=f"stable at every corner and high fidelity meets the spec: {verdict}",
                )
        hy = [p["holdout"]["worst"]["settling_time_s"] for p in pts]
        ax.plot(x, hy, ls="--", color="tab:gray", marker=".", label="same gains, hold-out worst")
    bad = [p["peak_alpha_deg_max"] for p in doc["points"] if not p["met"]]
    top = max([p["worst_settling_s"] for p in pts] + [1.0]) * 1.5
    for r_name, marker in (("paper eps=30", "s"), ("PFL", "^"), ("LQR", "D")):
        r = doc["references"].get(r_name)
        if r is None:
            continue
        yv = r["worst_settling_s"] if math.isfinite(r["worst_settling_s"]) else top
        label = f"{r_name} (overshoot {r['overshoot_pct']:.0f} %)" + (
            "" if r["stable"] else ", unstable on the loop that runs"
        )
        if not math.isfinite(r["worst_settling_s"]):
            label += ", never settles: drawn at the top"
        ax.scatter(
            [r["peak_alpha_deg"]],
            [yv],
            marker=marker,
            s=70,
            edgecolor="k",
            facecolor="none" if not r["stable"] else "tab:orange",
            zorder=4,
            label=label,
        )
    for b in bad:
        ax.axvline(b, color="tab:red", alpha=0.15, lw=6)
    if bad:
        ax.plot(
            [],
            [],
            color="tab:red",
            alpha=0.3,
            lw=6,
            label="the tuner found no gains that meet the spec",
        )
    ax.set_xlabel("peak tip deflection: limit (sweep) or reached (references) [deg]")
    ax.set_ylabel("worst-case settling time, 2% band [s]")
    ax.set_ylim(0, top * 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center right")  # the front and LQR sit low and left
    spec = doc["spec"]
    ax.set_title(
        f"Spec sweep on the {doc['model']}\novershoot <= {spec['overshoot_pct_max']:g} %, "
        f"steps {', '.join(f'{s:g}' for s in spec['steps_deg'])} deg, clamp in the loop",
        fontsize=9,
    )
    fig.tight_layout()
    return fig
