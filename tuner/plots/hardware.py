"""The rig figure (``compare.png``): a logged experiment against the model's prediction.

Three panels on one time axis: (a) the tip angle with the set-point and its 2 % band (a
step) or the hub angle with the free-oscillation segments shaded (a pulse experiment),
(b) the tip deflection with its safety limit when the record comes near it, (c) the
commanded and applied voltage with the clamp. A run stopped early is marked where it
stopped. matplotlib is imported inside the functions.

The log and the prediction come in as duck-typed records (:class:`RigRecord`,
:class:`PredictionRecord`: :class:`tuner.hardware.log.RigLog` and
:class:`tuner.hardware.prediction.Prediction` are such), so this layer does not import the
hardware layer above it.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from tuner.plots.common import _band, _legend_right_each, _limit

__all__ = ["PredictionRecord", "RigRecord", "plot_rig_compare"]

_MEASURED = {"color": "tab:orange"}
_PREDICTED = {"color": "tab:blue", "lw": 1.0, "ls": "--"}
_SAFETY = {"color": "tab:red", "lw": 0.8, "ls": ":"}

_ALPHA_LIMIT_SHOWN = 0.4
"""The alpha limit is drawn when the record's peak |alpha| exceeds this fraction of it."""

_HUB_LIMIT_SHOWN = 0.8
"""The hub limit is drawn when the record's peak |theta| exceeds this fraction of it."""

_MESSAGE_CHARS = 110
"""The end-of-run message in the title is cut to this many characters."""


class RigRecord(Protocol):
    """What the figure reads of a rig log (:class:`tuner.hardware.log.RigLog`)."""

    @property
    def header(self) -> dict[str, Any]: ...

    @property
    def run(self) -> dict[str, Any]: ...

    def column(self, name: str, *, control_only: bool = True) -> np.ndarray: ...

    def segments(self, phase: str) -> list[tuple[int, int]]: ...


class PredictionRecord(Protocol):
    """What the figure reads of a prediction (:class:`tuner.hardware.prediction.Prediction`)."""

    @property
    def t(self) -> np.ndarray: ...

    @property
    def theta(self) -> np.ndarray: ...

    @property
    def alpha(self) -> np.ndarray: ...

    @property
    def tip(self) -> np.ndarray: ...

    @property
    def v_applied(self) -> np.ndarray: ...

    @property
    def short(self) -> str: ...


def plot_rig_compare(
    rlog: RigRecord,
    pred: PredictionRecord | None,
    *,
    v_max: float,
    outcome: str,
    message: str,
    stopped_as: str | None,
) -> Any:
    """Measured vs predicted: tip (or hub) angle, tip deflection, voltage; limits drawn.

    Parameters
    ----------
    rlog : RigRecord
        The log (its ``run`` header says the experiment, the set-point and the limits).
    pred : PredictionRecord or None
        The model's prediction of the same experiment, if any.
    v_max : float
        The law's voltage limit [V].
    outcome, message : str
        How the run ended, as the title reads it ("run <outcome>: <message>").
    stopped_as : str or None
        The status of a run stopped early (its stop is marked), else None.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt

    run = rlog.run
    step = run.get("experiment", "step") == "step"
    t = rlog.column("t")
    t_end = max(float(run.get("duration_s", t[-1])), float(t[-1]))
    fig, axes = plt.subplots(3, 1, figsize=(11.5, 8.5), sharex=True)
    backend = rlog.header.get("rig", {}).get("backend", "?")
    meas = f"measured ({backend} rig)"
    if step:
        _step_tracking_panel(axes[0], rlog, pred, meas, t_end)
    else:
        _pulse_hub_panel(axes, rlog, pred, meas)
    _deflection_panel(axes[1], rlog, pred, meas, step)
    _voltage_panel(axes[2], rlog, pred if step else None, v_max)
    if stopped_as is not None:
        _mark_stop(axes, float(rlog.column("t", control_only=False)[-1]), stopped_as)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_xlim(0, t_end)
    g = rlog.header.get("gains", {})
    gains = ", ".join(f"{k} {v:g}" for k, v in g.items())
    what = gains if step else "open loop: the gains file sets only the voltage limit"
    if len(message) > _MESSAGE_CHARS:
        message = message[: _MESSAGE_CHARS - 3] + "..."
    fig.suptitle(
        f"{'step' if step else 'pulse'} experiment, {backend} rig: measured vs predicted\n"
        f"{what}\nrun {outcome}: {message}",
        fontsize=10,
    )
    _legend_right_each(axes)
    fig.tight_layout()
    return fig


def _step_tracking_panel(
    ax: Any, rlog: RigRecord, pred: PredictionRecord | None, meas: str, t_end: float
) -> None:
    """(a) of a step: set-point, 2 % band, measured and predicted tip, hub, hub limit."""

    run = rlog.run
    theta, alpha = rlog.column("theta"), rlog.column("alpha")
    ref = float(run["theta_d_deg"])
    _band(ax, math.radians(ref), t_end)
    t = rlog.column("t")
    ax.plot(t, np.degrees(theta + alpha), lw=1.2, label=f"tip, {meas}", **_MEASURED)
    if pred is not None:
        ax.plot(pred.t, np.degrees(pred.tip), label=f"tip, {pred.short} prediction", **_PREDICTED)
    ax.plot(t, np.degrees(theta), color="0.55", lw=0.8, label=f"hub θ, {meas}")
    hub_lim = float(run.get("theta_limit_deg", math.nan))
    peak_hub = float(np.max(np.abs(np.degrees(theta)))) if theta.size else 0.0
    if math.isfinite(hub_lim) and peak_hub > _HUB_LIMIT_SHOWN * hub_lim:
        ax.axhline(math.copysign(hub_lim, ref), label=f"hub limit |θ| = {hub_lim:g} deg", **_SAFETY)
    ax.set_ylabel("angle [deg]")
    ax.set_title("(a) tracking of the set-point: tip angle θ+α")


def _pulse_hub_panel(axes: Any, rlog: RigRecord, pred: PredictionRecord | None, meas: str) -> None:
    """(a) of a pulse experiment: measured and predicted hub angle; the free-oscillation
    segments shaded on every panel."""
    ax1 = axes[0]
    t = rlog.column("t")
    ax1.plot(t, np.degrees(rlog.column("theta")), lw=1.2, label=f"hub θ, {meas}", **_MEASURED)
    if pred is not None:
        ax1.plot(
            pred.t, np.degrees(pred.theta), label=f"hub θ, predicted ({pred.short})", **_PREDICTED
        )
    ax1.set_ylabel("hub angle θ [deg]")
    ax1.set_title("(a) hub response to the voltage doublets")
    for n, (i0, i1) in enumerate(rlog.segments("free")):
        for ax in axes:
            ax.axvspan(
                t[i0],
                t[i1 - 1],
                color="0.92",
                zorder=0,
                label="free oscillation (0 V)" if (n == 0 and ax is ax1) else None,
            )


def _deflection_panel(
    ax: Any, rlog: RigRecord, pred: PredictionRecord | None, meas: str, step: bool
) -> None:
    """(b): measured and predicted tip deflection, the safety limit when the record comes
    near it (otherwise it would squash the trace, so the title names it instead)."""
    alpha = rlog.column("alpha")
    ax.plot(rlog.column("t"), np.degrees(alpha), lw=1.0, label=meas, **_MEASURED)
    if pred is not None:
        label = f"{pred.short} prediction" if step else f"predicted ({pred.short})"
        ax.plot(pred.t, np.degrees(pred.alpha), label=label, **_PREDICTED)
    lim = float(rlog.run.get("alpha_limit_deg", math.nan))
    title = "(b) tip deflection"
    if math.isfinite(lim):
        peak = float(np.max(np.abs(np.degrees(alpha)))) if alpha.size else 0.0
        if peak > _ALPHA_LIMIT_SHOWN * lim:
            _limit(ax, lim, text=f"±{lim:g} deg safety limit", lw=_SAFETY["lw"])
        else:
            title = f"(b) tip deflection (safety limit ±{lim:g} deg, off scale)"
    ax.set_title(title)
    ax.set_ylabel("tip deflection α [deg]")


def _voltage_panel(ax: Any, rlog: RigRecord, pred: PredictionRecord | None, v_max: float) -> None:
    """(c): commanded and applied voltage of the run, the predicted applied voltage (a step)
    and the clamp."""

    t = rlog.column("t")
    ax.plot(t, rlog.column("V_cmd"), color="0.6", lw=0.7, label="commanded (measured run)")
    ax.plot(t, rlog.column("V_applied"), lw=1.1, label="applied (measured run)", **_MEASURED)
    if pred is not None:
        ax.plot(pred.t, pred.v_applied, label=f"applied, {pred.short} prediction", **_PREDICTED)
    _limit(ax, v_max)
    ax.set_ylim(-1.3 * v_max, 1.3 * v_max)
    ax.set_ylabel("voltage [V]")
    ax.set_xlabel("time [s]")
    ax.set_title("(c) control effort")


def _mark_stop(axes: Any, t_stop: float, status: str) -> None:
    """A red line at ``t_stop`` [s] on every panel, labelled with the stop's status."""
    for ax in axes:
        ax.axvline(t_stop, color="tab:red", lw=1.2)
    ax1 = axes[0]
    ax1.text(
        t_stop,
        0.02,
        f" stopped ({status}), 0 V",
        color="tab:red",
        transform=ax1.get_xaxis_transform(),
        fontsize=8,
    )
