"""Figure of the high-fidelity validation (:mod:`tuner.analysis.high_fidelity`): the design
model against the high-fidelity loop in the paper's layout."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from plant.hifi_sim import HifiSpec
from tuner.control.gains_file import LoadedGains
from tuner.plots.common import _band, _legend_below, _limit
from tuner.sim.closed_loop import SimulationResult, SimulationSpec
from tuner.sim.hifi_loop import HifiResult

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_hifi_compare"]

_DESIGN: dict[str, Any] = {"color": "tab:blue", "lw": 1.4, "ls": "--", "zorder": 5}
"""Line style of the nominal design-model prediction (drawn over the high-fidelity run)."""
_MEASURED: dict[str, Any] = {"color": "tab:red", "lw": 0.8, "ls": ":"}
"""Line style of the tip angle the sensors report (encoder + gauge)."""
_SAMPLE: dict[str, Any] = {"lw": 0.5, "alpha": 0.25}
"""Line style of the box samples (thin and faint behind the nominal case)."""


def plot_hifi_compare(
    traces: Sequence[tuple[SimulationResult, HifiResult]],
    loaded: LoadedGains,
    hifi: HifiSpec,
    spec: SimulationSpec,
    samples: int | None = None,
) -> Figure:
    """The paper's layout: (a) tracking of the reference, (b) control effort; design model
    (the paper's "simulation") against the high-fidelity loop (standing in for "experiment").

    Parameters
    ----------
    traces : sequence of (SimulationResult, HifiResult)
        The design-model and high-fidelity records of each case, the nominal plant first
        (drawn bold; the box samples thin behind it).
    loaded : LoadedGains
        The gains under test (named in the title).
    hifi : HifiSpec
        The high-fidelity loop (modes, rate, sensors, velocity source; in the title).
    spec : SimulationSpec
        The step [rad], the record length [s] and the voltage limit [V].
    samples : int, optional
        The box samples of the run, when ``traces`` holds only some of them (the legend
        then says how many of how many are drawn).
    """
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    _band(ax1, spec.theta_d, spec.duration)
    for design, hf in traces[1:]:
        ax1.plot(design.t, np.degrees(design.tip), color="tab:blue", **_SAMPLE)
        ax1.plot(hf.t, np.degrees(hf.tip), color="tab:orange", **_SAMPLE)
        ax2.plot(design.t, design.v_applied, color="tab:blue", **_SAMPLE)
        ax2.plot(hf.t, hf.v_applied, color="tab:orange", **_SAMPLE)
    _nominal_traces(ax1, ax2, *traces[0])
    _limit(ax2, spec.v_max)
    if len(traces) > 1:
        k = len(traces) - 1
        which = f"{k}" if samples is None or samples == k else f"the worst {k} of {samples}"
        ax1.plot([], [], color="tab:blue", lw=0.6, alpha=0.5, label=f"design, {which} box samples")
        ax1.plot(
            [],
            [],
            color="tab:orange",
            lw=0.6,
            alpha=0.5,
            label=f"high fidelity, the same {k} samples",
        )
    ax1.set_title("(a) tracking of the reference (nominal plant bold)")
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("tip angle θ+α [deg]")
    ax2.set_title("(b) control effort: applied voltage")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("applied voltage [V]")
    ax2.set_ylim(-1.3 * spec.v_max, 1.3 * spec.v_max)
    for ax in (ax1, ax2):
        ax.set_xlim(0, spec.duration)
        ax.grid(alpha=0.3)
    handles = ax1.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0][-1:]
    _legend_below(fig, handles, ncol=4)
    fig.suptitle(_title(loaded, hifi), fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return fig


def _nominal_traces(ax1: Axes, ax2: Axes, design: SimulationResult, hf: HifiResult) -> None:
    """The nominal case, bold: the true and the measured tip and the held voltage of the
    high-fidelity run, the design model's prediction dashed over them."""
    ax1.plot(hf.t, np.degrees(hf.tip), color="tab:orange", lw=1.8, label="high fidelity, true tip")
    ax1.plot(design.t, np.degrees(design.tip), **_DESIGN, label="design model (prediction)")
    measured = "high fidelity, measured tip (encoder + gauge)"
    ax1.plot(hf.t, np.degrees(hf.tip_measured), **_MEASURED, label=measured)
    ax2.plot(hf.t, hf.v_applied, color="tab:orange", lw=1.0, label="high fidelity (held)")
    ax2.plot(design.t, design.v_applied, **_DESIGN, label="design model")


def _title(loaded: LoadedGains, hifi: HifiSpec) -> str:
    """The gains and the high-fidelity loop, in two lines."""
    g = loaded.gains
    s = hifi.sensors
    enc = f"{s.counts_per_rev}-count encoder" if s.counts_per_rev else "ideal encoder"
    adc = f"{s.adc_bits}-bit gauge ADC" if s.adc_bits else "ideal gauge"
    cutoff = f" ({hifi.filter_cutoff / (2 * math.pi):g} Hz)" if hifi.velocity == "filter" else ""
    return (
        f"design model vs high fidelity: a1 {g.a1:g}, a2 {g.a2:g}, a3 {g.a3:g}, "
        f"ε {g.epsilon:g}, c0 {g.c0:g} ({loaded.friction})\n"
        f"high fidelity: {hifi.n_modes} modes (ζ {hifi.modal_damping:g}), "
        f"{hifi.rate_hz:g} Hz ZOH{', 1-sample delay' if hifi.delay_samples else ''}, {enc}, "
        f"{adc}, velocity {hifi.velocity}{cutoff}"
    )
