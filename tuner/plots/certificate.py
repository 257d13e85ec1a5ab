"""Figures of the robust-stability certificates (:mod:`tuner.analysis.certificate`): the
closed-loop poles of every scenario with the certified decay rate, and the design model's
region of attraction with clamped-loop trajectories.

The functions take a :class:`tuner.analysis.certificate.Certificate` or
:class:`~tuner.analysis.certificate.SampledCertificate` (read through their attributes only:
this layer does not import the analysis); matplotlib is imported when a figure is drawn.
"""

from __future__ import annotations

import math
import textwrap
from typing import TYPE_CHECKING, Any

import numpy as np

from plant.parameters import FlexibleLinkParams
from tuner.control.linear_law import LinearLaw
from tuner.plots.common import _legend_outside, _legend_under_each
from tuner.sim.closed_loop import SimulationResult, SimulationSpec, simulate

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_poles", "plot_region_of_attraction", "plot_sampled_poles"]


# --------------------------------------------------------------------------- poles
def _scatter_poles(
    ax: Axes, poles: np.ndarray, tags: list[str], *, size: float, alpha: float
) -> None:
    """The upper-half-plane poles (S, m) of the vertex and of the Sobol scenarios, in two
    colours (``tags``: ``vertex ...`` or ``sample ...`` per scenario)."""
    is_vertex = np.array([t.startswith("vertex") for t in tags])
    for mask, label, color in (
        (is_vertex, f"{int(is_vertex.sum())} box vertices", "tab:blue"),
        (~is_vertex, f"{int((~is_vertex).sum())} Sobol samples", "tab:orange"),
    ):
        pts = poles[mask].ravel()
        pts = pts[np.isfinite(pts) & (pts.imag >= 0)]
        if pts.size:
            ax.scatter(pts.real, pts.imag, s=size, alpha=alpha, color=color, label=label)


def _decay_lines(
    ax: Axes,
    slowest: tuple[float, str],
    certified: tuple[float, str] | None,
    zero_label: str,
) -> None:
    """Vertical lines at the slowest pole's real part, at minus the certified decay rate
    (``None``: not certified) and at zero, each ``(x [1/s], label)``; then the symmetric-log
    real axis (poles span 0.1 to 150 1/s)."""
    ax.axvline(slowest[0], color="k", ls="--", lw=1, label=slowest[1])
    if certified is not None:
        ax.axvline(certified[0], color="tab:green", lw=1.5, label=certified[1])
    ax.axvline(0, color="tab:red", lw=1, ls=":", label=zero_label)
    ax.set_xscale("symlog", linthresh=1.0)


def plot_poles(cert: Any, title: str = "") -> Figure:
    """Closed-loop poles of every scenario of a design-model
    :class:`~tuner.analysis.certificate.Certificate`, with the certified decay rate and the
    eigenvalue bound (symmetric-log real axis: poles span 0.1 to 150 /s)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 5))
    _scatter_poles(ax, cert.poles, cert.tags, size=6, alpha=0.5)
    _decay_lines(
        ax,
        (-cert.eigen_bound, f"slowest scenario pole: Re = {-cert.eigen_bound:.3g} /s"),
        (-cert.decay_rate, f"certified decay rate: Re = -{cert.decay_rate:.3g} /s")
        if cert.decay_rate > 0
        else None,
        "imaginary axis",
    )
    ax.set_xlim(right=1.0)
    ax.set_xlabel("Re(s) [1/s] (symmetric log scale, linear in [-1, 1])")
    ax.set_ylabel("Im(s) [rad/s]")
    ax.grid(alpha=0.3, which="both")
    ax.set_title(
        title
        or f"Unsaturated closed-loop poles over {cert.n_scenarios} scenarios "
        f"({'certified' if cert.certified else 'NOT certified'})",
        fontsize=10,
    )
    fig.tight_layout()
    _legend_outside(fig, [ax])
    return fig


def plot_sampled_poles(cert: Any) -> Figure:
    """Continuous-equivalent poles ln(lambda) rate_hz of every scenario of a
    :class:`~tuner.analysis.certificate.SampledCertificate`, one panel per reading, with the
    eigenvalue bound and the certified decay rate."""
    import matplotlib.pyplot as plt

    n = len(cert.readings)
    fig, axes = plt.subplots(1, n, figsize=(6.5 * n, 4.8), squeeze=False)
    for ax, r in zip(axes[0], cert.readings, strict=True):
        _scatter_poles(ax, r.poles, cert.tags, size=5, alpha=0.4)
        _decay_lines(
            ax,
            (-r.eigen_decay, f"slowest pole: Re = {-r.eigen_decay:.3g} 1/s"),
            (-r.decay_rate, f"certified decay: Re = -{r.decay_rate:.3g} 1/s")
            if r.certified
            else None,
            "stability limit",
        )
        ax.set_xlabel("Re(ln λ / T) [1/s] (symmetric log, linear in [-1, 1])")
        ax.set_ylabel("Im(ln λ / T) [rad/s]")
        ax.set_title(textwrap.fill(f"{r.loop.label}: {r.status}", 70), fontsize=8)
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(
        f"Sampled-loop closed-loop poles over {len(cert.tags)} scenarios "
        f"({'certified' if cert.certified else 'NOT certified'})",
        fontsize=10,
    )
    fig.tight_layout()
    _legend_under_each(fig, axes[0])
    return fig


# --------------------------------------------------------------------------- region of attraction
_ROA_PANELS = (
    (1, 3, "hub error θ - θ_d [deg]", "hub rate θ' [deg/s]"),
    (1, 0, "hub error θ - θ_d [deg]", "tip deflection α [deg]"),
)
"""The two projections of the ellipsoid: (x index, y index, x label, y label) of e."""


def _ellipse(Pm: np.ndarray, i: int, j: int, scale: np.ndarray) -> np.ndarray:
    """Boundary of the projection of {e : e^T Pm e <= 1} onto coordinates (i, j)."""
    Q = np.linalg.inv(Pm)[np.ix_([i, j], [i, j])]
    L = np.linalg.cholesky(0.5 * (Q + Q.T))
    t = np.linspace(0, 2 * np.pi, 200)
    return (L @ np.vstack([np.cos(t), np.sin(t)])) * scale[[i, j]][:, None]


def _no_ellipsoid_figure(status: str) -> Figure:
    """A text-only figure saying why there is no certified ellipsoid."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 2.5))
    ax.text(
        0.5,
        0.5,
        "No certified invariant ellipsoid:\n" + textwrap.fill(status, 70),
        ha="center",
        va="center",
        fontsize=9,
        transform=ax.transAxes,
    )
    ax.set_axis_off()
    return fig


def _roa_panel(
    ax: Axes, roa: Any, runs: list[SimulationResult], panel: tuple[int, int, str, str], robust: bool
) -> None:
    """One projection: the ellipsoid, the trajectories' errors, the certified start and the
    experiment's step."""
    i, j, xl, yl = panel
    amp = math.radians(roa.amplitude_deg)
    e = _ellipse(roa.P, i, j, np.degrees(np.ones(4)))
    ax.plot(
        e[0],
        e[1],
        color="tab:green",
        lw=2,
        label="certified invariant ellipsoid" + ("" if robust else " (nominal plant)"),
    )
    traj_label = (
        "clamped-loop trajectories (slowest scenarios)"
        if robust
        else "clamped-loop trajectory (nominal plant)"
    )
    for n, r in enumerate(runs):
        err = r.x - np.array([0.0, amp, 0.0, 0.0])
        ax.plot(
            np.degrees(err[:, i]),
            np.degrees(err[:, j]),
            lw=0.8,
            alpha=0.8,
            label=traj_label if n == 0 else None,
        )
    ax.plot(
        [-roa.amplitude_deg],
        [0.0],
        "ko",
        label=f"start: step of {roa.amplitude_deg:.3g} deg (certified)",
    )
    if roa.step_deg != roa.amplitude_deg:
        ax.plot(
            [-roa.step_deg],
            [0.0],
            "x",
            color="tab:red",
            ms=9,
            label=f"the experiment's {roa.step_deg:g} deg step "
            f"({'inside' if roa.covers_step else 'outside'})",
        )
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    ax.grid(alpha=0.3)


def plot_region_of_attraction(
    cert: Any, *, trajectories: int = 8, dt: float = 1e-3, duration: float = 4.0
) -> Figure:
    """Projections of the certified ellipsoid of a design-model
    :class:`~tuner.analysis.certificate.Certificate` with clamped-loop trajectories from the
    largest certified step on the slowest scenarios (they must stay inside: invariance).

    Without a robust ellipsoid the nominal plant's is shown, labelled as such; without either,
    a figure that says why.

    Parameters
    ----------
    trajectories : int
        Scenarios simulated, those of largest max Re(pole) first.
    dt, duration : float
        Step [s] and length [s] of the simulations.
    """
    import matplotlib.pyplot as plt

    roa, scen, max_re = cert.roa, cert.scenario_parameters, cert.max_real_part
    robust = roa.P is not None
    if not robust and cert.nominal_roa is not None and cert.nominal_roa.P is not None:
        roa, scen, max_re = cert.nominal_roa, cert.nominal_parameters, np.zeros(1)
    if roa.P is None or cert.K is None or scen is None:
        return _no_ellipsoid_figure(roa.status)
    law = LinearLaw(name="certified", K=cert.K)
    spec = SimulationSpec(
        theta_d=math.radians(roa.amplitude_deg), duration=duration, dt=dt, v_max=cert.v_max
    )
    order = np.argsort(-max_re)[:trajectories]
    runs = [simulate(law, FlexibleLinkParams.from_vector(scen[k]), spec) for k in order]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, panel in zip(axes, _ROA_PANELS, strict=True):
        _roa_panel(ax, roa, runs, panel, robust)
    fig.suptitle(
        f"Region of attraction with the ±{cert.v_max:g} V clamp (Hu-Lin ellipsoid, robust over "
        f"{cert.n_scenarios} scenarios), projections"
        if robust
        else f"NO robust ellipsoid ({textwrap.shorten(cert.roa.status, 60)}); the nominal "
        f"plant's alone, ±{cert.v_max:g} V clamp, projections"
    )
    fig.tight_layout()
    _legend_outside(fig, axes)
    return fig
