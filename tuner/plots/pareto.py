"""Figures of the Pareto studies: the epsilon-constraint fronts and the (epsilon, c0) heat
maps of :mod:`tuner.analysis.pareto`, and the spec sweep of :mod:`tuner.analysis.spec_pareto`.

The figures take the analysis results as they are (sweeps, points and grids are read by
attribute, the spec sweep as its ``pareto.json`` document); this module imports none of the
analysis code.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from tuner.plots.common import _legend_outside, _legend_under_each
from tuner.sim.closed_loop import SimulationSpec

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

__all__ = ["MODE_STYLE", "plot_front", "plot_heatmaps", "plot_spec_pareto", "point_stable"]

MODE_STYLE: dict[str, tuple[str, str]] = {
    "epsilon,c0": ("tab:blue", "o"),
    "all": ("tab:orange", "s"),
}
"""Colour and marker of each tuning mode's front."""
_V_KEY = "worst_peak_command_V"
_HEATMAP_PANELS: tuple[tuple[str, str, str, bool], ...] = (
    ("worst_settling_time_s", "worst settling time [s]", "viridis", False),
    ("worst_peak_tip_deflection_deg", "worst peak tip deflection |α| [deg]", "magma", True),
    (_V_KEY, "worst peak commanded voltage [V]", "cividis", True),
)
"""Heat-map panels: metric, colour-bar label, colour map, log colour scale."""


# --------------------------------------------------------------------------- fronts
def plot_front(
    sweeps: Mapping[str, Any],
    front: Mapping[str, Sequence[Any]],
    paper: Mapping[str, Mapping[str, float]],
    *,
    spec: SimulationSpec,
    aggregate: str,
    n_scenarios: int,
) -> Figure:
    """(a) the surrogate fronts, (b) the exact worst-case fronts, the paper's gains marked.

    Parameters
    ----------
    sweeps : mapping of str to SweepResult
        Mode -> :class:`tuner.analysis.pareto.SweepResult` (its feasible points in (a)).
    front : mapping of str to list of ParetoPoint
        Mode -> the non-dominated points with their ``exact`` worst-case metrics.
    paper : mapping of str to dict
        Name -> the exact worst-case metrics of the paper's gains.
    spec : SimulationSpec
        The experiment: the step, the record length [s] (unsettled points sit at its edge)
        and the voltage limit [V] (marked on the colour bar).
    aggregate : str
        The robust aggregate of the surrogates (mean, worst or cvar), for the title.
    n_scenarios : int
        Scenarios of the exact metrics, for the axis label.

    Colour in (b): worst peak commanded voltage [V].
    """
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.2))
    _surrogate_panel(ax1, sweeps)
    _exact_panel(fig, ax2, front, paper, spec, n_scenarios)
    fig.suptitle(
        f"Pareto fronts, {aggregate} aggregation, {math.degrees(spec.theta_d):g} deg "
        f"step, ±{spec.v_max:g} V clamp"
    )
    fig.tight_layout()
    _legend_under_each(fig, (ax1, ax2))
    return fig


def _surrogate_panel(ax: Axes, sweeps: Mapping[str, Any]) -> None:
    """(a): f1 against f2 of every feasible solve, one line per mode (log axes)."""
    for mode, sw in sweeps.items():
        color, marker = MODE_STYLE[mode]
        pts = [p for p in sw.points if p.feasible]
        ax.plot(
            [p.f2 for p in pts],
            [p.f1 for p in pts],
            marker=marker,
            color=color,
            lw=1,
            label=f"mode {mode} ({len(pts)} feasible solves)",
        )
    ax.set_xlabel("deflection surrogate f2 (robust, normalised α terms) [-]")
    ax.set_ylabel("settling surrogate f1 (robust, normalised ITAE) [-]")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title("(a) ε-constraint fronts on the surrogates")
    ax.grid(alpha=0.3, which="both")


def _exact_panel(
    fig: Figure,
    ax: Axes,
    front: Mapping[str, Sequence[Any]],
    paper: Mapping[str, Mapping[str, float]],
    spec: SimulationSpec,
    n_scenarios: int,
) -> None:
    """(b): worst peak |alpha| against worst settling time of the fronts, coloured by the
    worst peak voltage (filled: stable; hollow and crossed in red: unstable on the loop that
    runs, :attr:`~tuner.analysis.pareto.ParetoPoint.stability`), and the paper's gains."""
    from matplotlib.colors import LogNorm

    volts = [p.exact[_V_KEY] for pts in front.values() for p in pts]
    volts += [d[_V_KEY] for d in paper.values()]
    norm = LogNorm(vmin=max(min(volts), 1e-2), vmax=max(max(volts), 1e-2 * 1.01))
    sc = None
    for mode, pts in front.items():
        color, marker = MODE_STYLE[mode]
        xs = [p.exact["worst_settling_time_s"] for p in pts]
        ys = [p.exact["worst_peak_tip_deflection_deg"] for p in pts]
        ax.plot(xs, ys, color=color, lw=1, zorder=1, label=f"front, mode {mode} ({len(pts)})")
        stable = [p.stability.get("stable", True) for p in pts]
        sc = ax.scatter(
            [x for x, ok in zip(xs, stable, strict=True) if ok],
            [y for y, ok in zip(ys, stable, strict=True) if ok],
            c=[p.exact[_V_KEY] for p, ok in zip(pts, stable, strict=True) if ok],
            cmap="viridis",
            norm=norm,
            marker=marker,
            edgecolors=color,
            s=45,
            zorder=2,
            gid=f"stable {mode}",
        )
        if not all(stable):
            _unstable_marks(ax, xs, ys, stable, marker, mode)
    _paper_marks(ax, paper, spec.duration)
    if sc is not None:
        _voltage_colorbar(fig, ax, sc, norm, spec.v_max)
    ax.set_xlim(0, spec.duration * 1.04)
    ax.set_yscale("log")
    ax.set_xlabel(f"worst settling time (2% band) over the {n_scenarios} scenarios [s]")
    ax.set_ylabel("worst peak tip deflection |α| [deg]")
    ax.set_title("(b) exact metrics (exact clamp), non-dominated points")
    ax.grid(alpha=0.3, which="both")


def _unstable_marks(
    ax: Axes,
    xs: Sequence[float],
    ys: Sequence[float],
    stable: Sequence[bool],
    marker: str,
    mode: str,
) -> None:
    """The front points whose gains are unstable on the loop that runs (or with the
    high-fidelity modes): hollow, crossed in red (gid ``"unstable <mode>"``)."""
    ux = [x for x, ok in zip(xs, stable, strict=True) if not ok]
    uy = [y for y, ok in zip(ys, stable, strict=True) if not ok]
    ax.scatter(
        ux,
        uy,
        marker=marker,
        s=70,
        facecolors="none",
        edgecolors="tab:red",
        linewidths=1.5,
        zorder=3,
        gid=f"unstable {mode}",
        label=f"UNSTABLE, mode {mode} ({len(ux)}): loop that runs or 5 modes",
    )
    ax.scatter(ux, uy, marker="x", s=35, color="tab:red", zorder=4)


def _paper_marks(ax: Axes, paper: Mapping[str, Mapping[str, float]], t_end: float) -> None:
    """The paper's gains as red crosses (at the right edge, ``t_end`` [s], when unsettled),
    annotated with their worst peak voltage."""
    for k, (name, d) in enumerate(paper.items()):
        ts = d["worst_settling_time_s"]
        y = d["worst_peak_tip_deflection_deg"]
        settled = math.isfinite(ts)
        x = ts if settled else t_end
        ax.scatter(
            [x],
            [y],
            marker="X" if settled else ">",
            s=110,
            color="tab:red",
            zorder=3,
            label=(f"{name}" + ("" if settled else f" (not settled in {t_end:g} s: at the edge)")),
        )
        ax.annotate(
            f"{name}\n{d[_V_KEY]:.0f} V",
            (x, y),
            textcoords="offset points",
            xytext=(-8, 6 + 10 * (k % 2)),
            ha="right",
            fontsize=7,
            color="tab:red",
        )


def _voltage_colorbar(fig: Figure, ax: Axes, mappable: Any, norm: LogNorm, v_max: float) -> None:
    """The colour bar of the worst peak voltage, the limit ``v_max`` [V] marked in red."""
    cb = fig.colorbar(mappable, ax=ax)
    cb.set_label(f"worst peak commanded voltage [V] (red: the {v_max:g} V limit)")
    if norm.vmin < v_max < norm.vmax:
        cb.ax.axhline(v_max, color="tab:red", lw=2)


# --------------------------------------------------------------------------- heat maps
def plot_heatmaps(
    grid: Any,
    *,
    spec: SimulationSpec,
    paper_points: Sequence[tuple[float, float]],
    optimum: tuple[float, float] | None = None,
    front: Sequence[Any] = (),
) -> Figure:
    """Worst settling time, worst peak |alpha| and worst peak voltage over the grid (log
    axes), the paper's points, the epsilon,c0 front and the optimum marked.

    Parameters
    ----------
    grid : GridResult
        :class:`tuner.analysis.pareto.GridResult`: the (epsilon, c0) axes, the fixed a1..a3
        (``base``), the metrics (rows c0, columns epsilon) and the number of scenarios.
    spec : SimulationSpec
        The experiment: the record length [s] (for the title) and the voltage limit [V]
        (a red contour and a mark on the colour bar).
    paper_points : sequence of (epsilon, c0)
        The paper's hand-tuned gains, drawn as white circles.
    optimum : (epsilon, c0), optional
        The tuned optimum, drawn as a red star.
    front : sequence of ParetoPoint
        The epsilon,c0 sweep, drawn as a line through its gains.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 5.2))
    for ax, panel in zip(axes, _HEATMAP_PANELS, strict=True):
        _heatmap(fig, ax, grid, panel, spec.v_max)
        _heatmap_marks(ax, paper_points, front, optimum)
        _log_cells(ax, grid)
        ax.set_xlabel("ε (potential shaping) [-]")
        ax.set_ylabel("c0 (damping injection) [-]")
    b = grid.base
    fig.suptitle(
        f"Exact worst-case metrics over {grid.scenarios} scenarios, a = ({b.a1:g}, {b.a2:g}, "
        f"{b.a3:g}) (the paper's); grey = not settled within {spec.duration:g} s"
    )
    fig.tight_layout()
    _legend_outside(fig, axes, ncol=4)
    return fig


def _heatmap(
    fig: Figure, ax: Axes, grid: Any, panel: tuple[str, str, str, bool], v_max: float
) -> None:
    """One metric over the grid with its colour bar (non-finite cells grey); on the voltage
    panel, the ``v_max`` [V] contour."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    key, label, cmap, log = panel
    data = grid.metrics[key]
    masked = np.ma.masked_invalid(data)
    cm = plt.get_cmap(cmap).with_extremes(bad="lightgrey")
    norm = LogNorm(vmin=max(np.nanmin(masked), 1e-3), vmax=np.nanmax(masked)) if log else None
    mesh = ax.pcolormesh(grid.epsilon, grid.c0, masked, cmap=cm, norm=norm, shading="nearest")
    cb = fig.colorbar(mesh, ax=ax)
    cb.set_label(label + (f" (red: {v_max:g} V)" if key == _V_KEY else ""))
    if key == _V_KEY and norm is not None and norm.vmin < v_max < norm.vmax:
        ax.contour(grid.epsilon, grid.c0, data, levels=[v_max], colors="tab:red", linewidths=1.5)
        cb.ax.axhline(v_max, color="tab:red", lw=2)
    if key == "worst_settling_time_s" and np.any(~np.isfinite(data)):
        ax.plot([], [], "s", color="lightgrey", label="never settles on some scenario")


def _heatmap_marks(
    ax: Axes,
    paper_points: Sequence[tuple[float, float]],
    front: Sequence[Any],
    optimum: tuple[float, float] | None,
) -> None:
    """The paper's (epsilon, c0), the epsilon,c0 sweep and the tuned optimum."""
    pe = np.array(paper_points)
    ax.scatter(
        pe[:, 0],
        pe[:, 1],
        marker="o",
        facecolors="w",
        edgecolors="k",
        s=36,
        linewidths=1.0,
        label="paper's (ε, c0), Figs. 2-10",
        zorder=3,
    )
    if front:
        ax.plot(
            [p.gains.epsilon for p in front],
            [p.gains.c0 for p in front],
            ".-",
            color="tab:cyan",
            ms=6,
            lw=1.2,
            label="ε,c0 ε-constraint sweep",
        )
    if optimum is not None:
        ax.scatter(
            [optimum[0]],
            [optimum[1]],
            marker="*",
            s=220,
            color="tab:red",
            edgecolors="k",
            label="tuned optimum (ε, c0)",
            zorder=4,
        )


def _log_cells(ax: Axes, grid: Any) -> None:
    """Log axes that end half a cell beyond the first and last grid values."""
    ax.set_xscale("log")
    ax.set_yscale("log")
    half_e = math.sqrt(grid.epsilon[1] / grid.epsilon[0])
    half_c = math.sqrt(grid.c0[1] / grid.c0[0])
    ax.set_xlim(grid.epsilon[0] / half_e, grid.epsilon[-1] * half_e)
    ax.set_ylim(grid.c0[0] / half_c, grid.c0[-1] * half_c)


# --------------------------------------------------------------------------- spec sweep
def point_stable(point: Mapping[str, Any]) -> bool:
    """Whether a spec-sweep point's gains are stable: its ``stable`` flag (the loop that
    runs and the high-fidelity modes, :mod:`tuner.analysis.spec_pareto`); a document
    without it: its ``loop_check`` verdict."""
    if "stable" in point:
        return bool(point["stable"])
    return point.get("loop_check", {}).get("verdict") == "pass"


def plot_spec_pareto(doc: Mapping[str, Any]) -> Figure:
    """Minimum worst-case settling time against the deflection limit (the spec sweep of
    :mod:`tuner.analysis.spec_pareto`, its ``pareto.json`` document): each point filled when
    its gains are stable (:func:`point_stable`), hollow with a red cross when not, ringed
    when the high-fidelity loop misses the spec; the paper, PFL and LQR as reference points.
    One legend under the axes."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    pts = [p for p in doc["points"] if p["met"]]
    if pts:
        _spec_front(ax, pts)
    top = max([p["worst_settling_s"] for p in pts] + [1.0]) * 1.5
    _spec_references(ax, doc["references"], top)
    bad = [p["peak_alpha_deg_max"] for p in doc["points"] if not p["met"]]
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
    spec = doc["spec"]
    ax.set_title(
        f"Spec sweep on the {doc['model']}\novershoot <= {spec['overshoot_pct_max']:g} %, "
        f"steps {', '.join(f'{s:g}' for s in spec['steps_deg'])} deg, clamp in the loop",
        fontsize=9,
    )
    fig.tight_layout()
    _legend_outside(fig, [ax], ncol=2, fontsize=7)
    return fig


_HOLLOW = {"marker": "o", "facecolors": "none"}
_SPEC_MARKS: dict[str, dict[str, Any]] = {
    "stable": {"marker": "o", "s": 60, "color": "tab:blue", "edgecolors": "k", "zorder": 3},
    "unstable": {**_HOLLOW, "s": 90, "edgecolors": "tab:red", "linewidths": 1.5, "zorder": 3},
    "hifi-miss": {**_HOLLOW, "s": 200, "edgecolors": "tab:purple", "linewidths": 1.0, "zorder": 2},
}
"""The marker of each kind of sweep point (its gid); unstable ones are also crossed."""


def _spec_front(ax: Axes, pts: Sequence[Mapping[str, Any]]) -> None:
    """The sweep's points that met the spec: the front, each point's stability (filled:
    stable; hollow and crossed: not), a ring where the high-fidelity loop misses the spec,
    and the same gains' hold-out worst. The point artists carry the gid ``"stable"``,
    ``"unstable"`` and ``"hifi-miss"``."""
    x = [p["peak_alpha_deg_max"] for p in pts]
    y = [p["worst_settling_s"] for p in pts]
    ax.plot(x, y, color="tab:blue", lw=1.2, label="minimum worst-case settling (tuning + pool)")
    stable = [p for p in pts if point_stable(p)]
    unstable = [p for p in pts if not point_stable(p)]
    missed = [p for p in pts if not p.get("high_fidelity", {}).get("met", True)]
    groups = (
        (
            "stable",
            stable,
            f"stable ({len(stable)}): loop that runs and 5 modes, hold-out and corners",
        ),
        ("unstable", unstable, f"UNSTABLE ({len(unstable)}): loop that runs or 5 modes"),
        ("hifi-miss", missed, f"high-fidelity loop misses the spec ({len(missed)})"),
    )
    for gid, group, label in groups:
        if not group:
            continue
        gx = [p["peak_alpha_deg_max"] for p in group]
        gy = [p["worst_settling_s"] for p in group]
        ax.scatter(gx, gy, **_SPEC_MARKS[gid], gid=gid, label=label)
        if gid == "unstable":
            ax.scatter(gx, gy, marker="x", s=45, color="tab:red", zorder=4)
    hy = [p["holdout"]["worst"]["settling_time_s"] for p in pts]
    ax.plot(x, hy, ls="--", color="tab:gray", marker=".", label="same gains, hold-out worst")


def _spec_references(ax: Axes, references: Mapping[str, Mapping[str, Any]], top: float) -> None:
    """The paper's gains, PFL and LQR at their peak deflection; one that never settles is
    drawn at ``top`` [s], an unstable one hollow."""
    for r_name, marker in (("paper eps=30", "s"), ("PFL", "^"), ("LQR", "D")):
        r = references.get(r_name)
        if r is None:
            continue
        settles = math.isfinite(r["worst_settling_s"])
        label = f"{r_name} (overshoot {r['overshoot_pct']:.0f} %)" + (
            "" if r["stable"] else ", unstable on the loop that runs"
        )
        if not settles:
            label += ", never settles: drawn at the top"
        ax.scatter(
            [r["peak_tip_deflection_deg"]],
            [r["worst_settling_s"] if settles else top],
            marker=marker,
            s=70,
            edgecolor="k",
            facecolor="none" if not r["stable"] else "tab:orange",
            zorder=4,
            label=label,
        )
