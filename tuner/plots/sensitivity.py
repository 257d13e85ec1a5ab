"""Figure of the surrogate terms' sensitivities (:mod:`tuner.analysis.sensitivity`).

:func:`plot_sensitivity` takes a :class:`tuner.analysis.sensitivity.SensitivityResult` (read
through its attributes only: this layer does not import the analysis); matplotlib is
imported when the figure is drawn.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["TERM_LABELS", "TERM_UNITS", "plot_sensitivity"]

TERM_LABELS: dict[str, str] = {
    "itae": "ITAE of tip error (settling surrogate)",
    "alpha_peak": "L^p norm of α (peak-deflection surrogate)",
    "alpha_ise": "ISE of α",
    "effort": "mean-square commanded voltage",
}
"""What each surrogate term of :data:`tuner.tuning.objective.TERM_NAMES` measures."""

TERM_UNITS: dict[str, str] = {
    "itae": "rad s²",
    "alpha_peak": "rad",
    "alpha_ise": "rad² s",
    "effort": "V²",
}
"""The unit of each surrogate term."""


def plot_sensitivity(res: Any, title: str = "") -> Figure:
    """Bar charts: elasticity of each term (left column) and the first-order change over
    the box interval (right column), one row per term.

    Parameters
    ----------
    res : SensitivityResult
        The sensitivities (:func:`tuner.analysis.sensitivity.sensitivities`).
    title : str
        Figure title (default: what is shown and the clamp).
    """
    import matplotlib.pyplot as plt

    terms = res.term_names
    n_t = len(terms)
    fig, axes = plt.subplots(n_t, 2, figsize=(12, 2.3 * n_t + 1.2), sharey=True)
    y = np.arange(len(res.parameters))
    for i, term in enumerate(terms):
        for col, (data, xlabel) in enumerate(
            (
                (res.elasticity[i], "elasticity d ln(term) / d ln(p) [-]"),
                (res.box_change_pct[i], "first-order change over the box interval [%]"),
            )
        ):
            ax = axes[i, col]
            colors = ["tab:red" if v > 0 else "tab:blue" for v in data]
            ax.barh(y, data, color=colors, alpha=0.85)
            ax.axvline(0, color="k", lw=0.8)
            ax.set_yticks(y, res.parameters, fontsize=8)
            ax.grid(alpha=0.3, axis="x")
            if col == 0:
                ax.set_title(
                    f"{TERM_LABELS[term]} = {res.terms[i]:.4g} {TERM_UNITS[term]}",
                    fontsize=9,
                    loc="left",
                )
            if i == n_t - 1:
                ax.set_xlabel(xlabel)
            lim = max(float(np.max(np.abs(data))), 1e-12) * 1.15
            ax.set_xlim(-lim, lim)
    axes[0, 0].set_ylim(len(res.parameters) - 0.5, -0.5)  # shared: first parameter on top
    fig.suptitle(
        title
        or (
            f"Sensitivity of the surrogate terms to the plant parameters "
            f"({res.spec.clamp} clamp; red: the term grows with p)"
        )
    )
    fig.tight_layout()
    return fig
